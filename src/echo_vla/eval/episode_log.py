"""Per-episode results appended to a JSONL file (an interrupted protocol resumes where it stopped), and
the paired comparison tables (Markdown + JSON, 95% Wilson CIs, exact McNemar against a baseline arm).

One line per evaluated episode: ``{"variant", "task", "seed", "trial", "success", "steps", "lookups",
"protocol"}``; ``protocol`` fingerprints what makes two episodes comparable (step limit, replanning, init
offset, env options), so a file written under other settings is refused instead of silently mixed in.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from .results import EpisodeOutcome, VariantResult
from .stats import paired_summary, rate_summary

Key = tuple[str, str, int, int]  # variant, task, seed, trial


def protocol_fingerprint(protocol: Any) -> str:
    """A short hash of the protocol settings that change what an episode is."""
    parts = {"max_steps": protocol.max_steps, "replan_every": protocol.replan_every,
             "init_offset": protocol.init_offset, "heldout_offset": protocol.heldout_offset,
             "env_kwargs": {k: repr(v) for k, v in sorted(protocol.env_kwargs.items())}}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


class EpisodeLog:
    """The JSONL file of one protocol run: :meth:`done` lists finished episodes, :meth:`append` adds some."""

    def __init__(self, path: str | os.PathLike[str], fingerprint: str) -> None:
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.outcomes: dict[Key, EpisodeOutcome] = {}
        if self.path.is_file():
            self._read()

    def _read(self) -> None:
        text = self.path.read_text()
        if text and not text.endswith("\n"):
            # a line cut short by the interruption: drop it (that episode runs again) so that appends start
            # on a fresh line
            keep = text.rfind("\n") + 1
            with self.path.open("r+") as f:
                f.truncate(len(text[:keep].encode()))
            text = text[:keep]
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                raise ValueError(f"{self.path}:{n} is not a JSON line") from None
            if row.get("protocol") != self.fingerprint:
                raise ValueError(f"{self.path}:{n} was written under other protocol settings (max steps, replanning, "
                                 "init offset or env options); use another --out or delete the file to start over")
            o = EpisodeOutcome(row["variant"], row["task"], int(row["seed"]), int(row["trial"]),
                               bool(row["success"]), int(row["steps"]), int(row.get("lookups", 0)))
            self.outcomes[(o.variant, o.task, o.seed, o.trial)] = o

    def done(self, key: Key) -> bool:
        return key in self.outcomes

    def append(self, outcomes: Iterable[EpisodeOutcome]) -> None:
        """Append finished episodes and flush them to disk (one write, fsynced) before the run goes on."""
        rows = list(outcomes)
        if not rows:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = "".join(json.dumps({"variant": o.variant, "task": o.task, "seed": o.seed, "trial": o.trial,
                                   "success": o.success, "steps": o.steps, "lookups": o.lookups,
                                   "protocol": self.fingerprint}) + "\n" for o in rows)
        with self.path.open("a") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        for o in rows:
            self.outcomes[(o.variant, o.task, o.seed, o.trial)] = o


def paired_tables(results: Sequence[VariantResult], baseline: str | None = None) -> dict[str, Any]:
    """Per variant: success rate with its 95% Wilson CI, per task; against ``baseline`` (default the first
    variant): wins, losses, exact McNemar p and the paired difference with its bootstrap 95% CI, computed
    on the episodes both arms ran (same task, seed and trial)."""
    if not results:
        raise ValueError("no results to tabulate")
    base = next((r for r in results if r.variant == baseline), None) if baseline else results[0]
    if base is None:
        raise ValueError(f"baseline variant {baseline!r} is not among {[r.variant for r in results]}")
    base_by = {(o.task, o.seed, o.trial): o.success for o in base.outcomes}
    rows = []
    for r in results:
        row: dict[str, Any] = {"variant": r.variant, **rate_summary([o.success for o in r.outcomes]),
                               "per_task": {t: rate_summary([o.success for o in r.outcomes if o.task == t])
                                            for t in sorted({o.task for o in r.outcomes})}}
        if r is not base:
            pairs = [(o.success, base_by[(o.task, o.seed, o.trial)]) for o in r.outcomes
                     if (o.task, o.seed, o.trial) in base_by]
            if pairs:
                a, b = zip(*pairs, strict=True)
                row["vs_baseline"] = {"baseline": base.variant, "pairs": len(pairs), **paired_summary(a, b)}
        rows.append(row)
    return {"baseline": base.variant, "variants": rows}


def paired_markdown(tables: dict[str, Any], title: str = "") -> str:
    """The :func:`paired_tables` summary as a Markdown table."""
    head = f"### {title}\n\n" if title else ""
    lines = ["| variant | success | 95% CI | episodes | vs " + tables["baseline"] + " (wins/losses) | McNemar p |"
             " diff [95% CI] |", "|---|---|---|---|---|---|---|"]
    for row in tables["variants"]:
        lo, hi = row["ci95"]
        vs = row.get("vs_baseline")
        paired = ("— | — | —" if vs is None else
                  f"{vs['wins']}/{vs['losses']} | {vs['p_value']:.3g} | {100 * vs['diff']:+.1f} "
                  f"[{100 * vs['diff_ci95'][0]:+.1f}, {100 * vs['diff_ci95'][1]:+.1f}]")
        lines.append(f"| {row['variant']} | {100 * row['success_rate']:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}] | "
                     f"{row['episodes']} | {paired} |")
    return head + "\n".join(lines) + "\n"
