"""Cached pipeline stages: a stage re-runs only when its configuration or an upstream stage changed."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .results import write_json

STAGE_FILE = "stage.json"


def config_key(obj: Any) -> str:
    """A stable hash of a JSON-able configuration."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass
class StageRecord:
    name: str
    key: str
    seconds: float
    cached: bool
    summary: dict[str, Any] = field(default_factory=dict)


class StageRunner:
    """Runs named stages under ``run_dir/<name>/``, each keyed by its config and its upstream keys.

    A finished stage writes ``stage.json`` (key, seconds, summary) last; a stage whose folder lacks it, or
    whose key differs, is cleared and run again. ``log`` receives one line per stage.
    """

    def __init__(self, run_dir: str | Path, *, force: bool = False, log: Callable[[str], None] = print) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.force = force
        self.log = log
        self.records: dict[str, StageRecord] = {}

    def dir(self, name: str) -> Path:
        return self.run_dir / name

    def run(
        self,
        name: str,
        config: dict[str, Any],
        fn: Callable[[Path], dict[str, Any]],
        *,
        after: tuple[str, ...] = (),
    ) -> StageRecord:
        upstream = {u: self.records[u].key for u in after}
        key = config_key({"config": config, "upstream": upstream})
        stage_dir = self.dir(name)
        marker = stage_dir / STAGE_FILE
        if not self.force and marker.is_file():
            try:
                saved = json.loads(marker.read_text())
            except json.JSONDecodeError:
                saved = {}
            if saved.get("key") == key:
                rec = StageRecord(name, key, float(saved.get("seconds", 0.0)), True, saved.get("summary", {}))
                self.records[name] = rec
                self.log(f"[{name}] cached ({rec.seconds:.1f} s when computed)")
                return rec
        if stage_dir.exists():
            shutil.rmtree(stage_dir)
        stage_dir.mkdir(parents=True)
        self.log(f"[{name}] running")
        t0 = time.perf_counter()
        summary = fn(stage_dir) or {}
        seconds = time.perf_counter() - t0
        write_json(marker, {"name": name, "key": key, "seconds": seconds, "config": config, "summary": summary})
        rec = StageRecord(name, key, seconds, False, summary)
        self.records[name] = rec
        self.log(f"[{name}] done in {seconds:.1f} s")
        return rec

    def timings(self) -> dict[str, dict[str, Any]]:
        return {n: {"seconds": round(r.seconds, 2), "cached": r.cached} for n, r in self.records.items()}
