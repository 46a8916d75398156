"""The figures of a run's results and the reworked tree figures: the data behind each one, 95 % intervals
and episode counts on every success rate, and no label that is cut, leaves the figure or overlaps another
(measured with matplotlib's renderer)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib
import numpy as np
import pytest
import torch

matplotlib.use("Agg")

from matplotlib.text import Text  # noqa: E402

from cli_text import words
from echo_vla.geometry import dist, expmap, expmap0, lorentz_centroid, lorentz_norm, project_tangent  # noqa: E402
from echo_vla.viz import EntryColumns, NodeView, TreeSnapshot, icicle_layout, visits_per_depth  # noqa: E402
from echo_vla.viz.adapter import snapshot_from_tree  # noqa: E402
from echo_vla.viz.demo import demo_traces, demo_tree  # noqa: E402
from echo_vla.viz.results import (  # noqa: E402
    Z95,
    lifelong_curves,
    memory_matters,
    rate_from,
    retrieval_precision,
    sweep_curve,
    variant_rates,
    wilson_interval,
)
from echo_vla.viz.runs import parse_sweep  # noqa: E402
from echo_vla.viz.stats import node_captions  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"


def synthetic_summary(*, full: bool = True) -> dict:
    """A summary.json as the demo writes it, with issue 13's sections when ``full``."""
    s = {
        "config": {"env": "metaworld"},
        "variants": {v: {"success_rate": r, "std": 0.02, "episodes": 105, "mean_steps": 70.0,
                         "per_task": {"metaworld:reach-v3": 1.0, "metaworld:push-v3": r - 0.1}}
                     for v, r in [("vanilla", 0.8667), ("cone_tree", 0.8857), ("echo", 0.8952)]},
        "cross_task": {"vanilla": {"success_rate": 0.0, "std": 0.0, "episodes": 45},
                       "echo": {"success_rate": 0.0, "std": 0.0, "episodes": 45}},
        "stages": {"demos": {"seconds": 11.3, "cached": False}, "figures": {"seconds": 2.0, "cached": True}},
        "wall_s": 400.0, "date": "2026-12-15", "machine": {"processor": "test cpu", "threads": 1},
    }
    if full:
        s["memory_matters"] = {
            "protocol": "aliased goals", "tasks": ["metaworld:reach-v3", "metaworld:push-v3"],
            "arms": {"echo": {"success_rate": 0.7, "ci95": [0.6, 0.78], "episodes": 120},
                     "wrong_memory": {"success_rate": 0.3, "episodes": 120},
                     "vanilla": {"success_rate": 0.5, "episodes": 120},
                     "short_term": {"success_rate": 0.52, "episodes": 120}},
            "paired": {"echo_vs_vanilla": {"wins": 30, "losses": 6, "p_value": 0.0001},
                       "echo_vs_wrong_memory": {"wins": 50, "losses": 2, "p_value": 1e-9}},
        }
        s["lifelong"] = {"arms": {
            "vanilla": {"success_by_trial": [0.5, 0.5, 0.52, 0.5], "episodes": 30},
            "echo": {"success_by_trial": [0.5, 0.6, 0.7, 0.75],
                     "ci95_by_trial": [[0.3, 0.7], [0.4, 0.8], [0.5, 0.85], [0.55, 0.9]], "episodes": 30}}}
        s["retrieval_precision"] = {
            "before": {"top1_same_config": 0.4, "topk_same_config": 0.35,
                       "by_stage": {"reach": {"top1": 0.5, "topk": 0.4, "n": 40},
                                    "grasp": {"top1": 0.3, "topk": 0.3, "n": 30}}},
            "after": {"top1_same_config": 0.8, "topk_same_config": 0.7,
                      "by_stage": {"reach": {"top1": 0.9, "topk": 0.8, "n": 40},
                                   "grasp": {"top1": 0.7, "topk": 0.6, "n": 30},
                                   "place": {"top1": 0.75, "topk": 0.6, "n": 20}}}}
        s["alpha_sweep"] = {"alphas": [0.1, 0.0, 0.03, 0.3],
                            "arms": {"echo": {"success_rate": [0.6, 0.5, 0.65, 0.1], "episodes": 60}},
                            "chosen": 0.03, "paper": 0.03}
    return s


