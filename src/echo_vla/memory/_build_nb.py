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
def partition_into(src, mask, dst):
    """``dst[:] = concatenate([src[~mask], src[mask]])``, a stable partition into another array without
    temporaries; returns the number of rows with ``mask`` False. (One thread: numba's parallel workers
    spin after a parallel loop and take the second core from the BLAS calls of the build.)"""
    n = src.shape[0]
    na = 0
    for i in range(n):
        if not mask[i]:
            na += 1
    ja = 0
    jb = na
    for i in range(n):
        if mask[i]:
            _copy_row(src, i, dst, jb)
            jb += 1
        else:
            _copy_row(src, i, dst, ja)
            ja += 1
    return na


@njit(cache=True, nogil=True)
def gather_rows(src, idx, out):
    """``out[:] = src[idx]`` (the row gather that lays a built tree's entries out in leaf order), into a
    buffer the caller already has."""
    for i in range(idx.shape[0]):
        _copy_row(src, idx[i], out, i)
