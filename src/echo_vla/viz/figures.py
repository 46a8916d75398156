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
from .runs import AlphaSweep, LatencyRow  # noqa: E402
from .stats import DepthStats, IcicleCell, VisitStats  # noqa: E402
from .tree import TreeSnapshot  # noqa: E402

__all__ = [
    "plot_icicle",
    "plot_depth_stats",
    "plot_visits",
    "plot_alpha_sweep",
    "plot_latency",
    "DiskView",
    "poincare_view",
    "plot_poincare",
    "DEFAULT_ALPHA_0",
]

DEFAULT_ALPHA_0 = 0.03  # the paper's alpha_0 (App. D.1); marked with a red star


def _branch_colours(tree: TreeSnapshot, cells: Sequence[IcicleCell]) -> dict[str, tuple]:
    """Colour = the depth-1 branch a node belongs to; lighter with depth."""
    top = tree.nodes[tree.root].children
    cmap = plt.get_cmap("tab20" if len(top) > 10 else "tab10")
    base = {nid: cmap(i % cmap.N) for i, nid in enumerate(top)}
    out = {}
    for cell in cells:
        if cell.depth == 0:
            out[cell.node_id] = (0.55, 0.55, 0.6, 1.0)
            continue
        path = tree.path_to_root(cell.node_id)
        rgb = np.array(base[path[-2]][:3])
        t = min(0.65, 0.12 * (cell.depth - 1))
        out[cell.node_id] = (*(rgb + (1.0 - rgb) * t), 1.0)
    return out


def plot_icicle(tree: TreeSnapshot, cells: Sequence[IcicleCell], *, title: str | None = None) -> Figure:
    """Fig. 5(a): bands = depth (top to bottom), widths = subtree memory counts, most frequent sub-goal as
    label where it fits. Nodes whose subtree continues below the drawn depth get a hatched edge."""
    depth = max(c.depth for c in cells) + 1
    total = max(c.width for c in cells if c.depth == 0) or 1.0
    fig, ax = plt.subplots(figsize=(12, 0.9 * depth + 1.6))
    colours = _branch_colours(tree, cells)
    # One collection for the plain cells (add_patch per cell costs ~2 ms each on big trees); the few
    # truncated ones are added singly because a collection cannot hatch per patch.
    plain, plain_col = [], []
    for cell in cells:
        if cell.width <= 0:
            continue
        y = depth - 1 - cell.depth
        rect = Rectangle((cell.x0, y), cell.width, 0.94)
        if cell.truncated:
            rect.set(facecolor=colours[cell.node_id], edgecolor="white", linewidth=0.6, hatch="///")
            ax.add_patch(rect)
        else:
            plain.append(rect)
            plain_col.append(colours[cell.node_id])
        frac = cell.width / total
        if frac > 0.035 and cell.label:
            n_chars = max(3, int(frac * 140))
            text = cell.label if len(cell.label) <= n_chars else cell.label[: n_chars - 1] + "…"
            ax.text(cell.x0 + cell.width / 2, y + 0.47, text, ha="center", va="center", fontsize=7, clip_on=True)
    ax.add_collection(PatchCollection(plain, facecolors=plain_col, edgecolors="white", linewidths=0.6))
    ax.set_xlim(0, total)
    ax.set_ylim(0, depth)
    ax.set_yticks([depth - 1 - d + 0.47 for d in range(depth)], [f"depth {d}" for d in range(depth)])
    ax.set_xlabel("memories (subtree size)")
    ax.set_title(title or f"Consolidated memory tree: {int(total)} memories, {len(tree)} nodes")
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    fig.tight_layout()
    return fig


def plot_depth_stats(stats: DepthStats) -> Figure:
    """Fig. 5(b): node count per depth (bars) and mean subtree size (line, log axis)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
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
    ax.legend(h1 + h2, l1 + l2, loc="best", fontsize=8)
    ax.set_title("Depth statistics")
    fig.tight_layout()
    return fig


def plot_visits(visits: VisitStats) -> Figure:
    """Fig. 5(c): mean node visits per query at each depth, and the fraction of queries reaching it."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    d = np.asarray(visits.depth)
    ax.bar(d, visits.mean_per_query, color="#55a868", label="visits per query")
    ax.set_xlabel("tree depth")
    ax.set_ylabel("mean visited nodes per query")
    ax.set_xticks(d)
    ax2 = ax.twinx()
    ax2.plot(d, visits.reach_fraction, "s--", color="#c44e52", label="queries reaching depth")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("fraction of queries")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    ax.set_title(f"Retrieval visits over depth ({visits.n_queries} queries)")
    fig.tight_layout()
    return fig


