"""The numbers behind the result figures of a demo run (``summary.json``): success rates with their 95 %
confidence intervals and episode counts, per arm, per trial, per retrieval stage, per alpha_0.

Every reader takes the summary dict and returns plain data, or None when the summary has no such section
(older runs, or a run that skipped the protocol), so figures and the report skip it and say why. Where a
section gives no interval, the Wilson score interval of ``success_rate`` over ``episodes`` is used: it
stays inside [0, 1] and is not degenerate at 0 % or 100 %, unlike the normal approximation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .runs import AlphaSweep

__all__ = [
    "Z95",
    "wilson_interval",
    "Rate",
    "rate_from",
    "variant_rates",
    "MemoryMatters",
    "memory_matters",
    "LifelongCurve",
    "lifelong_curves",
    "RetrievalPrecision",
    "retrieval_precision",
    "SweepCurve",
    "sweep_curve",
]

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(rate: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success proportion ``rate`` observed over ``n`` episodes; (0, 1) for n = 0."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"a success rate must lie in [0, 1], got {rate}")
    if n <= 0:
        return 0.0, 1.0
    z2 = z * z
    centre = (rate + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(rate * (1 - rate) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class Rate:
    """A success rate with its 95 % interval; ``ci_source`` is ``"given"`` (from the run) or ``"wilson"``."""

    name: str
    rate: float
    lo: float
    hi: float
    episodes: int
    ci_source: str

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _ci(value: Any, where: str) -> tuple[float, float] | None:
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"{where}: a 95 % interval must be [lo, hi], got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"{where}: a 95 % interval must satisfy 0 <= lo <= hi <= 1, got {value!r}")
    return lo, hi


def rate_from(name: str, rate: float, episodes: int, ci95: Any = None, *, where: str = "") -> Rate:
    """A :class:`Rate` from a run's fields; the Wilson interval when ``ci95`` is missing."""
    where = where or name
    rate = float(rate)
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"{where}: success_rate must lie in [0, 1], got {rate}")
    given = _ci(ci95, where)
    lo, hi = given if given is not None else wilson_interval(rate, int(episodes))
    return Rate(name, rate, lo, hi, int(episodes), "given" if given is not None else "wilson")


def _record_rate(name: str, rec: Mapping[str, Any], where: str) -> Rate:
    if not isinstance(rec, Mapping) or "success_rate" not in rec:
        raise ValueError(f"{where}: expected an object with a 'success_rate'")
    return rate_from(name, rec["success_rate"], int(rec.get("episodes", 0)), rec.get("ci95"), where=where)


def variant_rates(summary: Mapping[str, Any], key: str = "variants") -> list[Rate]:
    """``summary[key]`` (``variants`` or ``cross_task``: ``{variant: {success_rate, episodes, ...}}``) as
    rates with intervals, in the summary's order; [] when absent."""
    section = summary.get(key) or {}
    return [_record_rate(v, r, f"summary.{key}.{v}") for v, r in section.items()]


# ---------------------------------------------------------------------------------------------- memory matters
@dataclass
class MemoryMatters:
    """The memory-matters protocol: one success rate per arm, and ECHO's paired wins/losses per arm."""

    protocol: str
    tasks: list[str]
    arms: list[Rate]
    paired: dict[str, dict[str, float]] = field(default_factory=dict)  # "echo_vs_ARM" -> wins, losses, p_value


ARM_ORDER = ("vanilla", "short_term", "wrong_memory", "swapped_memory", "echo")  # the story the bars tell, left to right


def _arm_order(names: Sequence[str]) -> list[str]:
    """Baselines first (in :data:`ARM_ORDER`), then any other arm in the run's order, ECHO last."""
    head = [a for a in ARM_ORDER[:-1] if a in names]
    return head + [a for a in names if a not in ARM_ORDER] + [a for a in ARM_ORDER[-1:] if a in names]


def memory_matters(summary: Mapping[str, Any]) -> MemoryMatters | None:
    """``summary["memory_matters"]`` with the arms ordered vanilla, short_term, wrong_memory, (others), echo."""
    mm = summary.get("memory_matters")
    if not mm:
        return None
    arms = mm.get("arms") or {}
    if not arms:
        raise ValueError("summary.memory_matters has no arms")
    rates = [_record_rate(a, arms[a], f"summary.memory_matters.arms.{a}") for a in _arm_order(list(arms))]
    paired = {k: {kk: float(vv) for kk, vv in v.items() if isinstance(vv, (int, float))}
              for k, v in (mm.get("paired") or {}).items()}
    return MemoryMatters(str(mm.get("protocol", "")), [str(t) for t in mm.get("tasks") or []], rates, paired)


# ---------------------------------------------------------------------------------------------- lifelong
@dataclass
class LifelongCurve:
    """One arm of the lifelong protocol: success at trial 1..T with a 95 % band."""

    arm: str
    trial: list[int]
    rate: list[float]
    lo: list[float]
    hi: list[float]
    episodes: int  # episodes behind each trial's rate
    ci_source: str


