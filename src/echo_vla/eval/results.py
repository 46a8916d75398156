"""Result tables: per-task success, mean +- std over seeds, JSON and Markdown (Table 1, Table 3, Fig. 3)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class EpisodeOutcome:
    """One evaluated episode."""

    variant: str
    task: str
    seed: int
    trial: int
    success: bool
    steps: int
    lookups: int = 0


@dataclass
class VariantResult:
    """Aggregate of one variant (a policy + ECHO configuration) over tasks and seeds."""

    variant: str
    success_rate: float  # mean over seeds of the per-seed success rate (all tasks pooled)
    std: float  # standard deviation over seeds (population std; 0 with one seed)
    episodes: int
    per_task: dict[str, float]  # task -> success rate over all its episodes
    per_seed: dict[str, float]  # seed -> success rate over all tasks
    mean_steps: float
    outcomes: list[EpisodeOutcome] = field(default_factory=list)

    def to_json(self, with_outcomes: bool = True) -> dict[str, Any]:
        out = asdict(self)
        if not with_outcomes:
            out.pop("outcomes")
        return out


def aggregate(variant: str, outcomes: Sequence[EpisodeOutcome]) -> VariantResult:
    """Pool a variant's episodes: success per task, per seed, and mean +- std over seeds."""
    if not outcomes:
        raise ValueError(f"variant {variant!r} has no evaluated episodes")
    per_task: dict[str, list[bool]] = {}
    per_seed: dict[str, list[bool]] = {}
    for o in outcomes:
        per_task.setdefault(o.task, []).append(o.success)
        per_seed.setdefault(str(o.seed), []).append(o.success)
    seed_rates = [sum(v) / len(v) for v in per_seed.values()]
    mean = sum(seed_rates) / len(seed_rates)
    std = math.sqrt(sum((r - mean) ** 2 for r in seed_rates) / len(seed_rates))
    return VariantResult(
        variant=variant,
        success_rate=mean,
        std=std,
        episodes=len(outcomes),
        per_task={k: sum(v) / len(v) for k, v in per_task.items()},
        per_seed={k: sum(v) / len(v) for k, v in per_seed.items()},
        mean_steps=sum(o.steps for o in outcomes) / len(outcomes),
        outcomes=list(outcomes),
    )


def markdown_table(results: Iterable[VariantResult], *, title: str = "", per_task: bool = True) -> str:
    """A Markdown table: one row per variant, success rate (%) +- std, episodes, and per-task columns."""
    results = list(results)
    tasks = sorted({t for r in results for t in r.per_task}) if per_task else []
    head = ["variant", "success (%)", "std", "episodes"] + [t.split(":")[-1] for t in tasks]
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for r in results:
        row = [r.variant, f"{100 * r.success_rate:.1f}", f"{100 * r.std:.1f}", str(r.episodes)]
        row += [f"{100 * r.per_task[t]:.0f}" if t in r.per_task else "-" for t in tasks]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write JSON atomically (temp file + rename), so a crash never leaves a truncated result file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")
    os.replace(tmp, path)
    return path


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "__dataclass_fields__"):
        return asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