def plot_alpha_sweep(sweep: AlphaSweep, *, chosen: float | None = None) -> Figure:
    """App. D.1(a): success rate vs alpha_0 with +-std bars; the chosen alpha_0 (the sweep's own, else the
    argument, else the paper's 0.03) marked with a red star, or a dashed line if it was not swept."""
    chosen = sweep.chosen if sweep.chosen is not None else (DEFAULT_ALPHA_0 if chosen is None else chosen)
    a = np.array([p.alpha_0 for p in sweep.points])
    sr = np.array([p.success_rate for p in sweep.points])
    sd = np.array([p.std for p in sweep.points])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.errorbar(a, sr, yerr=sd, fmt="o-", color="#4c72b0", capsize=3, label="success rate")
    hit = np.flatnonzero(np.isclose(a, chosen, rtol=1e-6, atol=1e-12))
    if hit.size:
        i = int(hit[0])
        ax.plot(a[i], sr[i], marker="*", markersize=18, color="red", linestyle="none",
                label=f"chosen alpha_0 = {chosen:g}")
    else:
        ax.axvline(chosen, color="red", linestyle="--", label=f"chosen alpha_0 = {chosen:g} (not swept)")
    positive = a[a > 0]
    if positive.size >= 2 and positive.max() / positive.min() > 20:
        # a wide sweep reads best on a log axis; symlog keeps an alpha_0 = 0 (no injection) point on it
        if (a > 0).all():
            ax.set_xscale("log")
        else:
            ax.set_xscale("symlog", linthresh=float(positive.min()))
    ax.set_xlabel("base injection strength alpha_0")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    eps = sorted({p.episodes for p in sweep.points})
    ax.set_title("Impact of alpha_0" + (f" ({eps[0]} episodes per point)" if len(eps) == 1 and eps[0] else ""))
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_latency(curves: Mapping[str, Sequence[LatencyRow]], *, min_recall: float = 0.95) -> Figure:
    """App. D.1(b): p50 latency vs N (log-log) per method, the p50-p99 range shaded; points whose best
    setting stays below ``min_recall`` are drawn hollow and the legend gives their recall."""
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    cmap = plt.get_cmap("tab10")
    for i, (method, rows) in enumerate(curves.items()):
        n = np.array([r.n for r in rows], dtype=float)
        p50 = np.array([r.p50_ms for r in rows])
        p99 = np.array([r.p99_ms for r in rows])
        col = cmap(i % 10)
        lw = 2.6 if method == "cone_tree" else 1.4
        ax.plot(n, p50, "-", color=col, linewidth=lw, label=method)
        ax.fill_between(n, p50, p99, color=col, alpha=0.12, linewidth=0)
        low = np.array([r.recall_at_10 < min_recall for r in rows])
        ax.scatter(n[~low], p50[~low], color=col, s=22, zorder=3)
        if low.any():
            worst = min(r.recall_at_10 for r in rows)
            ax.scatter(n[low], p50[low], facecolor="white", edgecolor=col, s=28, zorder=3,
                       label=f"{method}: recall@10 < {min_recall:g} (min {worst:.2f})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("memories N")
    ax.set_ylabel("single-query latency p50 (ms); band to p99")
    ax.set_title(f"Retrieval latency scaling (fastest setting with recall@10 >= {min_recall:g})")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.25)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------- disk view
@dataclass
class DiskView:
    """Everything the Poincaré-disk figure draws, in unit-disk coordinates."""

    entry_rows: np.ndarray  # rows of the entries drawn (a seeded sample when the bank is large)
    entry_xy: np.ndarray  # [M, 2]
    entry_source: list[str]
    node_ids: list[str]
    node_xy: np.ndarray  # [K, 2]
    edges: list[np.ndarray]  # parent -> child geodesics, each [S, 2]
    entry_parent_xy: np.ndarray  # [M, 2] position of each drawn entry's leaf node
    projection: PoincareProjection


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


def poincare_view(
    tree: TreeSnapshot, *, max_depth: int | None = None, max_points: int = 3000, seed: int = 0, arc_samples: int = 12
) -> DiskView:
    """Project entries and node centroids (down to ``max_depth``) with one projection fitted on the drawn
    entries; parent -> child links are geodesics sampled in the full space and then projected."""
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
        node_ids=node_ids,
        node_xy=node_xy,
        edges=edges,
        entry_parent_xy=parent_xy,
        projection=proj,
    )


def plot_poincare(tree: TreeSnapshot, view: DiskView) -> Figure:
    """The memory on the Poincaré disk, coloured by task (source), tree links drawn as geodesics."""
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    ax.add_patch(Circle((0, 0), 1.0, fill=False, color="0.4", linewidth=1.0))
    sources = sorted(set(view.entry_source))
    cmap = plt.get_cmap("tab20" if len(sources) > 10 else "tab10")
    colour = {s: cmap(i % cmap.N) for i, s in enumerate(sources)}
    links = np.stack([view.entry_parent_xy, view.entry_xy], axis=1)
    ok = np.isfinite(links).all(axis=(1, 2))
    ax.add_collection(LineCollection(links[ok], colors="0.75", linewidths=0.3, alpha=0.5, zorder=1))
    ax.add_collection(LineCollection(view.edges, colors="0.25", linewidths=0.9, zorder=2))
    for s in sources:
        m = np.array([src == s for src in view.entry_source])
        ax.scatter(view.entry_xy[m, 0], view.entry_xy[m, 1], s=7, color=colour[s], label=s, zorder=3, alpha=0.85)
    sizes = np.array([tree.nodes[n].size for n in view.node_ids], dtype=float)
    depth = np.array([tree.nodes[n].depth for n in view.node_ids])
    ax.scatter(view.node_xy[:, 0], view.node_xy[:, 1], s=12 + 40 * np.log1p(sizes) / math.log1p(sizes.max()),
               c=depth, cmap="Greys", edgecolor="black", linewidth=0.6, zorder=4, marker="D")
    ax.set_xlim(-1.02, 1.02)
    ax.set_ylim(-1.02, 1.02)
    ax.set_aspect("equal")
    ax.axis("off")
    ev = view.projection.explained
    ax.set_title(
        f"Memory on the Poincaré disk: {len(view.entry_rows)} memories, {len(view.node_ids)} nodes\n"
        f"tangent PCA at the Lorentzian centroid (explains {100 * ev.sum():.0f}% of squared tangent norm)",
        fontsize=9,
    )
    if len(sources) <= 20:
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, markerscale=2, title="task")
    fig.tight_layout()
    return fig
