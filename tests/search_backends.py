"""The memory-search backends a test can run here: ``numpy`` always, ``numba`` where it is installed."""

from __future__ import annotations


def backends() -> list[str]:
    try:
        import numba  # noqa: F401
    except ImportError:
        return ["numpy"]
    return ["numpy", "numba"]
