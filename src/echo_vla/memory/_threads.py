"""One worker thread shared by the memory's two-way splits of big array jobs (row moves, leaf codes).

The numba kernels they run release the GIL, so the caller's thread and this worker each take one half of the
rows: on the two cores this project targets the halves run at once. One worker (not a pool per call) so a
build never holds more than two threads of its own.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

_lock = threading.Lock()
_worker: ThreadPoolExecutor | None = None


def _forget_worker_in_child() -> None:
    # a forked child has the executor object but not its thread: work submitted to it would never run
    global _lock, _worker
    _lock = threading.Lock()
    _worker = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_worker_in_child)


def in_two_halves(first: Callable[[], Any], second: Callable[[], Any]) -> None:
    """Run ``second`` on the shared worker and ``first`` on the calling thread; return when both are done
    (an exception of either is raised here)."""
    global _worker
    with _lock:
        if _worker is None:
            _worker = ThreadPoolExecutor(1, thread_name_prefix="echo-vla-memory")
        worker = _worker
    fut = worker.submit(second)
    try:
        first()
    finally:
        fut.result()
