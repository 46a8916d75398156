"""Render every figure a bank (and optionally a run and a benchmark file) supports into one folder, with a
``figures.json`` that holds the numbers behind each figure (:func:`render_figures`); the figures of a run's
results from its ``summary.json`` (:func:`render_result_figures`); and :func:`write_demo_figures`, what
``echo-vla demo`` calls at its end (result figures, then ``report.html``)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from .figures import (
    plot_alpha_sweep,
    plot_depth_stats,
    plot_icicle,
    plot_latency,
    plot_lifelong,
    plot_memory_matters,
    plot_poincare,
    plot_retrieval_precision,
    plot_success_rates,
    plot_visits,
    poincare_view,
)
from .results import lifelong_curves, memory_matters, retrieval_precision, sweep_curve, variant_rates
from .runs import latency_curves, load_latency, load_sweep, load_traces
from .stats import depth_statistics, icicle_layout, node_visit_counts, visits_per_depth
from .tables import default_episode, keyframe_rule, trace_table, trace_table_csv, trace_table_markdown
from .tree import TreeSnapshot

__all__ = ["render_figures", "render_result_figures", "write_demo_figures", "default_latency", "find_sweep"]


def _save(fig, path: Path, dpi: int) -> str:
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path.name


def render_figures(
    tree: TreeSnapshot,
    out: str | Path,
    *,
    run: str | Path | None = None,
    latency: str | Path | None = None,
    max_depth: int | None = 5,
    disk_depth: int | None = None,
    max_points: int = 3000,
    chosen_alpha: float | None = None,
    min_recall: float = 0.95,
    top_k: int = 3,
    trace_episode: str | None = None,
    seed: int = 0,
    dpi: int = 150,
) -> dict[str, Any]:
    """Write the PNGs (and the trace table) into ``out``; returns (and writes as ``figures.json``) a summary:
    the files written, the data behind each figure, and the figures skipped with the reason.

    The disk view draws the nodes down to ``disk_depth`` (default: the icicle's ``max_depth``, so both
    figures count the same nodes). The trace table shows one episode, ``trace_episode`` (default: the
    successful episode with the most keyframes, a trace over its stages as in App. D.3), or every episode
    with ``trace_episode="all"``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    skipped: dict[str, str] = {}
    data: dict[str, Any] = {"n_memories": tree.n_memories, "n_nodes": len(tree), "max_depth": tree.max_depth}

    cells = icicle_layout(tree, max_depth=max_depth)
    icicle = plot_icicle(tree, cells, dpi=dpi)
    labels = icicle.icicle_labels
    files["icicle"] = _save(icicle, out / "icicle.png", dpi)
    data["icicle"] = [asdict(c) for c in cells]
    data["icicle_labels"] = {"in_cell": len(labels.text), "numbered": len(labels.key),
                             "unlabelled": len(labels.unlabelled), "drawn": sum(1 for c in cells if c.width > 0)}
    stats = depth_statistics(tree)
    files["depth_stats"] = _save(plot_depth_stats(stats, dpi=dpi), out / "depth_stats.png", dpi)
    data["depth_stats"] = stats.as_dict()
    if tree.entries.z is None:
        skipped["poincare"] = "the bank snapshot carries no vectors"
    elif tree.n_memories == 0:
        skipped["poincare"] = "the tree holds no memories"
    else:
        view = poincare_view(tree, max_depth=max_depth if disk_depth is None else disk_depth,
                             max_points=max_points, seed=seed)
        files["poincare"] = _save(plot_poincare(tree, view, dpi=dpi), out / "poincare.png", dpi)
        data["poincare"] = {"points": int(len(view.entry_rows)), "nodes": len(view.node_ids),
                            "explained": view.projection.explained.tolist(), "scale": view.projection.scale,
                            "radius": {"max": float(np.linalg.norm(view.entry_xy, axis=1).max()),
                                       "median": float(np.median(np.linalg.norm(view.entry_xy, axis=1)))},
                            "tasks": sorted(set(view.entry_task))}

    run_dir = Path(run) if run is not None else None
    if run_dir is not None and not run_dir.is_dir():
        raise ValueError(f"run folder {run_dir} does not exist")
    traces_path = run_dir / "traces.jsonl" if run_dir is not None else None
    if traces_path is not None and traces_path.is_file():
        traces = load_traces(traces_path)
        visits = visits_per_depth(traces, tree)
        if sum(visits.visits):
            files["visits"] = _save(plot_visits(visits, dpi=dpi), out / "visits.png", dpi)
            data["visits"] = visits.as_dict()
            data["node_visits"] = node_visit_counts(traces, tree)
        else:
            skipped["visits"] = "the traces list no visited tree nodes (not a cone-tree retriever?)"
        episode = default_episode(traces) if trace_episode is None else trace_episode
        rows = trace_table(traces, k=top_k, episode=None if episode == "all" else episode) if traces else []
        if rows:
            shown = [t for t in traces if episode == "all" or str(t["episode"]) == episode]
            won = {t.get("success") for t in shown}
            head = (f"Retrieval trace of episode {episode}" if episode != "all" else "Retrieval traces of every episode")
            if episode != "all":
                head += f" (query: {shown[0].get('instruction', '')!r}; success: " + \
                    ("yes" if won == {True} else "no" if won == {False} else "not recorded") + ")"
            note = f"{head}, {len(rows)} keyframes. {keyframe_rule(traces)}"
            (out / "retrieval_trace.md").write_text(note + "\n\n" + trace_table_markdown(rows, k=top_k))
            (out / "retrieval_trace.csv").write_text(trace_table_csv(rows, k=top_k))
            files["trace_table_md"] = "retrieval_trace.md"
            files["trace_table_csv"] = "retrieval_trace.csv"
            data["trace_table"] = {"episode": episode, "rows": len(rows), "note": note}
        else:
            skipped["trace_table"] = "the traces hold no retrievals"
    else:
        skipped["visits"] = skipped["trace_table"] = (
            "no --run given" if run_dir is None else f"{run_dir} has no traces.jsonl"
        )
    sweep_path = run_dir / "sweep_alpha.json" if run_dir is not None else None
    if sweep_path is not None and sweep_path.is_file():
        sweep = load_sweep(sweep_path)
        files["alpha_sweep"] = _save(plot_alpha_sweep(sweep, chosen=chosen_alpha, dpi=dpi), out / "alpha_sweep.png", dpi)
        data["alpha_sweep"] = {"points": [asdict(p) for p in sweep.points], "chosen": sweep.chosen}
    else:
        skipped["alpha_sweep"] = "no --run given" if run_dir is None else f"{run_dir} has no sweep_alpha.json"
    if latency is not None and Path(latency).is_file():
        curves = latency_curves(load_latency(latency), min_recall=min_recall)
        files["latency"] = _save(plot_latency(curves, min_recall=min_recall, dpi=dpi), out / "latency.png", dpi)
        data["latency"] = {m: [asdict(r) for r in rs] for m, rs in curves.items()}
    else:
        skipped["latency"] = "no benchmark file" if latency is None else f"no benchmark results at {latency}"

    summary = {"files": files, "skipped": skipped, "data": data}
    (out / "figures.json").write_text(json.dumps(summary, indent=1))
    return summary