# ---------------------------------------------------------------------------------------------- text extents
def _in_view(axis, locs) -> np.ndarray:
    lo, hi = sorted(axis.get_view_interval())
    span = hi - lo
    return (np.asarray(locs) >= lo - 1e-9 * span) & (np.asarray(locs) <= hi + 1e-9 * span)


def text_problems(fig, cells=None) -> list[tuple[str, str]]:
    """Every drawn text of ``fig`` checked with the renderer: not cut ("…" / "..."), inside the figure,
    inside its icicle cell (texts with gid ``node:ID``, given ``cells``), and not overlapping another text."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    ticks = set()
    drawn: list[Text] = []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            for minor in (False, True):
                labels = axis.get_ticklabels(minor=minor)
                ticks |= {id(t) for t in labels}
                if not axis.get_visible() or not ax.axison:  # a twinx's shared x axis, ax.axis("off")
                    continue
                locs = axis.get_minorticklocs() if minor else axis.get_majorticklocs()
                keep = _in_view(axis, locs[: len(labels)])
                drawn += [t for t, k in zip(labels, keep, strict=False) if k]
    drawn += [t for t in fig.findobj(Text) if id(t) not in ticks]
    boxes = []
    out = []
    fb = fig.bbox
    by_id = {c.node_id: c for c in cells or []}
    for t in drawn:
        s = t.get_text()
        if not t.get_visible() or not s.strip():
            continue
        bb = t.get_window_extent(r)
        if bb.width <= 0:
            continue
        if "…" in s or s.rstrip().endswith("..."):
            out.append(("cut", s))
        if bb.x0 < fb.x0 - 1 or bb.x1 > fb.x1 + 1 or bb.y0 < fb.y0 - 1 or bb.y1 > fb.y1 + 1:
            out.append(("outside the figure", s))
        gid = t.get_gid() or ""
        if gid.startswith("node:") and gid[5:] in by_id:
            c, ax = by_id[gid[5:]], t.axes
            depth = int(ax.get_ylim()[1])
            (x0, y0), (x1, y1) = ax.transData.transform([(c.x0, depth - 1 - c.depth),
                                                          (c.x0 + c.width, depth - 1 - c.depth + 0.94)])
            if bb.x0 < x0 or bb.x1 > x1 or bb.y0 < y0 or bb.y1 > y1:
                out.append(("outside its cell", s))
        boxes.append((s, bb))
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i][1], boxes[j][1]
            if min(a.x1, b.x1) - max(a.x0, b.x0) > 1 and min(a.y1, b.y1) - max(a.y0, b.y0) > 1:
                out.append(("overlaps", f"{boxes[i][0]!r} / {boxes[j][0]!r}"))
    return out


def test_the_text_check_catches_cut_outside_and_overlapping_labels():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.set_xticks([0, 0.01], ["a long tick label", "another long one"])
    ax.text(0.5, 0.5, "pick up…")
    fig.text(0.95, 0.5, "runs off the right edge")
    found = {kind for kind, _ in text_problems(fig)}
    assert found == {"cut", "outside the figure", "overlaps"}
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- intervals
def _wilson_by_inversion(p: float, n: int) -> tuple[float, float]:
    """The Wilson interval by its definition: the p0 with |p - p0| <= z sqrt(p0 (1 - p0) / n)."""
    grid = np.linspace(0, 1, 2_000_001)
    ok = np.abs(p - grid) <= Z95 * np.sqrt(grid * (1 - grid) / n)
    return float(grid[ok].min()), float(grid[ok].max())


@pytest.mark.parametrize("p, n", [(0.0, 10), (0.5, 10), (0.8952, 105), (1.0, 105), (0.3, 7)])
def test_wilson_interval(p, n):
    lo, hi = wilson_interval(p, n)
    elo, ehi = _wilson_by_inversion(p, n)
    assert lo == pytest.approx(elo, abs=2e-6) and hi == pytest.approx(ehi, abs=2e-6)
    assert 0 <= lo <= p <= hi <= 1


def test_rates_carry_given_or_wilson_intervals():
    s = synthetic_summary()
    rates = variant_rates(s)
    assert [r.name for r in rates] == ["vanilla", "cone_tree", "echo"]
    assert all(r.ci_source == "wilson" and r.episodes == 105 for r in rates)
    assert (rates[2].lo, rates[2].hi) == pytest.approx(wilson_interval(0.8952, 105))
    # 0 of 45: the interval is not degenerate
    cross = variant_rates(s, "cross_task")
    assert cross[0].lo == 0.0 and cross[0].hi == pytest.approx(Z95**2 / (45 + Z95**2))
    assert rate_from("x", 0.5, 10, [0.2, 0.8]).ci_source == "given"
    for bad in ([0.6, 0.4], [0.1], [-0.1, 0.5]):
        with pytest.raises(ValueError, match="interval"):
            rate_from("x", 0.5, 10, bad)
    assert variant_rates({}, "variants") == []


def test_memory_matters_orders_arms_and_keeps_given_intervals():
    mm = memory_matters(synthetic_summary())
    assert [a.name for a in mm.arms] == ["vanilla", "short_term", "wrong_memory", "echo"]
    echo = mm.arms[-1]
    assert (echo.lo, echo.hi, echo.ci_source, echo.episodes) == (0.6, 0.78, "given", 120)
    assert mm.arms[0].ci_source == "wilson"
    assert mm.paired["echo_vs_vanilla"] == {"wins": 30.0, "losses": 6.0, "p_value": 0.0001}
    s = synthetic_summary()
    s["memory_matters"]["arms"]["recency"] = {"success_rate": 0.4, "episodes": 120}
    assert [a.name for a in memory_matters(s).arms][-2:] == ["recency", "echo"]  # echo stays last
    assert memory_matters(synthetic_summary(full=False)) is None


def test_lifelong_curves_bands():
    curves = lifelong_curves(synthetic_summary())
    assert [c.arm for c in curves] == ["vanilla", "echo"]
    van, echo = curves
    assert van.trial == [1, 2, 3, 4] and van.ci_source == "wilson"
    assert (van.lo[2], van.hi[2]) == pytest.approx(wilson_interval(0.52, 30))
    assert echo.ci_source == "given" and echo.lo == [0.3, 0.4, 0.5, 0.55]
    bad = synthetic_summary()
    bad["lifelong"]["arms"]["echo"]["ci95_by_trial"] = [[0.1, 0.9]]
    with pytest.raises(ValueError, match="1 intervals for 4 trials"):
        lifelong_curves(bad)
    assert lifelong_curves(synthetic_summary(full=False)) == []


def test_retrieval_precision_aligns_stages_across_phases():
    rp = retrieval_precision(synthetic_summary())
    assert rp.phases == ["before", "after"] and rp.stages == ["reach", "grasp", "place"]
    assert rp.top1["before"] == [0.5, 0.3, None] and rp.top1["after"] == [0.9, 0.7, 0.75]
    assert rp.n["before"] == [40, 30, 0] and rp.overall_topk == {"before": 0.35, "after": 0.7}


def test_sweep_curve_from_the_summary_or_a_sweep_file():
    c = sweep_curve(synthetic_summary())
    assert c.alpha == [0.0, 0.03, 0.1, 0.3] and c.rate == [0.5, 0.65, 0.6, 0.1]
    assert c.chosen == 0.03 and c.episodes == [60] * 4 and c.source == "summary.alpha_sweep"
    assert (c.lo[1], c.hi[1]) == pytest.approx(wilson_interval(0.65, 60))
    sw = parse_sweep([{"alpha_0": 0.03, "success_rate": 0.6, "std": 0.1, "episodes": 20},
                      {"alpha_0": 0.0, "success_rate": 0.5, "std": 0.1, "episodes": 20}])
    f = sweep_curve(None, sw)
    assert f.alpha == [0.0, 0.03] and f.ci_source == "wilson" and f.episodes == [20, 20]
    assert sweep_curve(synthetic_summary(full=False)) is None


# ---------------------------------------------------------------------------------------------- result figures
def _errorbars(ax) -> list[tuple[float, float, float]]:
    """(x, low end, high end) of every error bar drawn on ``ax``."""
    out = []
    for cont in ax.containers:
        if type(cont).__name__ != "ErrorbarContainer":
            continue
        for coll in cont.lines[2]:
            for seg in coll.get_segments():
                out.append((float(seg[0][0]), float(min(seg[0][1], seg[1][1])), float(max(seg[0][1], seg[1][1]))))
    return sorted(out)


def test_success_bars_draw_each_interval_and_episode_count():
    import matplotlib.pyplot as plt

    from echo_vla.viz.figures import plot_memory_matters, plot_success_rates

    rates = variant_rates(synthetic_summary())
    fig = plot_success_rates(rates, title="t")
    ax = fig.axes[0]
    np.testing.assert_allclose(_errorbars(ax), [(i, r.lo, r.hi) for i, r in enumerate(rates)], atol=1e-9)
    texts = [t.get_text() for t in ax.texts]
    assert texts == [f"{100 * r.rate:.1f}%\nn=105" for r in rates]
    assert text_problems(fig) == []
    plt.close(fig)
    mm = memory_matters(synthetic_summary())
    fig = plot_memory_matters(mm)
    np.testing.assert_allclose(_errorbars(fig.axes[0]), [(i, a.lo, a.hi) for i, a in enumerate(mm.arms)], atol=1e-9)
    notes = " ".join(t.get_text() for t in fig.texts)
    assert "echo vs vanilla: 30 wins, 6 losses (paired episodes), p = 0.0001" in notes
    assert "echo vs wrong_memory: 50 wins, 2 losses" in notes
    assert text_problems(fig) == []
    plt.close(fig)


def test_lifelong_precision_and_sweep_figures():
    import matplotlib.pyplot as plt

    from echo_vla.viz.figures import plot_alpha_sweep, plot_lifelong, plot_retrieval_precision

    curves = lifelong_curves(synthetic_summary())
    fig = plot_lifelong(curves)
    ax = fig.axes[0]
    bands = [c for c in ax.collections if type(c).__name__ in ("PolyCollection", "FillBetweenPolyCollection")]
    assert len(bands) == 2
    for band, c in zip(bands, curves, strict=True):
        ys = band.get_paths()[0].vertices[:, 1]
        assert min(ys) == pytest.approx(min(c.lo)) and max(ys) == pytest.approx(max(c.hi))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["vanilla (n=30 per trial)", "echo (n=30 per trial)"]
    assert text_problems(fig) == []
    plt.close(fig)

    rp = retrieval_precision(synthetic_summary())
    fig = plot_retrieval_precision(rp)
    heights = sorted(round(p.get_height(), 6) for p in fig.axes[0].patches if np.isfinite(p.get_height()))
    assert heights == sorted([0.5, 0.3, 0.9, 0.7, 0.75])  # the "before" bar of 'place' is missing, not 0
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["reach\n(n=40)", "grasp\n(n=30)", "place\n(n=20)"]
    assert text_problems(fig) == []
    plt.close(fig)

    curve = sweep_curve(synthetic_summary())
    fig = plot_alpha_sweep(curve)
    ax = fig.axes[0]
    np.testing.assert_allclose(_errorbars(ax), sorted(zip(curve.alpha, curve.lo, curve.hi, strict=True)), atol=1e-9)
    star = [ln for ln in ax.get_lines() if ln.get_marker() == "*"]
    assert list(star[0].get_xdata()) == [0.03] and list(star[0].get_ydata()) == [0.65]
    assert [t.get_text() for t in ax.texts] == ["n=60"] * 4
    assert text_problems(fig) == []
    plt.close(fig)


def test_render_result_figures_and_skips(tmp_path):
    from echo_vla.viz.report import render_result_figures

    lat = tmp_path / "retrieval.json"
    lat.write_text(json.dumps([{"method": m, "n": n, "param": "", "recall_at_10": 1.0, "p50_ms": n * f,
                                "p99_ms": 2 * n * f} for m, f in [("flat", 1e-4), ("cone_tree", 1e-6),
                                                                   ("faiss_hnsw_ip", 2e-6), ("usearch_ip", 3e-6)]
                               for n in (1000, 10000)]))
    res = render_result_figures(synthetic_summary(), tmp_path / "figs", latency=lat)
    assert res["skipped"] == {}
    assert set(res["files"]) == {"variants", "cross_task", "memory_matters", "lifelong", "retrieval_precision",
                                 "alpha_sweep", "latency"}
    for f in res["files"].values():
        assert (tmp_path / "figs" / f).read_bytes()[:8] == PNG
    saved = json.loads((tmp_path / "figs" / "results_figures.json").read_text())
    assert saved["data"]["memory_matters"]["arms"][-1]["hi"] == 0.78
    assert set(saved["data"]["latency"]["curves"]) == {"flat", "cone_tree", "faiss_hnsw_ip", "usearch_ip"}
    bare = render_result_figures(synthetic_summary(full=False), tmp_path / "bare", latency=tmp_path / "none.json")
    assert set(bare["files"]) == {"variants", "cross_task"}
    assert set(bare["skipped"]) == {"memory_matters", "lifelong", "retrieval_precision", "alpha_sweep", "latency"}
    # without summary["alpha_sweep"], the run's sweep_alpha.json (in a stage folder) is used
    run = tmp_path / "run"
    (run / "sweep").mkdir(parents=True)
    (run / "sweep" / "sweep_alpha.json").write_text(json.dumps(
        [{"alpha_0": 0.0, "success_rate": 0.5, "std": 0.1, "episodes": 30},
         {"alpha_0": 0.03, "success_rate": 0.6, "std": 0.1, "episodes": 30}]))
    res = render_result_figures(synthetic_summary(full=False), tmp_path / "s", run_dir=run, latency=lat)
    assert res["data"]["alpha_sweep"]["alpha"] == [0.0, 0.03] and res["data"]["alpha_sweep"]["ci_source"] == "wilson"


# ---------------------------------------------------------------------------------------------- tree figures
@pytest.fixture(scope="module")
def tree():
    return demo_tree(300, seed=0)


@pytest.fixture(scope="module")
def snap(tree):
    return snapshot_from_tree(tree)


def _task_tree() -> TreeSnapshot:
    """A small tree of Meta-World-like memories: a root over 3 tasks, one branch mixing two of them."""
    ins = ["open the door"] * 6 + ["close the drawer"] * 4 + ["pick up the puck and place it at the goal"] * 8
    sg = ([f"open the door: {s}" for s in ["near object"] * 3 + ["success"] * 3]
          + ["close the drawer: success"] * 4
          + [f"pick up the puck and place it at the goal: {s}" for s in ["near object"] * 3 + ["grasp success"] * 5])
    n = len(ins)
    entries = EntryColumns(ids=[f"e{i}" for i in range(n)], instruction=ins, subgoal=sg, source=["mw"] * n,
                           count=np.ones(n, np.int64))
    nodes = [NodeView("r", None), NodeView("mix", "r"), NodeView("door", "mix", entries=list(range(6))),
             NodeView("drawer", "mix", entries=list(range(6, 10))), NodeView("pick", "r"),
             NodeView("near", "pick", entries=[10, 11, 12]), NodeView("grasp", "pick", entries=[13, 14, 15, 16, 17])]
    return TreeSnapshot(nodes, entries)


def test_captions_are_honest_about_tasks():
    t = _task_tree()
    assert node_captions(t, "r") == ("all 3 tasks", "all 3 tasks")
    assert node_captions(t, "mix") == ("2 tasks: open the door, close the drawer", "2 tasks mixed")
    # a one-task node under a mixed parent names its task; under a one-task parent only its sub-goal
    assert node_captions(t, "door") == ("open the door: near object", "near object")
    assert node_captions(t, "grasp") == ("grasp success", "grasp success")
    cells = {c.node_id: c for c in icicle_layout(t)}
    assert (cells["r"].n_tasks, cells["mix"].n_tasks, cells["pick"].n_tasks) == (3, 2, 1)
    assert cells["pick"].caption == "pick up the puck and place it at the goal: grasp success"


@pytest.mark.parametrize("which", ["tasks", "demo"])
def test_icicle_labels_are_never_cut(which, snap):
    import matplotlib.pyplot as plt

    from echo_vla.viz.figures import plot_icicle, task_colours

    t = _task_tree() if which == "tasks" else snap
    cells = icicle_layout(t, max_depth=5)
    fig = plot_icicle(t, cells)
    labels = fig.icicle_labels
    drawn = {c.node_id for c in cells if c.width > 0 and c.caption}
    # every captioned cell is written in full, numbered with its caption under the plot, or counted there
    assert set(labels.text) | set(labels.key) | set(labels.unlabelled) == drawn
    assert not (set(labels.text) & set(labels.key))
    by_id = {c.node_id: c for c in cells}
    for nid, text in labels.text.items():
        assert " ".join(text.split("\n")) in (by_id[nid].caption, by_id[nid].short)
    key_text = "\n".join(t_.get_text() for t_ in fig.texts)
    for nid, k in labels.key.items():  # the key gives the whole caption, with the task for one-task nodes
        full = by_id[nid].caption if by_id[nid].n_tasks > 1 else t.display_label(nid)
        assert f"{k}  {full}" in key_text.split("\n")
    assert list(labels.key.values()) == list(range(1, len(labels.key) + 1))
    if labels.unlabelled:
        assert f"{len(labels.unlabelled)} narrower cell" in key_text
    assert text_problems(fig, cells) == []
    # the root is labelled for what it holds, and the legend has one colour per task
    assert labels.text[t.root] == f"all {len(t.task_counts(t.root))} tasks"
    legend = [x.get_text() for x in fig.legends[0].get_texts()]
    assert legend[: len(task_colours(t))] == [f"{name} ({n})" for name, n in t.task_counts(t.root)]
    assert "several tasks (the caption says how many)" in legend
    plt.close(fig)
    if which == "tasks":
        assert labels.key == {} and labels.unlabelled == []  # everything fits in a 12-inch figure


def test_projection_zoom_scales_in_plane_distances():
    from echo_vla.viz.projection import fit_poincare_projection

    g = torch.Generator().manual_seed(0)
    mu = expmap0(torch.randn(1, 8, generator=g, dtype=torch.float64))[0]
    basis = project_tangent(mu.expand(2, -1), torch.randn(2, 9, generator=g, dtype=torch.float64))
    basis = basis / lorentz_norm(basis, keepdim=True)
    coef = torch.randn(40, 2, generator=g, dtype=torch.float64) * 0.2
    coef -= coef.mean(0)
    z = expmap(mu.expand(40, -1), coef @ basis).numpy()
    proj = fit_poincare_projection(z)
    proj.scale = 3.5
    d_disk = 2 * np.arctanh(np.linalg.norm(proj.transform(z), axis=1))
    centre = lorentz_centroid(torch.from_numpy(z)).numpy()
    d_true = dist(torch.from_numpy(centre).expand(40, -1), torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(d_disk, 3.5 * d_true, rtol=1e-6, atol=1e-8)


def test_poincare_view_uses_the_disk_and_counts_what_the_icicle_counts(snap):
    import matplotlib.pyplot as plt

    from echo_vla.viz.figures import plot_poincare, poincare_view

    view = poincare_view(snap, max_depth=5, fill=0.85)
    r = np.linalg.norm(view.entry_xy, axis=1)
    rn = np.linalg.norm(view.node_xy, axis=1)
    # 98 % of the memories within 0.85 of the radius, the widest quantile exactly there unless a node
    # centroid needed more room; nothing outside the disk
    assert np.quantile(r, 0.98) <= 0.85 + 1e-6 and max(r.max(), rn.max()) < 1
    assert np.isclose(np.quantile(r, 0.98), 0.85, atol=1e-3) or np.isclose(rn.max(), 0.85, atol=1e-3)
    assert np.median(r) > 0.3  # the points spread over the disk, not within a quarter of it
    flat = poincare_view(snap, max_depth=5, fill=None)
    assert flat.projection.scale == 1.0 and view.projection.scale != 1.0
    assert len(view.node_ids) == len(snap) == view.n_nodes_total
    fig = plot_poincare(snap, view)
    legends = fig.legends
    tasks = [t.get_text() for t in legends[0].get_texts()]
    counts = {}
    for t in view.entry_task:
        counts[t] = counts.get(t, 0) + 1
    assert sorted(tasks) == sorted(f"{t} ({n})" for t, n in counts.items())  # what is drawn, with counts
    depths = sorted({snap.nodes[n].depth for n in view.node_ids})
    assert [t.get_text() for t in legends[1].get_texts()] == [f"depth {d}" + (" (root)" if d == 0 else "")
                                                              for d in depths]
    title = fig.texts[0].get_text()
    assert title.split("\n")[1] == f"{len(view.entry_rows)} memories, {len(snap)} nodes"
    assert f"x{view.projection.scale:.2g}" in fig.texts[1].get_text()
    assert text_problems(fig) == []
    plt.close(fig)
    cut = poincare_view(snap, max_depth=2)
    from echo_vla.viz.figures import nodes_caption

    assert nodes_caption(len(cut.node_ids), len(snap), 2) == f"{len(cut.node_ids)} of {len(snap)} nodes (depth <= 2)"


def test_visits_state_where_nothing_is_pruned(tree, snap):
    import matplotlib.pyplot as plt

    from echo_vla.viz.figures import plot_visits, visits_finding

    traces = demo_traces(tree, 24, seed=1)
    vs = visits_per_depth(traces, snap)
    per_depth = [sum(1 for n in snap.nodes.values() if n.depth == d) for d in vs.depth]
    assert vs.n_nodes == per_depth
    for d in vs.depth:
        full = sum(len(set(t["visited"][d])) == per_depth[d] for t in traces if len(t["visited"]) > d)
        assert vs.all_fraction[d] == pytest.approx(full / 24)
    assert vs.all_fraction[0] == 1.0 and vs.all_fraction[1] == 1.0  # beam width 3 >= the root's 3 children
    finding = visits_finding(vs)
    full_depths = [d for d in vs.depth if d > 0 and vs.all_fraction[d] == 1.0]
    assert finding.startswith("Every query scores all nodes at depth")
    assert all(f"{per_depth[d]}" in finding for d in full_depths)
    fig = plot_visits(vs)
    assert finding in " ".join(t.get_text().replace("\n", " ") for t in fig.texts)
    # the legend covers no marker of the reach-fraction line
    fig.canvas.draw()
    leg = fig.legends[0].get_window_extent()
    line = fig.axes[1].get_lines()[0]
    pts = line.get_transform().transform(np.column_stack([line.get_xdata(), line.get_ydata()]))
    assert not any(leg.contains(x, y) for x, y in pts)
    assert text_problems(fig) == []
    plt.close(fig)


def test_depth_stats_and_latency_figures_read_cleanly(snap):
    import matplotlib.pyplot as plt

    from echo_vla.viz import depth_statistics, latency_curves
    from echo_vla.viz.figures import plot_depth_stats, plot_latency
    from echo_vla.viz.runs import load_latency

    fig = plot_depth_stats(depth_statistics(snap))
    assert text_problems(fig) == []
    plt.close(fig)
    bench = Path(__file__).resolve().parent.parent / "benchmarks" / "results" / "retrieval.json"
    curves = latency_curves(load_latency(bench))
    assert {"cone_tree", "flat", "faiss_hnsw_ip", "hnswlib_ip", "usearch_ip"} <= set(curves)  # the peers
    fig = plot_latency(curves)
    ax = fig.axes[0]
    assert {ln.get_label() for ln in ax.get_lines()} >= {"cone_tree (ECHO)", "flat", "hnswlib_ip"}
    assert len(fig.axes) == 1  # one set of axes for all methods
    assert text_problems(fig) == []
    plt.close(fig)


def test_disk_fill_must_be_inside_the_disk(snap):
    from echo_vla.viz.figures import poincare_view

    with pytest.raises(ValueError, match="fill"):
        poincare_view(snap, fill=1.0)
    assert math.isfinite(poincare_view(snap, max_points=50).projection.scale)


# ---------------------------------------------------------------------------------------------- report page
def test_report_page_without_figures_or_sections(tmp_path):
    from echo_vla.viz.html_report import render_report

    run = tmp_path / "run"
    run.mkdir()
    page = render_report(run, synthetic_summary(full=False))
    assert "<img" not in page and "http" not in page
    for name in ("memory_matters", "lifelong", "retrieval_precision", "alpha_sweep", "icicle", "latency"):
        assert f'data-skipped="{name}"' in page
    assert "<td>echo</td><td class=\"num\">89.5%</td>" in page  # the tables need no figure
    evil = synthetic_summary(full=False)
    evil["variants"] = {"<script>alert(1)</script>": {"success_rate": 0.5, "episodes": 4}}
    assert "<script>alert" not in render_report(run, evil)


def test_cli_report(tmp_path):
    from typer.testing import CliRunner

    from echo_vla.cli import app

    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps(synthetic_summary()))
    res = CliRunner().invoke(app, ["report", str(run)])
    assert res.exit_code == 0, res.output
    assert "memory_matters" in res.output and (run / "figures" / "memory_matters.png").read_bytes()[:8] == PNG
    page = (run / "report.html").read_text()
    assert page.count('<figure data-figure="') == len(json.loads((run / "figures" / "results_figures.json")
                                                                 .read_text())["files"])
    res = CliRunner().invoke(app, ["report", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "no summary.json" in words(res.output)
