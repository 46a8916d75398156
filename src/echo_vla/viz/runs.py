"""Loaders for what eval runs and benchmarks write: retrieval traces, alpha_0 sweeps, latency rows.

Formats (documented in docs/viz.md):

* ``traces.jsonl`` — one JSON object per control step that searched the memory:
  ``{"episode", "step", "instruction", "topk": [{"id", "instruction", "subgoal", "score"}, ...],
  "visited": [[node ids at depth 0], [at depth 1], ...]}``; optional ``"subgoal"`` (the sub-goal being
  executed) and ``"keyframe"`` (a semantic keyframe label, or true) pick the rows of the trace table.
* ``sweep_alpha.json`` — a list of ``{"alpha_0", "success_rate", "std", "episodes"}`` or an object
  ``{"points": [...], "chosen": 0.03}``.
* ``benchmarks/results/retrieval.json`` — a list of ``{"method", "n", "param", "recall_at_10", "p50_ms",
  "p99_ms"}``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "load_traces",
    "validate_trace",
    "SweepPoint",
    "AlphaSweep",
    "load_sweep",
    "parse_sweep",
    "LatencyRow",
    "load_latency",
    "parse_latency",
    "latency_curves",
]


def _read_json(path: Path, what: str) -> Any:
    """A JSON file's content; ``ValueError`` naming the file when it is missing or not JSON."""
    if not path.is_file():
        raise ValueError(f"no {what} at {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg})") from None


# ---------------------------------------------------------------------------------------------- traces
def validate_trace(obj: Any, where: str) -> dict[str, Any]:
    """Check one trace record's shape; returns it as a dict. Raises ``ValueError`` naming the problem."""
    if not isinstance(obj, Mapping):
        raise ValueError(f"{where}: a trace record must be a JSON object, got {type(obj).__name__}")
    for key in ("episode", "step", "topk", "visited"):
        if key not in obj:
            raise ValueError(f"{where}: trace record has no {key!r} field")
    if not isinstance(obj["topk"], list):
        raise ValueError(f"{where}: 'topk' must be a list")
    for j, hit in enumerate(obj["topk"]):
        if not isinstance(hit, Mapping) or "id" not in hit or "score" not in hit:
            raise ValueError(f"{where}: topk[{j}] must be an object with at least 'id' and 'score'")
        if not isinstance(hit["score"], (int, float)) or isinstance(hit["score"], bool):
            raise ValueError(f"{where}: topk[{j}].score must be a number")
    if not isinstance(obj["visited"], list) or not all(isinstance(v, list) for v in obj["visited"]):
        raise ValueError(f"{where}: 'visited' must be a list of per-depth lists of node ids")
    return dict(obj)


def load_traces(path: str | Path) -> list[dict[str, Any]]:
    """Read ``traces.jsonl`` (or a run folder holding one); blank lines are skipped."""
    path = Path(path)
    if path.is_dir():
        path = path / "traces.jsonl"
    if not path.is_file():
        raise ValueError(f"no retrieval traces at {path}")
    out = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{lineno}: not valid JSON ({exc.msg})") from None
            out.append(validate_trace(obj, f"{path}:{lineno}"))
    return out


# ---------------------------------------------------------------------------------------------- sweep
@dataclass(frozen=True)
class SweepPoint:
    alpha_0: float
    success_rate: float
    std: float
    episodes: int


@dataclass
class AlphaSweep:
    points: list[SweepPoint]  # sorted by alpha_0
    chosen: float | None = None


def _number(obj: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key not in obj:
        if default is not None:
            return default
        raise ValueError(f"{where}: missing {key!r}")
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where}: {key!r} must be a finite number, got {v!r}")
    return float(v)