def lifelong_curves(summary: Mapping[str, Any]) -> list[LifelongCurve]:
    """``summary["lifelong"]["arms"]`` as curves (vanilla, short_term, ..., echo); [] when absent. Without
    ``ci95_by_trial`` the band is the Wilson interval over ``episodes`` per trial."""
    arms = (summary.get("lifelong") or {}).get("arms") or {}
    out = []
    for a in _arm_order(list(arms)):
        rec = arms[a]
        where = f"summary.lifelong.arms.{a}"
        rates = [float(r) for r in rec.get("success_by_trial") or []]
        if not rates:
            raise ValueError(f"{where}: no success_by_trial")
        # the band of one trial rests on one trial's episodes: "episodes_per_trial" when the run gives it
        # (echo-vla's lifelong protocol does, its "episodes" counts every trial), else "episodes"
        n = int(rec.get("episodes_per_trial") or rec.get("episodes", 0))
        cis = rec.get("ci95_by_trial")
        if cis is not None and len(cis) != len(rates):
            raise ValueError(f"{where}: {len(cis)} intervals for {len(rates)} trials")
        pts = [rate_from(a, r, n, None if cis is None else cis[i], where=f"{where}[{i}]") for i, r in enumerate(rates)]
        out.append(LifelongCurve(a, list(range(1, len(rates) + 1)), rates, [p.lo for p in pts], [p.hi for p in pts],
                                 n, pts[0].ci_source))
    return out


# ---------------------------------------------------------------------------------------------- retrieval precision
@dataclass
class RetrievalPrecision:
    """How often the retrieved memories come from the query's own configuration, per stage of an episode,
    before and after the pathway training (or whatever two phases the run compares)."""

    phases: list[str]  # e.g. ["before", "after"]
    stages: list[str]
    top1: dict[str, list[float | None]]  # phase -> per stage (None: stage absent in that phase)
    topk: dict[str, list[float | None]]
    n: dict[str, list[int]]
    overall_top1: dict[str, float | None]
    overall_topk: dict[str, float | None]


def retrieval_precision(summary: Mapping[str, Any]) -> RetrievalPrecision | None:
    rp = summary.get("retrieval_precision")
    if not rp:
        return None
    phases = [p for p in ("before", "after") if p in rp] + [p for p in rp if p not in ("before", "after")]
    stages: list[str] = []
    for p in phases:
        for s in (rp[p].get("by_stage") or {}):
            if s not in stages:
                stages.append(s)
    top1, topk, n = {}, {}, {}
    for p in phases:
        by = rp[p].get("by_stage") or {}
        top1[p] = [None if s not in by else float(by[s]["top1"]) for s in stages]
        topk[p] = [None if s not in by else float(by[s]["topk"]) for s in stages]
        n[p] = [int(by[s].get("n", 0)) if s in by else 0 for s in stages]
    return RetrievalPrecision(
        phases, stages, top1, topk, n,
        {p: None if rp[p].get("top1_same_config") is None else float(rp[p]["top1_same_config"]) for p in phases},
        {p: None if rp[p].get("topk_same_config") is None else float(rp[p]["topk_same_config"]) for p in phases},
    )


# ---------------------------------------------------------------------------------------------- alpha sweep
@dataclass
class SweepCurve:
    """Success vs alpha_0 with 95 % intervals, the chosen alpha_0 and the paper's."""

    alpha: list[float]
    rate: list[float]
    lo: list[float]
    hi: list[float]
    episodes: list[int]
    chosen: float | None
    paper: float | None
    ci_source: str
    source: str  # where it came from: "summary.alpha_sweep" or a file name


def sweep_curve(summary: Mapping[str, Any] | None = None, sweep: AlphaSweep | None = None, *,
                source: str = "sweep_alpha.json", paper: float = 0.03) -> SweepCurve | None:
    """The echo arm of ``summary["alpha_sweep"]`` if present, else ``sweep`` (a ``sweep_alpha.json``, whose
    intervals are Wilson intervals over each point's episodes); None when neither exists."""
    sw = (summary or {}).get("alpha_sweep")
    if sw:
        alphas = [float(a) for a in sw["alphas"]]
        arm = (sw.get("arms") or {}).get("echo")
        if arm is None:
            raise ValueError("summary.alpha_sweep has no 'echo' arm")
        rates, n, cis = arm["success_rate"], int(arm.get("episodes", 0)), arm.get("ci95")
        if len(rates) != len(alphas) or (cis is not None and len(cis) != len(alphas)):
            raise ValueError("summary.alpha_sweep: one success_rate (and ci95) per alpha is needed")
        pts = [rate_from("echo", r, n, None if cis is None else cis[i], where=f"summary.alpha_sweep[{i}]")
               for i, r in enumerate(rates)]
        order = sorted(range(len(alphas)), key=alphas.__getitem__)
        return SweepCurve([alphas[i] for i in order], [pts[i].rate for i in order], [pts[i].lo for i in order],
                          [pts[i].hi for i in order], [n] * len(order),
                          None if sw.get("chosen") is None else float(sw["chosen"]),
                          float(sw.get("paper", paper)), pts[0].ci_source, "summary.alpha_sweep")
    if sweep is None:
        return None
    pts = [rate_from("echo", p.success_rate, p.episodes) for p in sweep.points]
    return SweepCurve([p.alpha_0 for p in sweep.points], [p.rate for p in pts], [p.lo for p in pts],
                      [p.hi for p in pts], [p.episodes for p in sweep.points], sweep.chosen, paper, "wilson", source)
