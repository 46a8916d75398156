"""Matplotlib figures of Fig. 5 and App. D: each ``plot_*`` draws data computed in :mod:`.stats`,
:mod:`.runs` or :mod:`.projection` and returns the figure; nothing here computes a number the tests need."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")  # figures are files; never open a window (must precede pyplot)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from echo_vla.geometry import geodesic, lorentz_centroid  # noqa: E402

from .projection import PoincareProjection, fit_poincare_projection  # noqa: E402
from .results import (  # noqa: E402
    LifelongCurve,
    MemoryMatters,
    Rate,
    RetrievalPrecision,
    SweepCurve,
    sweep_curve,
)
from .runs import AlphaSweep, LatencyRow  # noqa: E402
from .stats import DepthStats, IcicleCell, VisitStats  # noqa: E402
from .tree import TreeSnapshot  # noqa: E402

__all__ = [
    "plot_icicle",
    "IcicleLabels",
    "fit_lines",
    "task_colours",
    "plot_depth_stats",
    "plot_visits",
    "visits_finding",
    "plot_alpha_sweep",
    "plot_latency",
    "plot_success_rates",
    "plot_memory_matters",
    "plot_lifelong",
    "plot_retrieval_precision",
    "paired_notes",
    "DiskView",
    "poincare_view",
    "plot_poincare",
    "nodes_caption",
    "DEFAULT_ALPHA_0",
]

DEFAULT_ALPHA_0 = 0.03  # the paper's alpha_0 (App. D.1); marked with a red star


DPI = 150  # the dpi figures are saved at (render_figures), and the one text is measured at
MIXED = (0.62, 0.62, 0.66)  # nodes over several tasks
LABEL_PT = 7.0  # node labels


OTHER = (0.5, 0.5, 0.5)  # tasks past the palette's 18 colours


def task_colours(tree: TreeSnapshot) -> dict[str, tuple]:
    """One colour per task (largest first), the same in every figure; past 18 tasks the rest share grey."""
    tasks = [t for t, _ in tree.task_counts(tree.root)]
    # the palettes without their greys, which would read as "several tasks" or "other tasks"
    palette = ([c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7] if len(tasks) <= 9 else
               [c for i, c in enumerate(plt.get_cmap("tab20").colors) if i not in (14, 15)])
    return {t: (tuple(palette[i][:3]) if i < len(palette) else OTHER) for i, t in enumerate(tasks)}


def _task_legend(colours: Mapping[str, tuple], counts: Mapping[str, int]) -> tuple[list, list]:
    """Legend handles and names: one per coloured task (with its memory count), then one for the
    tasks that share grey."""
    own = [t for t in counts if colours.get(t, OTHER) != OTHER]
    rest = [t for t in counts if colours.get(t, OTHER) == OTHER]
    handles = [Rectangle((0, 0), 1, 1, facecolor=colours[t], edgecolor="white") for t in own]
    names = [f"{t} ({counts[t]})" for t in own]
    if rest:
        handles.append(Rectangle((0, 0), 1, 1, facecolor=OTHER, edgecolor="white"))
        names.append(f"{len(rest)} other tasks ({sum(counts[t] for t in rest)})")
    return handles, names


def _lighter(rgb: Sequence[float], depth: int) -> tuple:
    t = min(0.55, 0.13 * max(0, depth - 1))
    return (*(np.asarray(rgb[:3]) + (1.0 - np.asarray(rgb[:3])) * t), 1.0)


def _text_px(renderer, text: str, size: float) -> tuple[float, float]:
    """Width and height in pixels of one line of ``text`` at ``size`` points (matplotlib's own metrics)."""
    from matplotlib.font_manager import FontProperties

    w, h, _ = renderer.get_text_width_height_descent(text, FontProperties(size=size), ismath=False)
    return w, h


def fit_lines(renderer, text: str, width_px: float, height_px: float, size: float = LABEL_PT,
              max_lines: int = 4) -> str | None:
    """``text`` broken at spaces into as few lines as fit ``width_px`` x ``height_px``; None when no
    breaking fits (the caller then prints a key instead of a cut label)."""
    words = text.split()
    if not words:
        return None
    line_h = _text_px(renderer, "Ag", size)[1] * 1.25
    for n_lines in range(1, min(max_lines, len(words)) + 1):
        if n_lines * line_h > height_px:
            break
        # greedy fill to a target width: the longest line the width allows
        lines, cur = [], ""
        for w in words:
            cand = f"{cur} {w}".strip()
            if cur and _text_px(renderer, cand, size)[0] > width_px:
                lines.append(cur)
                cur = w
            else:
                cur = cand
        lines.append(cur)
        if len(lines) <= n_lines and all(_text_px(renderer, ln, size)[0] <= width_px for ln in lines):
            return "\n".join(lines)
    return None


@dataclass
class IcicleLabels:
    """Where the icicle put each node's caption: in the cell (``text``), as a key number (``key``, the
    caption listed under the plot), or nowhere (a cell too narrow even for its number)."""

    text: dict[str, str]
    key: dict[str, int]
    unlabelled: list[str]


def plot_icicle(tree: TreeSnapshot, cells: Sequence[IcicleCell], *, title: str | None = None,
                max_key: int = 24, dpi: float = DPI) -> Figure:
    """Fig. 5(a): bands = depth (top to bottom), widths = subtree memory counts, colour = the node's task
    (grey: several tasks), caption = :func:`~echo_vla.viz.stats.node_caption`, never cut: a caption that
    does not fit its cell is replaced by a number and listed under the plot (the ``max_key`` widest such
    cells; narrower ones stay blank and are counted there). Hatched: the subtree
    continues below the drawn depth. ``fig.icicle_labels`` (:class:`IcicleLabels`) says what went where."""
    depth = max(c.depth for c in cells) + 1
    total = max(c.width for c in cells if c.depth == 0) or 1.0
    colours = task_colours(tree)
    drawn = [c for c in cells if c.width > 0]
    single = {c.node_id: tree.task_counts(c.node_id) for c in drawn}
    # Figure height: the bands, then the colour legend and the key of numbered cells (sized below).
    band_in = 0.85
    # Created at the dpi it is saved at: hinted text widths do not scale linearly with the dpi.
    fig = plt.figure(figsize=(12, band_in * depth + 1.0), dpi=dpi)
    renderer = fig.canvas.get_renderer()
    left, right = 0.8 / 12, 1 - 0.15 / 12
    plot_w_px = (right - left) * fig.get_figwidth() * fig.dpi
    band_px = 0.94 * band_in * fig.dpi
    labels = IcicleLabels({}, {}, [])
    pending = []  # cells whose caption fits in no form: numbered and listed under the plot
    for cell in sorted(drawn, key=lambda c: (c.depth, c.x0)):  # reading order
        cell_px = cell.width / total * plot_w_px
        if not cell.caption:
            continue
        for cand in dict.fromkeys((cell.caption, cell.short)):  # the full caption, else the short one
            # ~0.07 in of air on either side
            fitted = fit_lines(renderer, cand, cell_px - 0.14 * dpi, band_px - 0.04 * dpi) if cand else None
            if fitted is not None:
                labels.text[cell.node_id] = fitted
                break
        else:
            pending.append((cell, cell_px))
    # The widest max_key of them get a number (one that fits the cell); the rest stay blank and are counted.
    room = [c for c, px in pending if px - 0.04 * dpi >= _text_px(renderer, str(max_key), LABEL_PT)[0]]
    numbered = {c.node_id for c in sorted(room, key=lambda c: -c.width)[:max_key]}
    for cell, _ in pending:
        if cell.node_id in numbered:
            labels.key[cell.node_id] = len(labels.key) + 1
        else:
            labels.unlabelled.append(cell.node_id)
    n_leg = min(len(colours), 19) + (1 if any(c.n_tasks > 1 for c in drawn) else 0) + (1 if any(c.truncated for c in drawn) else 0)
    leg_cols = 2 if n_leg > 4 else 1
    leg_in = 0.175 * math.ceil(n_leg / leg_cols) + 0.35
    by_id = {c.node_id: c for c in drawn}

    def full(nid: str) -> str:  # the key has room for the task too
        c = by_id[nid]
        return c.caption if c.n_tasks > 1 else tree.display_label(nid)

    key_lines = [f"{k}  {full(nid)}" for nid, k in labels.key.items()]
    if labels.unlabelled:
        key_lines.append(f"{len(labels.unlabelled)} narrower cell{'s' if len(labels.unlabelled) > 1 else ''} "
                         "without a caption (echo-vla explore lists every node)")
    # as many key columns (up to 3) as the longest line allows
    longest = max((_text_px(renderer, ln, 7)[0] for ln in key_lines), default=0.0)
    key_cols = max(1, min(3, len(key_lines), int(plot_w_px // (longest + 20)) if longest else 1))
    key_in = (0.135 * math.ceil(len(key_lines) / key_cols) + 0.3) if key_lines else 0.0
    top_in, bottom_in = 0.45, 0.5 + leg_in + key_in
    fig.set_figheight(band_in * depth + top_in + bottom_in)
    h = fig.get_figheight()
    ax = fig.add_axes((left, bottom_in / h, right - left, band_in * depth / h))
    plain, plain_col = [], []
    for cell in drawn:
        y = depth - 1 - cell.depth
        tc = single[cell.node_id]
        colour = _lighter(colours[tc[0][0]] if len(tc) == 1 else MIXED, cell.depth)
        rect = Rectangle((cell.x0, y), cell.width, 0.94)
        if cell.truncated:  # a collection cannot hatch per patch: the few truncated cells go in singly
            rect.set(facecolor=colour, edgecolor="white", linewidth=0.6, hatch="///")
            ax.add_patch(rect)
        else:
            plain.append(rect)
            plain_col.append(colour)
        text = labels.text.get(cell.node_id) or (str(labels.key[cell.node_id]) if cell.node_id in labels.key else "")
        if text:
            t = ax.text(cell.x0 + cell.width / 2, y + 0.47, text, ha="center", va="center", fontsize=LABEL_PT,
                        linespacing=1.1, fontweight="bold" if cell.node_id in labels.key else "normal")
            t.set_gid(f"node:{cell.node_id}")
    ax.add_collection(PatchCollection(plain, facecolors=plain_col, edgecolors="white", linewidths=0.6))
    ax.set_xlim(0, total)
    ax.set_ylim(0, depth)
    ax.set_yticks([depth - 1 - d + 0.47 for d in range(depth)], [f"depth {d}" for d in range(depth)])
    ax.set_xlabel("memories (subtree size)")
    nodes = nodes_caption(len(drawn), len(tree), depth - 1)
    ax.set_title(title or f"Consolidated memory tree: {int(total)} memories, {nodes}", fontsize=11)
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    sizes = dict(tree.task_counts(tree.root))
    handles, names = _task_legend(colours, sizes)
    if any(c.n_tasks > 1 for c in drawn):
        handles.append(Rectangle((0, 0), 1, 1, facecolor=MIXED, edgecolor="white"))
        names.append("several tasks (the caption says how many)")
    if any(c.truncated for c in drawn):
        handles.append(Rectangle((0, 0), 1, 1, facecolor="white", edgecolor="0.4", hatch="///"))
        names.append("subtree continues below the drawn depth")
    fig.legend(handles, names, loc="upper left", bbox_to_anchor=(left, (bottom_in - 0.45) / h), ncol=leg_cols,
               fontsize=8, frameon=False, title="colour = task (memories); lighter = deeper",
               title_fontsize=8, alignment="left")
    if key_lines:
        per = math.ceil(len(key_lines) / key_cols)
        for j in range(key_cols):
            chunk = key_lines[j * per:(j + 1) * per]
            fig.text(left + j * (right - left) / key_cols, (key_in - 0.1) / h, "\n".join(chunk), fontsize=7,
                     va="top", ha="left", linespacing=1.35)
        fig.text(left, (key_in + 0.05) / h, "numbered cells (caption longer than the cell):", fontsize=7.5,
                 va="top", ha="left", style="italic")
    fig.icicle_labels = labels  # type: ignore[attr-defined]
    return fig


def plot_depth_stats(stats: DepthStats, *, dpi: float = DPI) -> Figure:
    """Fig. 5(b): node count per depth (bars) and mean subtree size (line, log axis)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=dpi)
    d = np.asarray(stats.depth)
    ax.bar(d - 0.2, stats.n_nodes, width=0.4, label="nodes", color="#4c72b0")
    ax.bar(d + 0.2, stats.n_leaves, width=0.4, label="leaves", color="#a1c9f4")
    ax.set_xlabel("tree depth")
    ax.set_ylabel("node count")
    ax.set_xticks(d)
    ax2 = ax.twinx()
    ax2.plot(d, stats.mean_subtree_size, "o-", color="#dd8452", label="mean subtree size")
    if min(stats.mean_subtree_size) > 0:
        ax2.set_yscale("log")
    ax2.set_ylabel("mean subtree size (memories)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(h1 + h2, l1 + l2, loc="lower center", ncol=3, fontsize=8, frameon=False)  # under, not over, the bars
    ax.set_title("Depth statistics")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


def visits_finding(visits: VisitStats) -> str:
    """The sentence the visits figure states: where the search scored every node (pruned nothing) and how
    much of the deeper levels it scored."""
    if visits.n_nodes is None or visits.all_fraction is None:
        return ""
    full = [d for d in visits.depth if d > 0 and visits.all_fraction[d] == 1.0]
    parts = []
    if full:
        span = f"depth {full[0]}" if len(full) == 1 else f"depths {full[0]}-{full[-1]}"
        counts = ", ".join(str(visits.n_nodes[d]) for d in full)
        parts.append(f"Every query scores all nodes at {span} ({counts}): no pruning there at this tree size.")
    deeper = [d for d in visits.depth if d > 0 and d not in full and visits.n_nodes[d]]
    if deeper:
        parts.append("Scored per query elsewhere: " + "; ".join(
            f"depth {d}, {visits.mean_per_query[d]:.1f} of {visits.n_nodes[d]} nodes "
            f"({100 * visits.mean_per_query[d] / visits.n_nodes[d]:.0f}%)" for d in deeper) + ".")
    return " ".join(parts)


def plot_visits(visits: VisitStats, *, dpi: float = DPI) -> Figure:
    """Fig. 5(c): mean node visits per query at each depth against the nodes the tree has there, and the
    fraction of queries reaching it; the finding (where nothing was pruned) is written under the plot."""
    import textwrap

    fig = plt.figure(figsize=(7.2, 5.0), dpi=dpi)
    ax = fig.add_axes((0.11, 0.33, 0.76, 0.58))
    d = np.asarray(visits.depth)
    if visits.n_nodes is not None:
        ax.bar(d, visits.n_nodes, width=0.62, facecolor="none", edgecolor="0.45", linewidth=1.0,
               linestyle="--", label="nodes in the tree at that depth")
    ax.bar(d, visits.mean_per_query, width=0.5, color="#55a868", label="nodes scored per query (mean)")
    if visits.all_fraction is not None and visits.n_nodes is not None:
        for x, frac, n in zip(d, visits.all_fraction, visits.n_nodes, strict=True):
            if frac == 1.0 and x > 0:
                ax.text(x, n, "all, every\nquery", ha="center", va="bottom", fontsize=7, color="#2d6a3e")
    ax.set_xlabel("tree depth")
    ax.set_ylabel("nodes")
    ax.set_xticks(d)
    top = max(max(visits.n_nodes or [0]), max(visits.mean_per_query or [0]))
    ax.set_ylim(0, top * 1.25 + 0.5)
    ax2 = ax.twinx()
    ax2.plot(d, visits.reach_fraction, "s--", color="#c44e52", label="fraction of queries reaching the depth")
    ax2.set_ylim(0, 1.12)
    ax2.set_ylabel("fraction of queries")
    ax.set_title(f"Retrieval visits over depth ({visits.n_queries} queries)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    # under the axes, never over the markers at 1.0
    fig.legend(h1 + h2, l1 + l2, loc="upper left", bbox_to_anchor=(0.1, 0.215), fontsize=7.5, frameon=False, ncol=2)
    finding = visits_finding(visits)
    if finding:
        fig.text(0.11, 0.105, textwrap.fill(finding, 100), fontsize=7.5, va="top", ha="left", style="italic")
    return fig


def _ci_bars(ax, x, rate, lo, hi, **kw):
    """Points or bars' 95 % intervals as error bars (asymmetric: Wilson intervals are)."""
    rate, lo, hi = (np.asarray(v, dtype=float) for v in (rate, lo, hi))
    return ax.errorbar(x, rate, yerr=np.vstack([rate - lo, hi - rate]), **kw)


def plot_alpha_sweep(sweep: AlphaSweep | SweepCurve, *, chosen: float | None = None, dpi: float = DPI) -> Figure:
    """App. D.1(a): success rate vs alpha_0 with 95 % intervals and the episodes behind each point; the
    chosen alpha_0 (the sweep's own, else the argument, else the paper's 0.03) marked with a red star, or a
    dashed line if it was not swept; the paper's alpha_0 as a grey line where it differs."""
    curve = sweep if isinstance(sweep, SweepCurve) else sweep_curve(sweep=sweep)
    assert curve is not None
    chosen = curve.chosen if curve.chosen is not None else (DEFAULT_ALPHA_0 if chosen is None else chosen)
    a, sr = np.array(curve.alpha), np.array(curve.rate)
    fig, ax = plt.subplots(figsize=(6.6, 4.4), dpi=dpi)
    _ci_bars(ax, a, sr, curve.lo, curve.hi, fmt="o-", color="#4c72b0", capsize=3, label="success rate, 95% CI")
    hit = np.flatnonzero(np.isclose(a, chosen, rtol=1e-6, atol=1e-12))
    if hit.size:
        i = int(hit[0])
        ax.plot(a[i], sr[i], marker="*", markersize=18, color="red", linestyle="none",
                label=f"chosen alpha_0 = {chosen:g}")
    else:
        ax.axvline(chosen, color="red", linestyle="--", label=f"chosen alpha_0 = {chosen:g} (not swept)")
    if curve.paper is not None and not math.isclose(curve.paper, chosen):
        ax.axvline(curve.paper, color="0.5", linestyle=":", label=f"paper's alpha_0 = {curve.paper:g}")
    positive = a[a > 0]
    if positive.size >= 2 and positive.max() / positive.min() > 20:
        # a wide sweep reads best on a log axis; symlog keeps an alpha_0 = 0 (no injection) point on it
        if (a > 0).all():
            ax.set_xscale("log")
        else:
            ax.set_xscale("symlog", linthresh=float(positive.min()))
    for x, y, n in zip(a, curve.hi, curve.episodes, strict=True):
        if n:
            ax.annotate(f"n={n}", (x, y), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=6.5,
                        color="0.35")
    ax.set_xlabel("base injection strength alpha_0")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.1)
    eps = sorted(set(curve.episodes))
    ax.set_title("Impact of alpha_0" + (f" ({eps[0]} episodes per point)" if len(eps) == 1 and eps[0] else ""))
    ax.legend(fontsize=7.5, loc="lower left")
    ci = "given by the run" if curve.ci_source == "given" else "Wilson score intervals"
    fig.text(0.01, 0.01, f"95% CI: {ci}; source: {curve.source}", fontsize=6.5, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def plot_latency(curves: Mapping[str, Sequence[LatencyRow]], *, min_recall: float = 0.95, dpi: float = DPI) -> Figure:
    """App. D.1(b): p50 latency vs N (log-log) of every method on the same axes, the p50-p99 range shaded;
    points whose best setting stays below ``min_recall`` are drawn hollow and the legend gives their recall.
    The legend sits beside the plot so that no curve hides under it."""
    fig = plt.figure(figsize=(9.6, 4.8), dpi=dpi)
    ax = fig.add_axes((0.08, 0.11, 0.55, 0.79))
    cmap = plt.get_cmap("tab10")
    for i, (method, rows) in enumerate(curves.items()):
        n = np.array([r.n for r in rows], dtype=float)
        p50 = np.array([r.p50_ms for r in rows])
        p99 = np.array([r.p99_ms for r in rows])
        col = cmap(i % 10)
        ours = method.startswith("cone_tree")
        ax.plot(n, p50, "-", color=col, linewidth=2.6 if method == "cone_tree" else 1.8 if ours else 1.2,
                label=method + (" (ECHO)" if method == "cone_tree" else ""), zorder=3 if ours else 2)
        ax.fill_between(n, p50, p99, color=col, alpha=0.07, linewidth=0)
        low = np.array([r.recall_at_10 < min_recall for r in rows])
        ax.scatter(n[~low], p50[~low], color=col, s=20, zorder=4)
        if low.any():
            worst = min(r.recall_at_10 for r in rows)
            ax.scatter(n[low], p50[low], facecolor="white", edgecolor=col, s=26, zorder=4,
                       label=f"{method}: recall@10 < {min_recall:g} (min {worst:.2f})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("memories N")
    ax.set_ylabel("single-query latency p50 (ms); band to p99")
    ax.set_title("Retrieval latency scaling", fontsize=11)
    ax.grid(True, which="both", alpha=0.25)
    fig.legend(*ax.get_legend_handles_labels(), loc="upper left", bbox_to_anchor=(0.65, 0.9), fontsize=7.5,
               frameon=False, title=f"per (method, N): fastest setting with\nrecall@10 >= {min_recall:g}; "
               "hollow: none reaches it", title_fontsize=7.5, alignment="left")
    return fig


# ---------------------------------------------------------------------------------------------- run results
ARM_COLOURS = {"vanilla": "#8c8c8c", "short_term": "#ccb974", "wrong_memory": "#c44e52", "swapped_memory": "#dd8452",
               "echo": "#4c72b0"}


def _arm_colour(name: str, i: int) -> str:
    return ARM_COLOURS.get(name, plt.get_cmap("tab10")(i % 10))


def plot_success_rates(rates: Sequence[Rate], *, title: str, notes: Sequence[str] = (), dpi: float = DPI) -> Figure:
    """One bar per variant or arm: success rate with its 95 % interval, the rate and the episode count
    written on the bar; ``notes`` (e.g. paired comparisons) go under the plot."""
    import textwrap

    n = len(rates)
    line_in = 0.125  # one 7-pt line of the notes block under the plot
    notes_in = 0.08 + line_in * (1 + len(notes))
    fig = plt.figure(figsize=(max(5.2, 1.05 * n + 2.2), 4.2 + notes_in), dpi=dpi)
    w, h = fig.get_figwidth(), fig.get_figheight()
    bottom_in = notes_in + 0.45  # room for the tick labels above the notes
    ax = fig.add_axes((0.8 / w, bottom_in / h, 1 - 1.0 / w, 1 - (bottom_in + 0.5) / h))  # margins in inches
    x = np.arange(n)
    ax.bar(x, [r.rate for r in rates], width=0.62, color=[_arm_colour(r.name, i) for i, r in enumerate(rates)])
    _ci_bars(ax, x, [r.rate for r in rates], [r.lo for r in rates], [r.hi for r in rates], fmt="none",
             ecolor="black", capsize=4, linewidth=1.1)
    for i, r in enumerate(rates):
        ax.text(i, r.hi + 0.015, f"{100 * r.rate:.1f}%\nn={r.episodes}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [r.name for r in rates], fontsize=8)
    ax.set_ylim(0, 1.18)
    ax.set_yticks(np.linspace(0, 1, 6), [f"{v:.0%}" for v in np.linspace(0, 1, 6)])
    ax.set_ylabel("success rate")
    ax.set_title(title, fontsize=10)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    sources = {r.ci_source for r in rates}
    lines = [f"error bars: 95% CI ({'as given by the run' if sources == {'given'} else 'Wilson score interval'}"
             f"{'; some given by the run' if len(sources) > 1 else ''}); n = episodes"]
    lines += list(notes)
    wrap = int(fig.get_figwidth() * 14)
    fig.text(0.1 / w, 0.08 / h, "\n".join(textwrap.shorten(ln, wrap) for ln in lines), fontsize=7, va="bottom",
             ha="left", color="0.25", linespacing=1.2)
    return fig


def paired_notes(mm: MemoryMatters) -> list[str]:
    """One line per paired comparison of the memory-matters protocol: wins, losses and p-value."""
    out = []
    for key, v in mm.paired.items():
        other = key.split("_vs_", 1)[1] if "_vs_" in key else key
        wins, losses = int(v.get("wins", 0)), int(v.get("losses", 0))
        p = v.get("p_value")
        out.append(f"echo vs {other}: {wins} wins, {losses} losses (paired episodes)"
                   + ("" if p is None else f", p = {p:.3g}"))
    return out


def plot_memory_matters(mm: MemoryMatters, *, dpi: float = DPI) -> Figure:
    """The memory-matters protocol: every arm's success with its 95 % CI and episodes, paired results under it."""
    tasks = f" on {len(mm.tasks)} task{'s' if len(mm.tasks) != 1 else ''}" if mm.tasks else ""
    return plot_success_rates(mm.arms, title=f"Memory matters: {mm.protocol or 'protocol'}{tasks}",
                              notes=paired_notes(mm), dpi=dpi)


def plot_lifelong(curves: Sequence[LifelongCurve], *, dpi: float = DPI) -> Figure:
    """Lifelong protocol: success by trial per arm, 95 % band shaded, episodes per trial in the legend."""
    fig, ax = plt.subplots(figsize=(6.6, 4.4), dpi=dpi)
    for i, c in enumerate(curves):
        col = _arm_colour(c.arm, i)
        ax.plot(c.trial, c.rate, "o-", color=col, linewidth=2.2 if c.arm == "echo" else 1.5,
                label=f"{c.arm} (n={c.episodes} per trial)")
        ax.fill_between(c.trial, c.lo, c.hi, color=col, alpha=0.15, linewidth=0)
    trials = sorted({t for c in curves for t in c.trial})
    ax.set_xticks(trials if len(trials) <= 15 else trials[:: max(1, len(trials) // 10)])
    ax.set_xlabel("trial (memory accumulates from trial to trial)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.08)
    ax.set_title("Lifelong: success by trial", fontsize=10)
    ax.grid(True, alpha=0.25)
    ax.legend(fontsize=7.5, loc="lower right")
    sources = {c.ci_source for c in curves}
    fig.text(0.01, 0.01, "bands: 95% CI (" + ("as given by the run" if sources == {"given"} else
             "Wilson score interval over the episodes of each trial") + ")", fontsize=6.5, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def plot_retrieval_precision(rp: RetrievalPrecision, *, dpi: float = DPI) -> Figure:
    """How often the top-1 / top-k retrieved memories come from the query's own configuration, per stage of
    the episode, one bar per phase (before / after); lookups per stage under the stage name, "n/a" where a
    phase has no lookups at a stage, the all-stages value of each phase in the panel's title."""
    stages = rp.stages
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 1.3 * len(stages) * 2 + 2), 4.6), dpi=dpi, sharey=True)
    width = 0.8 / max(1, len(rp.phases))
    colours = {"before": "#a1c9f4", "after": "#4c72b0"}
    for ax, metric, values, overall in ((axes[0], "top-1", rp.top1, rp.overall_top1),
                                        (axes[1], "top-k", rp.topk, rp.overall_topk)):
        x = np.arange(len(stages))
        for j, ph in enumerate(rp.phases):
            v = np.array([np.nan if y is None else y for y in values[ph]], dtype=float)
            off = (j - (len(rp.phases) - 1) / 2) * width
            ax.bar(x + off, v, width=width * 0.95, color=colours.get(ph, plt.get_cmap("tab10")(j)), label=ph)
            for xi, yi in zip(x + off, v, strict=True):
                ax.text(xi, (yi if np.isfinite(yi) else 0) + 0.01, f"{yi:.0%}" if np.isfinite(yi) else "n/a",
                        ha="center", va="bottom", fontsize=6.5, color="black" if np.isfinite(yi) else "0.5")
        n = [max(rp.n[ph][i] for ph in rp.phases) for i in range(len(stages))]
        ax.set_xticks(x, [f"{s}\n(n={k})" for s, k in zip(stages, n, strict=True)], fontsize=7.5)
        ax.set_ylim(0, 1.08)
        alls = ", ".join(f"{ph} {overall[ph]:.0%}" for ph in rp.phases if overall[ph] is not None)
        ax.set_title(f"{metric} from the query's configuration" + (f"\nall stages: {alls}" if alls else ""),
                     fontsize=9)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0].set_ylabel("fraction of lookups")
    fig.suptitle("Retrieval precision by stage", fontsize=10)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=len(rp.phases), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


# ---------------------------------------------------------------------------------------------- disk view
@dataclass
class DiskView:
    """Everything the Poincaré-disk figure draws, in unit-disk coordinates."""

    entry_rows: np.ndarray  # rows of the entries drawn (a seeded sample when the bank is large)
    entry_xy: np.ndarray  # [M, 2]
    entry_source: list[str]
    entry_task: list[str]
    node_ids: list[str]
    node_xy: np.ndarray  # [K, 2]
    edges: list[np.ndarray]  # parent -> child geodesics, each [S, 2]
    entry_parent_xy: np.ndarray  # [M, 2] position of each drawn entry's leaf node
    projection: PoincareProjection
    n_nodes_total: int = 0  # nodes in the tree (node_ids may stop at max_depth)
    max_depth: int | None = None


def _node_centroids(tree: TreeSnapshot, node_ids: Sequence[str], z: np.ndarray) -> np.ndarray:
    """The nodes' stored centroids; nodes without one get the Lorentzian centroid of their subtree."""
    out = np.zeros((len(node_ids), z.shape[1]))
    for i, nid in enumerate(node_ids):
        node = tree.nodes[nid]
        if node.centroid is not None:
            if np.asarray(node.centroid).shape != (z.shape[1],):
                raise ValueError(f"node {nid!r} has a centroid of shape {np.shape(node.centroid)}, entries are {z.shape[1]}-d")
            out[i] = node.centroid
        else:
            rows = tree.subtree_rows(nid)
            if not rows:
                raise ValueError(f"node {nid!r} has neither a centroid nor entries to place it by")
            out[i] = lorentz_centroid(torch.as_tensor(z[rows], dtype=torch.float64), c=tree.c).numpy()
    return out


def _zoom(proj: PoincareProjection, z: np.ndarray, fill: float, quantile: float = 0.98) -> float:
    """The radial scale that puts the ``quantile`` of the projected distances from the centroid at radius
    ``fill`` of the unit disk (``|p| = tanh(sqrt(c) s d / 2) / sqrt(c)``, rescaled to the unit disk)."""
    d = np.linalg.norm(proj.tangent(z) @ proj.components, axis=1)  # 2-D tangent norm = drawn distance
    ref = float(np.quantile(d, quantile)) if d.size else 0.0
    if ref <= 0:
        return 1.0
    return 2.0 * math.atanh(fill) / (math.sqrt(proj.c) * ref)


def poincare_view(
    tree: TreeSnapshot, *, max_depth: int | None = None, max_points: int = 3000, seed: int = 0, arc_samples: int = 12,
    fill: float | None = 0.85,
) -> DiskView:
    """Project entries and node centroids (down to ``max_depth``) with one projection fitted on the drawn
    entries; parent -> child links are geodesics sampled in the full space and then projected. ``fill``
    zooms radially so that 98 % of the drawn memories lie within that fraction of the disk's radius
    (None: no zoom; the figure states the factor)."""
    z = tree.entries.z
    if z is None:
        raise ValueError("this tree snapshot carries no vectors; the disk view needs the entries' z")
    rows = np.array(tree.subtree_rows(tree.root), dtype=np.int64)
    if rows.size == 0:
        raise ValueError("the tree holds no memories to draw")
    if rows.size > max_points:
        rows = np.sort(np.random.default_rng(seed).choice(rows, size=max_points, replace=False))
    proj = fit_poincare_projection(z[rows], c=tree.c, weights=tree.entries.count[rows])
    node_ids = [n for n in tree.preorder if max_depth is None or tree.nodes[n].depth <= max_depth]
    cents = _node_centroids(tree, node_ids, z)
    if fill is not None:
        if not 0.0 < fill < 1.0:
            raise ValueError(f"fill must lie in (0, 1), got {fill}")
        # the zoom keeps every drawn node centroid inside the fill radius too
        proj.scale = min(_zoom(proj, z[rows], fill), _zoom(proj, cents, fill, quantile=1.0))
    index = {nid: i for i, nid in enumerate(node_ids)}
    node_xy = proj.transform(cents)
    # All parent -> child geodesics in one batch: sampled in the full space, then projected.
    pairs = [(index[tree.nodes[n].parent], index[n]) for n in node_ids if tree.nodes[n].parent is not None]
    edges: list[np.ndarray] = []
    if pairs:
        pa, ch = (np.array(v, dtype=np.int64) for v in zip(*pairs, strict=True))
        rho = torch.linspace(0.0, 1.0, arc_samples, dtype=torch.float64).repeat(len(pairs))
        a = torch.as_tensor(cents[np.repeat(pa, arc_samples)])
        b = torch.as_tensor(cents[np.repeat(ch, arc_samples)])
        arcs = proj.transform(geodesic(a, b, rho, c=tree.c).numpy()).reshape(len(pairs), arc_samples, 2)
        edges = list(arcs)
    # Each entry links to the deepest drawn node on its path (its leaf unless the view is truncated).
    parent_xy = np.zeros((rows.size, 2))
    for j, r in enumerate(rows):
        nid = tree.owner_of(int(r))
        while nid is not None and nid not in index:
            nid = tree.nodes[nid].parent
        parent_xy[j] = node_xy[index[nid]] if nid is not None else np.nan
    return DiskView(
        entry_rows=rows,
        entry_xy=proj.transform(z[rows]),
        entry_source=[tree.entries.source[int(r)] or "(no source)" for r in rows],
        entry_task=[tree.task_of(int(r)) for r in rows],
        node_ids=node_ids,
        node_xy=node_xy,
        edges=edges,
        entry_parent_xy=parent_xy,
        projection=proj,
        n_nodes_total=len(tree),
        max_depth=max_depth,
    )


def _nice_rings(d_max: float) -> list[float]:
    """Two to four round hyperbolic distances below ``d_max`` for the reference circles."""
    if d_max <= 0:
        return []
    step = 10 ** math.floor(math.log10(d_max / 3))
    for m in (1, 2, 5, 10):
        if d_max / (m * step) <= 4:
            step *= m
            break
    return [k * step for k in range(1, int(d_max / step + 1e-9) + 1)][:4]


def nodes_caption(n_drawn: int, n_total: int, max_depth: int | None) -> str:
    """"34 nodes", or "28 of 34 nodes (depth <= 3)": the same words in the icicle's and the disk's title."""
    if n_drawn == n_total or max_depth is None:
        return f"{n_total} nodes"
    return f"{n_drawn} of {n_total} nodes (depth <= {max_depth})"


def plot_poincare(tree: TreeSnapshot, view: DiskView, *, dpi: float = DPI) -> Figure:
    """The memory on the Poincaré disk, coloured by task (the icicle's colours), tree nodes as diamonds
    shaded by depth, tree links drawn as geodesics; dotted circles mark distances from the centroid."""
    fig = plt.figure(figsize=(11.0, 7.6), dpi=dpi)
    ax = fig.add_axes((0.005, 0.01, 7.2 / 11.0, 7.2 / 7.6))
    ax.add_patch(Circle((0, 0), 1.0, fill=False, color="0.35", linewidth=1.0))
    proj = view.projection
    s, rc = proj.scale, math.sqrt(proj.c)
    d_drawn = np.linalg.norm(proj.tangent(tree.entries.z[view.entry_rows]) @ proj.components, axis=1)
    for d in _nice_rings(float(d_drawn.max()) if d_drawn.size else 0.0):
        r = math.tanh(rc * s * d / 2)
        ax.add_patch(Circle((0, 0), r, fill=False, color="0.6", linewidth=0.6, linestyle=":"))
        ax.text(r * math.cos(math.radians(62)), r * math.sin(math.radians(62)), f"d = {d:g}", fontsize=6.5,
                color="0.4", ha="left", va="bottom")
    colours = task_colours(tree)
    counts: dict[str, int] = {}
    for t in view.entry_task:
        counts[t] = counts.get(t, 0) + 1
    links = np.stack([view.entry_parent_xy, view.entry_xy], axis=1)
    ok = np.isfinite(links).all(axis=(1, 2))
    ax.add_collection(LineCollection(links[ok], colors="0.75", linewidths=0.3, alpha=0.5, zorder=1))
    ax.add_collection(LineCollection(view.edges, colors="0.25", linewidths=0.9, zorder=2))
    order = sorted(counts, key=lambda t: (-counts[t], t))
    for t in order:  # biggest first, so small tasks are drawn on top
        m = np.array([x == t for x in view.entry_task])
        # memories above the diamonds: a leaf's centroid often sits on its memories
        ax.scatter(view.entry_xy[m, 0], view.entry_xy[m, 1], s=11, color=colours.get(t, OTHER),
                   zorder=5, alpha=0.9, edgecolors="white", linewidths=0.3)
    sizes = np.array([tree.nodes[n].size for n in view.node_ids], dtype=float)
    depth = np.array([tree.nodes[n].depth for n in view.node_ids])
    shades = plt.get_cmap("Greys")
    d_max = max(1, int(depth.max()))
    shade = {d: shades(0.15 + 0.8 * d / d_max) for d in range(d_max + 1)}
    ax.scatter(view.node_xy[:, 0], view.node_xy[:, 1], s=14 + 46 * np.log1p(sizes) / math.log1p(max(sizes.max(), 1)),
               c=[shade[d] for d in depth], edgecolor="black", linewidth=0.6, zorder=4, marker="D", alpha=0.85)
    ax.set_xlim(-1.02, 1.02)
    ax.set_ylim(-1.02, 1.02)
    ax.set_aspect("equal")
    ax.axis("off")
    ev = proj.explained
    nodes = nodes_caption(len(view.node_ids), view.n_nodes_total or len(tree), view.max_depth)
    x_text = 7.35 / 11.0
    n_all = tree.n_memories
    drawn = f"{len(view.entry_rows)} memories" if len(view.entry_rows) == n_all else \
        f"{len(view.entry_rows)} of {n_all} memories (a seeded sample)"
    counts_line = f"{drawn}, {nodes}" if len(drawn) + len(nodes) < 42 else f"{drawn}\n{nodes}"  # fits the column
    fig.text(x_text, 0.975, f"Memory on the Poincaré disk\n{counts_line}", fontsize=11, va="top", ha="left",
             linespacing=1.3)
    fig.text(x_text, 0.86,
             f"tangent PCA at the Lorentzian centroid (the plane keeps {100 * ev.sum():.0f}%\n"
             f"of the squared tangent norm); radial zoom x{s:.2g}: a memory at\n"
             f"distance d from the centroid is drawn at |p| = tanh({s:.2g} d / 2).\n"
             "Dotted circles: distance d from the centroid in the drawn plane.", fontsize=7.5, va="top", ha="left", color="0.25")
    handles, names = _task_legend(colours, {t: counts[t] for t in order})
    fig.legend(handles, names, loc="upper left", bbox_to_anchor=(x_text - 0.01, 0.745), fontsize=7.5,
               title="task (memories drawn)", title_fontsize=8, frameon=False, alignment="left",
               handlelength=1.0, handleheight=0.7)
    from matplotlib.lines import Line2D

    node_handles = [Line2D([], [], marker="D", linestyle="none", markersize=6, markerfacecolor=shade[d],
                           markeredgecolor="black", markeredgewidth=0.6) for d in sorted(set(depth.tolist()))]
    node_names = [f"depth {d}" + (" (root)" if d == 0 else "") for d in sorted(set(depth.tolist()))]
    fig.legend(node_handles, node_names, loc="lower left", bbox_to_anchor=(x_text - 0.01, 0.02), fontsize=7.5,
               title="tree node (diamond): shade = depth,\nsize = log of memories below it", title_fontsize=8,
               frameon=False, alignment="left", ncol=2)
    return fig
