"""Render every figure a bank (and optionally a run and a benchmark file) supports into one folder, with a
``figures.json`` that holds the numbers behind each figure."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt

from .figures import (
    plot_alpha_sweep,
    plot_depth_stats,
    plot_icicle,
    plot_latency,
    plot_poincare,
    plot_visits,
    poincare_view,
)
from .runs import latency_curves, load_latency, load_sweep, load_traces
from .stats import depth_statistics, icicle_layout, node_visit_counts, visits_per_depth
from .tables import default_episode, trace_table, trace_table_csv, trace_table_markdown
from .tree import TreeSnapshot

__all__ = ["render_figures"]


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
    disk_depth: int | None = 3,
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

    The trace table shows one episode, ``trace_episode`` (default: the first successful one, as App. D.3
    does), or every episode with ``trace_episode="all"``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    skipped: dict[str, str] = {}
    data: dict[str, Any] = {"n_memories": tree.n_memories, "n_nodes": len(tree), "max_depth": tree.max_depth}

    cells = icicle_layout(tree, max_depth=max_depth)
    files["icicle"] = _save(plot_icicle(tree, cells), out / "icicle.png", dpi)
    data["icicle"] = [asdict(c) for c in cells]
    stats = depth_statistics(tree)
    files["depth_stats"] = _save(plot_depth_stats(stats), out / "depth_stats.png", dpi)
    data["depth_stats"] = stats.as_dict()
    if tree.entries.z is None:
        skipped["poincare"] = "the bank snapshot carries no vectors"
    elif tree.n_memories == 0:
        skipped["poincare"] = "the tree holds no memories"
    else:
        view = poincare_view(tree, max_depth=disk_depth, max_points=max_points, seed=seed)
        files["poincare"] = _save(plot_poincare(tree, view), out / "poincare.png", dpi)
        data["poincare"] = {"points": int(len(view.entry_rows)), "nodes": len(view.node_ids),
                            "explained": view.projection.explained.tolist()}

    run_dir = Path(run) if run is not None else None
    if run_dir is not None and not run_dir.is_dir():
        raise ValueError(f"run folder {run_dir} does not exist")
    traces_path = run_dir / "traces.jsonl" if run_dir is not None else None
    if traces_path is not None and traces_path.is_file():
        traces = load_traces(traces_path)
        visits = visits_per_depth(traces)
        if sum(visits.visits):
            files["visits"] = _save(plot_visits(visits), out / "visits.png", dpi)
            data["visits"] = visits.as_dict()
            data["node_visits"] = node_visit_counts(traces, tree)
        else:
            skipped["visits"] = "the traces list no visited tree nodes (not a cone-tree retriever?)"
        episode = default_episode(traces) if trace_episode is None else trace_episode
        rows = trace_table(traces, k=top_k, episode=None if episode == "all" else episode) if traces else []
        if rows:
            (out / "retrieval_trace.md").write_text(trace_table_markdown(rows, k=top_k))
            (out / "retrieval_trace.csv").write_text(trace_table_csv(rows, k=top_k))
            files["trace_table_md"] = "retrieval_trace.md"
            files["trace_table_csv"] = "retrieval_trace.csv"
            data["trace_table"] = {"episode": episode, "rows": len(rows)}
        else:
            skipped["trace_table"] = "the traces hold no retrievals"
    else:
        skipped["visits"] = skipped["trace_table"] = (
            "no --run given" if run_dir is None else f"{run_dir} has no traces.jsonl"
        )
    sweep_path = run_dir / "sweep_alpha.json" if run_dir is not None else None
    if sweep_path is not None and sweep_path.is_file():
        sweep = load_sweep(sweep_path)
        files["alpha_sweep"] = _save(plot_alpha_sweep(sweep, chosen=chosen_alpha), out / "alpha_sweep.png", dpi)
        data["alpha_sweep"] = {"points": [asdict(p) for p in sweep.points], "chosen": sweep.chosen}
    else:
        skipped["alpha_sweep"] = "no --run given" if run_dir is None else f"{run_dir} has no sweep_alpha.json"
    if latency is not None and Path(latency).is_file():
        curves = latency_curves(load_latency(latency), min_recall=min_recall)
        files["latency"] = _save(plot_latency(curves, min_recall=min_recall), out / "latency.png", dpi)
        data["latency"] = {m: [asdict(r) for r in rs] for m, rs in curves.items()}
    else:
        skipped["latency"] = "no benchmark file" if latency is None else f"no benchmark results at {latency}"

    summary = {"files": files, "skipped": skipped, "data": data}
    (out / "figures.json").write_text(json.dumps(summary, indent=1))
    return summary