def parse_sweep(data: Any, where: str = "sweep") -> AlphaSweep:
    """A sweep from its JSON value (list of points, or ``{"points": [...], "chosen": a}``)."""
    chosen = None
    if isinstance(data, Mapping):
        if "points" not in data:
            raise ValueError(f"{where}: a sweep object needs a 'points' list")
        if data.get("chosen") is not None:
            chosen = _number(data, "chosen", where)
        data = data["points"]
    if not isinstance(data, list) or not data:
        raise ValueError(f"{where}: a sweep needs a non-empty list of points")
    points = []
    for i, p in enumerate(data):
        w = f"{where}[{i}]"
        if not isinstance(p, Mapping):
            raise ValueError(f"{w}: a sweep point must be an object")
        sr = _number(p, "success_rate", w)
        if not 0.0 <= sr <= 1.0:
            raise ValueError(f"{w}: success_rate must lie in [0, 1], got {sr}")
        a = _number(p, "alpha_0", w)
        if a < 0:
            raise ValueError(f"{w}: alpha_0 must be >= 0, got {a}")
        points.append(SweepPoint(a, sr, _number(p, "std", w, 0.0), int(_number(p, "episodes", w, 0.0))))
    alphas = [p.alpha_0 for p in points]
    if len(set(alphas)) != len(alphas):
        raise ValueError(f"{where}: alpha_0 values repeat: {sorted(alphas)}")
    return AlphaSweep(sorted(points, key=lambda p: p.alpha_0), chosen)


def load_sweep(path: str | Path) -> AlphaSweep:
    """Read ``sweep_alpha.json`` (or a run folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "sweep_alpha.json"
    return parse_sweep(_read_json(path, "alpha_0 sweep"), str(path))


# ---------------------------------------------------------------------------------------------- latency
@dataclass(frozen=True)
class LatencyRow:
    method: str
    n: int
    param: str
    recall_at_10: float
    p50_ms: float
    p99_ms: float


def parse_latency(data: Any, where: str = "latency") -> list[LatencyRow]:
    if isinstance(data, Mapping) and "rows" in data:
        data = data["rows"]
    if not isinstance(data, list):
        raise ValueError(f"{where}: expected a list of benchmark rows")
    rows = []
    for i, r in enumerate(data):
        w = f"{where}[{i}]"
        if not isinstance(r, Mapping) or "method" not in r:
            raise ValueError(f"{w}: a benchmark row must be an object with a 'method'")
        if ("recall_at_10" in r and r["recall_at_10"] is None) or ("p50_ms" in r and r["p50_ms"] is None):
            # not a single-query search result: bank save/open timings, insert-rate or batch-throughput rows
            continue
        n = _number(r, "n", w)
        if n < 1:
            raise ValueError(f"{w}: n must be >= 1")
        param = r.get("param", "")
        rows.append(
            LatencyRow(
                method=str(r["method"]),
                n=int(n),
                param=json.dumps(param, sort_keys=True) if isinstance(param, (Mapping, list)) else str(param),
                recall_at_10=_number(r, "recall_at_10", w),
                p50_ms=_number(r, "p50_ms", w),
                p99_ms=_number(r, "p99_ms", w),
            )
        )
    return rows


def load_latency(path: str | Path) -> list[LatencyRow]:
    path = Path(path)
    return parse_latency(_read_json(path, "benchmark results"), str(path))


def latency_curves(rows: Iterable[LatencyRow], min_recall: float = 0.95) -> dict[str, list[LatencyRow]]:
    """One row per (method, n) for the latency-scaling figure: the fastest (lowest p50) setting whose
    recall@10 reaches ``min_recall``, or, where none does, the highest-recall setting (flagged in the
    figure). A method's rows are sorted by ``n``."""
    groups: dict[tuple[str, int], list[LatencyRow]] = {}
    for r in rows:
        groups.setdefault((r.method, r.n), []).append(r)
    out: dict[str, list[LatencyRow]] = {}
    for (method, _n), rs in groups.items():
        ok = [r for r in rs if r.recall_at_10 >= min_recall]
        best = min(ok, key=lambda r: r.p50_ms) if ok else max(rs, key=lambda r: (r.recall_at_10, -r.p50_ms))
        out.setdefault(method, []).append(best)
    for method in out:
        out[method].sort(key=lambda r: r.n)
    return dict(sorted(out.items()))
