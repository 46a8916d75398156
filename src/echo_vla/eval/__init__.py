"""Evaluation: batched rollouts, the paper's protocols (Table 1, Table 3, Fig. 3), result tables, the demo.

Heavy submodules load on first use (``from echo_vla.eval import run_demo``)."""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "DemoConfig": "demo", "run_demo": "demo", "summary_markdown": "demo",
    "ProtocolConfig": "protocols", "VariantSpec": "protocols", "evaluate": "protocols", "evaluate_all": "protocols",
    "EpisodeOutcome": "results", "VariantResult": "results", "aggregate": "results", "markdown_table": "results",
    "TinyPi0BatchPolicy": "rollouts", "run_batch": "rollouts",
    "Stack": "stack", "load_stack": "stack", "run_alpha_sweep": "stack",
    "StageRunner": "stages", "write_traces": "traces",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
