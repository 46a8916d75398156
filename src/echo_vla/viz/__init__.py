"""Analysis and visualization of a memory bank and of eval runs (Fig. 5, App. D). See docs/viz.md.

The data side (:mod:`.tree`, :mod:`.stats`, :mod:`.runs`, :mod:`.results`, :mod:`.tables`,
:mod:`.projection`, :mod:`.explorer`) needs numpy and torch only; the PNG figures (:mod:`.figures`,
:mod:`.report`) and the run report page (:mod:`.html_report`) need matplotlib (the ``viz`` extra) and are
imported on first use. ``echo-vla demo`` ends with :func:`write_demo_figures` (result figures, then
``report.html``).
"""

from __future__ import annotations

from .adapter import load_bank, snapshot_from_tree, visited_from_search_trace
from .explorer import explorer_payload, render_explorer, write_explorer
from .projection import PoincareProjection, fit_poincare_projection, lorentz_to_poincare
from .runs import AlphaSweep, LatencyRow, SweepPoint, latency_curves, load_latency, load_sweep, load_traces
from .stats import depth_statistics, icicle_layout, node_visit_counts, visits_per_depth
from .tables import trace_table, trace_table_csv, trace_table_markdown
from .tree import EntryColumns, NodeView, TreeSnapshot

__all__ = [
    "TreeSnapshot",
    "NodeView",
    "EntryColumns",
    "snapshot_from_tree",
    "load_bank",
    "visited_from_search_trace",
    "icicle_layout",
    "depth_statistics",
    "visits_per_depth",
    "node_visit_counts",
    "lorentz_to_poincare",
    "fit_poincare_projection",
    "PoincareProjection",
    "load_traces",
    "load_sweep",
    "load_latency",
    "latency_curves",
    "AlphaSweep",
    "SweepPoint",
    "LatencyRow",
    "trace_table",
    "trace_table_markdown",
    "trace_table_csv",
    "explorer_payload",
    "render_explorer",
    "write_explorer",
    "render_figures",
    "render_result_figures",
    "write_demo_figures",
    "write_report",
]

_LAZY = {"render_figures": "report", "render_result_figures": "report", "write_demo_figures": "report",
         "write_report": "html_report"}


def __getattr__(name: str):
    if name in _LAZY:  # these need matplotlib: imported on first use
        from importlib import import_module

        return getattr(import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(name)
