r"""Optional numba kernel of the cone-tree beam search (App. C.1), used when numba is installed.

It runs exactly the algorithm of ``beam.beam_search_numpy`` (children ranked contained-first, then
by ``phi`` -- through ``cos(phi)`` of ``lorentz_np.exterior_angle_from_inner`` --, beam of ``beam_width``,
leaves scanned by the time-flipped inner product) in one compiled call, so a batch-size-1 search costs tens of
microseconds instead of a few hundred numpy dispatches. ``tests/test_memory_retrieval.py`` checks that both
paths return the same hits and traces. Import fails cleanly without numba; callers fall back to numpy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from echo_vla.geometry.kernels import np_dist_from_norms

# the one formula of the hit distances (geometry.kernels), compiled into the search; numba's cache is keyed on
# this file, so a change to that formula needs the cached kernel cleared (__pycache__/_beam_nb*.nbi/.nbc)
_dist_from_norms = njit(inline="always")(np_dist_from_norms)


# reassociation lets LLVM vectorise the dot products; no "nnan"/"ninf" (the code compares with sentinels)
@njit(cache=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def beam_search(centroid, c_c0, snorm, cos_omega, child_start, child_count, is_leaf, entry_start, entry_count,
                z, qf, q0, c, bw, k, max_children, max_depth, mode):
    """``mode``: 0 ranks children contained-first then by ``phi`` (App. C.1), 1 by centroid distance, 2
    contained-first then by centroid distance (``rank="cone"``).

    Returns (rows [<=k] nearest first, their distances, leaves, trace_nodes, trace_cos, trace_sel, depth_end,
    candidates, fallback); with ``fallback`` (the leaves hold fewer than k entries) rows/distances are unset."""
    dim = qf.shape[0]
    cap = bw * max_children
    beam = np.empty(bw, np.int64)
    beam[0] = 0
    nb = 1
    leaves = np.empty(bw * (max_depth + 2), np.int64)
    nl = 0
    cand = np.empty(cap, np.int64)
    keys = np.empty(cap, np.float64)
    coss = np.empty(cap, np.float64)
    t_nodes = np.empty(cap * (max_depth + 1), np.int64)
    t_cos = np.empty(cap * (max_depth + 1), np.float64)
    t_sel = np.zeros(cap * (max_depth + 1), np.bool_)
    depth_end = np.empty(max_depth + 2, np.int64)
    tpos = 0
    nd = 0
    while nb > 0:
        m = 0
        for b in range(nb):
            node = beam[b]
            if is_leaf[node]:
                leaves[nl] = node
                nl += 1
                continue
            a = child_start[node]
            cips = np.dot(centroid[a: a + child_count[node]], qf)  # BLAS gemv on the contiguous children
            for j in range(a, a + child_count[node]):
                ipc = cips[j - a]
                cip = c * np.float64(ipc)
                den = cip * cip - 1.0
                if den < 1e-12:
                    den = 1e-12
                cosphi = (q0 + cip * c_c0[j]) / (snorm[j] * math.sqrt(den))
                cand[m] = j
                coss[m] = cosphi
                if mode == 1:  # nearest centroid first
                    keys[m] = -np.float64(ipc)
                elif mode == 2:  # contained first (keys 1/<mu,q>_L < 0), then nearest centroid (keys > 0)
                    keys[m] = 1.0 / np.float64(ipc) if cosphi >= cos_omega[j] else -np.float64(ipc)
                else:  # App. C.1: contained first, then by phi
                    keys[m] = -cosphi if cosphi >= cos_omega[j] else 10.0 - cosphi
                m += 1
        if m == 0:
            break
        order = np.argsort(keys[:m], kind="mergesort")
        nb = min(bw, m)
        for i in range(m):
            t_nodes[tpos + i] = cand[i]
            t_cos[tpos + i] = coss[i]
        for i in range(nb):
            beam[i] = cand[order[i]]
            t_sel[tpos + order[i]] = True
        tpos += m
        depth_end[nd] = tpos
        nd += 1
    total = 0
    for i in range(nl):
        total += entry_count[leaves[i]]
    kk = min(k, total)
    top_ip = np.full(max(kk, 1), -3.0e38, np.float32)
    top_row = np.full(max(kk, 1), -1, np.int64)
    fallback = total < k
    if not fallback:
        worst = 0
        for i in range(nl):
            a = entry_start[leaves[i]]
            n_leaf = entry_count[leaves[i]]
            ips = np.dot(z[a: a + n_leaf], qf)  # each leaf is a contiguous slice of z
            for r in range(a, a + n_leaf):
                ip = ips[r - a]
                if ip > top_ip[worst]:
                    top_ip[worst] = ip
                    top_row[worst] = r
                    for s in range(kk):  # k is small: find the new worst by a scan
                        if top_ip[s] < top_ip[worst]:
                            worst = s
    # exact distances of the hits in float64 through the squared chord (geometry.kernels, as lorentz_np.dist_rows)
    dist = np.zeros(kk, np.float64)
    if not fallback:
        sy = 0.0
        for t in range(1, dim):
            sy += np.float64(qf[t]) * np.float64(qf[t])
        for s in range(kk):
            r = top_row[s]
            sx = 0.0
            dot = 0.0
            for t in range(1, dim):
                xv = np.float64(z[r, t])
                sx += xv * xv
                dot += xv * np.float64(qf[t])
            dist[s] = _dist_from_norms(sx, sy, dot, c)
        order = np.argsort(dist, kind="mergesort")
        top_row = top_row[order]
        dist = dist[order]
    return (top_row[:kk], dist, leaves[:nl], t_nodes[:tpos], t_cos[:tpos], t_sel[:tpos], depth_end[:nd], total,
            fallback)
