"""Per-lookup retrieval traces of an evaluation as ``traces.jsonl`` (the format ``echo_vla.viz`` reads)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def trace_records(raw: Sequence[dict[str, Any]], tree: Any) -> list[dict[str, Any]]:
    """Turn the raw traces :func:`~echo_vla.eval.protocols.evaluate` collects into ``traces.jsonl`` rows:
    hits get their instruction and sub-goal from ``tree``'s entry table, cone-tree searches their per-depth
    ``visited`` node lists."""
    from echo_vla.viz.adapter import visited_from_search_trace

    table = tree.table
    out = []
    for r in raw:
        topk = []
        for eid, score in zip(r.get("ids") or [], r.get("scores") or [], strict=False):
            i = table.index_of(eid)
            topk.append({"id": eid, "score": float(score),
                         "instruction": table.instruction[i] if i is not None else "",
                         "subgoal": table.subgoal[i] if i is not None else ""})
        retrieval = r.get("retrieval") or {}
        visited = visited_from_search_trace(retrieval) if isinstance(retrieval, dict) and "depths" in retrieval else []
        out.append({"episode": r["episode"], "step": int(r["step"]), "instruction": r.get("instruction", ""),
                    "task": r.get("task", ""), "seed": r.get("seed"), "success": r.get("success"),
                    "topk": topk, "visited": visited, "s_t": r.get("s_t"), "alpha_t": r.get("alpha_t"),
                    "beta": r.get("beta")})
    return out


def write_traces(path: str | os.PathLike[str], raw: Sequence[dict[str, Any]], tree: Any) -> Path:
    """Write ``traces.jsonl`` atomically."""
    path = Path(path)
    tmp = path.with_suffix(".jsonl.tmp")
    with tmp.open("w") as fh:
        for rec in trace_records(raw, tree):
            fh.write(json.dumps(rec) + "\n")
    os.replace(tmp, path)
    return path
