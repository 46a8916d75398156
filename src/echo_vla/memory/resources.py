"""How much memory this machine has free, so that a job that would not fit is refused before it starts
(a tree of 1e7 entries is 20.5 GB of ``z``; an in-memory consolidation holds two copies of it)."""

from __future__ import annotations

__all__ = ["available_bytes", "require_memory"]


def available_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (free memory plus what the kernel can reclaim, page cache
    included) in bytes; None where the system does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def require_memory(nbytes: int, what: str, hint: str) -> None:
    """Raise ``ValueError`` naming ``what``, the bytes it needs, those available and ``hint`` when ``nbytes``
    exceeds the available memory (nothing is checked where the system does not say)."""
    have = available_bytes()
    if have is not None and nbytes > have:
        raise ValueError(f"{what} needs ~{nbytes / 1e9:.1f} GB of memory and {have / 1e9:.1f} GB is available; "
                         f"{hint}")