# ---------------------------------------------------------------------------------------------- run results
def default_latency() -> Path | None:
    """``benchmarks/results/retrieval.json`` of the working directory, else of the source checkout this
    package runs from (an editable install), else None."""
    import echo_vla

    for base in (Path.cwd(), Path(echo_vla.__file__).resolve().parents[2]):
        p = base / "benchmarks" / "results" / "retrieval.json"
        if p.is_file():
            return p
    return None


def find_sweep(run_dir: Path) -> Path | None:
    """The run's ``sweep_alpha.json``: in the run folder or one of its stage folders."""
    direct = run_dir / "sweep_alpha.json"
    if direct.is_file():
        return direct
    found = sorted(run_dir.glob("*/sweep_alpha.json"))
    return found[0] if found else None


def render_result_figures(
    summary: Mapping[str, Any],
    out: str | Path,
    *,
    run_dir: str | Path | None = None,
    latency: str | Path | None = None,
    min_recall: float = 0.95,
    dpi: int = 150,
) -> dict[str, Any]:
    """The figures of a run's results (``summary.json``, see :mod:`.results`) into ``out``: variants and
    cross-task success, memory-matters arms, the lifelong curve, retrieval precision by stage, the alpha_0
    sweep (``summary["alpha_sweep"]``, else the run's ``sweep_alpha.json``) and the latency scaling of
    ``latency`` (default :func:`default_latency`). Every success rate carries its 95 % CI and episode
    count. Returns (and writes as ``results_figures.json``) files, data and skipped sections with why."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    skipped: dict[str, str] = {}
    data: dict[str, Any] = {}
    for key, title in (("variants", "Ablation: success per variant (held-out goal variants)"),
                       ("cross_task", "Cross-task: unseen target tasks, source-task memories only")):
        rates = variant_rates(summary, key)
        if rates:
            files[key] = _save(plot_success_rates(rates, title=title, dpi=dpi), out / f"{key}.png", dpi)
            data[key] = [r.as_dict() for r in rates]
        else:
            skipped[key] = f"the summary has no {key!r}"
    mm = memory_matters(summary)
    if mm is not None:
        files["memory_matters"] = _save(plot_memory_matters(mm, dpi=dpi), out / "memory_matters.png", dpi)
        data["memory_matters"] = {"protocol": mm.protocol, "tasks": mm.tasks, "arms": [r.as_dict() for r in mm.arms],
                                  "paired": mm.paired}
    else:
        skipped["memory_matters"] = "the summary has no 'memory_matters' (a run before that protocol)"
    curves = lifelong_curves(summary)
    if curves:
        files["lifelong"] = _save(plot_lifelong(curves, dpi=dpi), out / "lifelong.png", dpi)
        data["lifelong"] = [asdict(c) for c in curves]
    else:
        skipped["lifelong"] = "the summary has no 'lifelong'"
    rp = retrieval_precision(summary)
    if rp is not None:
        files["retrieval_precision"] = _save(plot_retrieval_precision(rp, dpi=dpi), out / "retrieval_precision.png", dpi)
        data["retrieval_precision"] = asdict(rp)
    else:
        skipped["retrieval_precision"] = "the summary has no 'retrieval_precision'"
    sweep_path = find_sweep(Path(run_dir)) if run_dir is not None else None
    curve = sweep_curve(summary, load_sweep(sweep_path) if sweep_path is not None and not summary.get("alpha_sweep")
                        else None, source=str(sweep_path.name if sweep_path else ""))
    if curve is not None:
        files["alpha_sweep"] = _save(plot_alpha_sweep(curve, dpi=dpi), out / "alpha_sweep.png", dpi)
        data["alpha_sweep"] = asdict(curve)
    else:
        skipped["alpha_sweep"] = "neither summary['alpha_sweep'] nor a sweep_alpha.json in the run"
    latency = default_latency() if latency is None else Path(latency)
    if latency is not None and latency.is_file():
        lat = latency_curves(load_latency(latency), min_recall=min_recall)
        files["latency"] = _save(plot_latency(lat, min_recall=min_recall, dpi=dpi), out / "latency.png", dpi)
        data["latency"] = {"source": str(latency), "curves": {m: [asdict(r) for r in rs] for m, rs in lat.items()}}
    else:
        skipped["latency"] = "no benchmarks/results/retrieval.json found"
    result = {"files": files, "skipped": skipped, "data": data}
    (out / "results_figures.json").write_text(json.dumps(result, indent=1))
    return result


def write_demo_figures(run_dir: str | Path, summary: Mapping[str, Any] | None = None) -> list[Path]:
    """What ``echo-vla demo`` calls once ``summary.json`` is written: the result figures into
    ``run_dir/figures`` (:func:`render_result_figures`), then ``run_dir/report.html`` (one self-contained
    page with every figure and table of the run). Returns the files written, the report last."""
    from .html_report import write_report

    run_dir = Path(run_dir)
    if summary is None:
        summary = json.loads((run_dir / "summary.json").read_text())
    res = render_result_figures(summary, run_dir / "figures", run_dir=run_dir)
    paths = [run_dir / "figures" / f for f in res["files"].values()]
    return paths + [write_report(run_dir, summary=summary)]
