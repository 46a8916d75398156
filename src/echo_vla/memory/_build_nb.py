r"""Optional numba kernels of the bulk build (:mod:`~echo_vla.memory.builder`), used when numba is installed.

They move rows, never compute with them, so a tree built with them is bit-identical to one built without
(``tests/test_cone_tree.py`` builds both). Import fails cleanly without numba.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def _copy_row(src, i, dst, j):
    # an explicit loop: numba compiles it to a vector copy, ~3x faster than slice assignment of a row
    for k in range(src.shape[1]):
        dst[j, k] = src[i, k]


@njit(cache=True, nogil=True)
def partition_range(src, mask, dst, lo, hi, ja, jb):
    """Rows ``lo <= i < hi`` of ``src`` into ``dst``: those with ``mask`` False from row ``ja`` on, the others
    from row ``jb`` on, each in row order (one half of a stable partition; the GIL is released, so two threads
    can each move one half of a big node)."""
    for i in range(lo, hi):
        if mask[i]:
            _copy_row(src, i, dst, jb)
            jb += 1
        else:
            _copy_row(src, i, dst, ja)
            ja += 1


@njit(cache=True, nogil=True)
def count_false(mask, lo, hi):
    """``(~mask[lo:hi]).sum()`` without a temporary."""
    k = 0
    for i in range(lo, hi):
        if not mask[i]:
            k += 1
    return k


@njit(cache=True, nogil=True)
def gather_rows(src, idx, out):
    """``out[:] = src[idx]`` (the row gather that lays a built tree's entries out in leaf order), into a
    buffer the caller already has."""
    for i in range(idx.shape[0]):
        _copy_row(src, idx[i], out, i)
