"""Cached pipeline stages: a stage re-runs only when its configuration or an upstream stage changed."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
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
        self._pending: dict[str, tuple[str, dict[str, Any], Future]] = {}

    def dir(self, name: str) -> Path:
        return self.run_dir / name

    def _key(self, config: dict[str, Any], after: tuple[str, ...]) -> str:
        upstream = {u: self.wait(u).key for u in after}
        return config_key({"config": config, "upstream": upstream})

    def _cached(self, name: str, key: str) -> StageRecord | None:
        marker = self.dir(name) / STAGE_FILE
        if self.force or not marker.is_file():
            return None
        try:
            saved = json.loads(marker.read_text())
        except json.JSONDecodeError:
            return None
        if saved.get("key") != key:
            return None
        rec = StageRecord(name, key, float(saved.get("seconds", 0.0)), True, saved.get("summary", {}))
        self.records[name] = rec
        self.log(f"[{name}] cached ({rec.seconds:.1f} s when computed)")
        return rec

    def _fresh_dir(self, name: str) -> Path:
        stage_dir = self.dir(name)
        if stage_dir.exists():
            shutil.rmtree(stage_dir)
        stage_dir.mkdir(parents=True)
        self.log(f"[{name}] running")
        return stage_dir

    def _finish(self, name: str, key: str, config: dict[str, Any], summary: dict[str, Any],
                seconds: float) -> StageRecord:
        write_json(self.dir(name) / STAGE_FILE,
                   {"name": name, "key": key, "seconds": seconds, "config": config, "summary": summary})
        rec = StageRecord(name, key, seconds, False, summary)
        self.records[name] = rec
        self.log(f"[{name}] done in {seconds:.1f} s")
        return rec

    def run(
        self,
        name: str,
        config: dict[str, Any],
        fn: Callable[[Path], dict[str, Any]],
        *,
        after: tuple[str, ...] = (),
    ) -> StageRecord:
        key = self._key(config, after)
        cached = self._cached(name, key)
        if cached is not None:
            return cached
        summary, seconds = _timed(fn, self._fresh_dir(name))
        return self._finish(name, key, config, summary, seconds)

    def submit(
        self,
        name: str,
        config: dict[str, Any],
        fn: Callable[[Path], dict[str, Any]],
        *,
        after: tuple[str, ...] = (),
        executor: Executor | None = None,
    ) -> None:
        """:meth:`run` with ``fn`` on ``executor`` (a process pool: ``fn`` must pickle, e.g. a
        ``functools.partial`` of a module-level function), so the caller goes on with other stages; the
        stage is recorded by :meth:`wait` (and by any stage that names it in ``after``). Without an executor
        it runs here and now. The marker is written only once ``fn`` returned, so a stage whose process died
        runs again next time."""
        if executor is None:
            self.run(name, config, fn, after=after)
            return
        key = self._key(config, after)
        if self._cached(name, key) is None:
            self._pending[name] = (key, config, executor.submit(_timed, fn, self._fresh_dir(name)))

    def wait(self, name: str) -> StageRecord:
        """The record of stage ``name``, waiting for it when it was :meth:`submit`-ted and still runs."""
        if name in self._pending:
            key, config, future = self._pending.pop(name)
            summary, seconds = future.result()
            return self._finish(name, key, config, summary, seconds)
        return self.records[name]

    def timings(self) -> dict[str, dict[str, Any]]:
        for name in list(self._pending):
            self.wait(name)
        return {n: {"seconds": round(r.seconds, 2), "cached": r.cached} for n, r in self.records.items()}


def _timed(fn: Callable[[Path], dict[str, Any]], stage_dir: Path) -> tuple[dict[str, Any], float]:
    """``(fn(stage_dir) or {}, seconds)``: module-level so a process pool can run it."""
    t0 = time.perf_counter()
    summary = fn(stage_dir) or {}
    return summary, time.perf_counter() - t0
