r"""Background consolidation (Sec. 3.2, App. B.3): refine the tree while the robot is idle.

:class:`BackgroundConsolidator` runs :meth:`MemoryBank.consolidate` in a daemon thread when the robot signals
:meth:`~BackgroundConsolidator.idle` or, if ``pool_trigger`` is set, when that many committed entries wait.
Consolidation builds a complete new tree version and swaps one reference, so searches never block on it and
never see a half-built tree; the online loop only appends to the pool.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from .store import ConsolidationReport, MemoryBank

__all__ = ["BackgroundConsolidator"]

log = logging.getLogger(__name__)


class BackgroundConsolidator:
    """Consolidate ``bank`` in a background thread.

    ``pool_trigger``: consolidate on its own once this many committed entries are pending (None: only on
    :meth:`idle`). ``poll_s``: how often the trigger is checked. ``on_report``: called with each
    :class:`ConsolidationReport`. Errors are logged and kept in :attr:`errors`; the thread keeps running.
    """

    def __init__(self, bank: MemoryBank, *, pool_trigger: int | None = None, poll_s: float = 0.5,
                 on_report: Callable[[ConsolidationReport], None] | None = None) -> None:
        if pool_trigger is not None and int(pool_trigger) < 1:
            raise ValueError(f"pool_trigger must be >= 1 or None, got {pool_trigger}")
        if not poll_s > 0:
            raise ValueError(f"poll_s must be > 0, got {poll_s}")
        self.bank = bank
        self.pool_trigger = pool_trigger
        self.poll_s = float(poll_s)
        self.on_report = on_report
        self.reports: list[ConsolidationReport] = []
        self.errors: list[BaseException] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._done = threading.Condition()
        self._requested = 0
        self._completed = 0
        self._thread: threading.Thread | None = None

    def start(self) -> BackgroundConsolidator:
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="echo-memory-consolidator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float | None = 30.0) -> None:
        """Stop after the consolidation in progress (if any) finishes."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> BackgroundConsolidator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def idle(self) -> int:
        """The robot is idle: consolidate now. Returns a ticket for :meth:`wait`."""
        with self._done:
            self._requested += 1
            ticket = self._requested
        self._wake.set()
        return ticket

    def wait(self, ticket: int | None = None, timeout: float | None = None) -> bool:
        """Block until the consolidation requested by ``ticket`` (default: the latest) has run."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._done:
            target = self._requested if ticket is None else ticket
            while self._completed < target:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._done.wait(left)
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            with self._done:
                target = self._requested
            due = target > self._completed
            if not due and self.pool_trigger is not None:
                try:
                    due = self.bank.pending() >= self.pool_trigger
                except Exception as exc:  # a closed bank: stop quietly
                    self.errors.append(exc)
                    break
            if not due:
                continue
            try:
                report = self.bank.consolidate()
                self.reports.append(report)
                if self.on_report is not None:
                    self.on_report(report)
            except Exception as exc:
                log.exception("memory consolidation failed")
                self.errors.append(exc)
            with self._done:
                self._completed = max(self._completed, target)
                self._done.notify_all()
        with self._done:  # release waiters
            self._completed = self._requested
            self._done.notify_all()
