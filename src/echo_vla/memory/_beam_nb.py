r"""Optional numba kernel of the cone-tree beam search (App. C.1), used when numba is installed.

It runs exactly the algorithm of ``beam.beam_search_numpy`` (children ranked contained-first, then
by ``phi`` -- through ``cos(phi)`` of ``lorentz_np.exterior_angle_from_inner`` --, beam of ``beam_width``,
leaves scanned by the time-flipped inner product) in one compiled call, so a batch-size-1 search costs tens of
microseconds instead of a few hundred numpy dispatches. ``tests/test_memory_retrieval.py`` checks that both
paths return the same hits and traces. Import fails cleanly without numba; callers fall back to numpy.

Where the tree carries int8 leaf codes (:class:`.beam.LeafCodes`, a frozen ``ConeTree``), the leaves are
scanned on the codes -- a quarter of the bytes of ``z``, which is what a cold-cache search pays for --, as exact
integer dot products with the query rounded to an int16 grid (:func:`quantize_query`, whose rounding adds one
term to the bound), and only the rows whose error bound (:func:`.beam.leaf_codes`) does not rule them out of
the top ``k`` are scored on ``z``: the hits are the exact top ``k`` of the collected leaves, as the plain scan's.

Both kernels release the GIL (``nogil``): a search in one thread no longer keeps a
:class:`~.live.LiveConeTree` writer in another from running (the tree's read-copy-update design already lets
the writer's own kernels run beside a search; ``live.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from echo_vla.geometry.kernels import np_dist_from_norms

from ._threads import in_two_halves

# the one formula of the hit distances (geometry.kernels), compiled into the search; numba's cache is keyed on
# this file, so a change to that formula needs the cached kernel cleared (__pycache__/_beam_nb*.nbi/.nbc)
_dist_from_norms = njit(inline="always")(np_dist_from_norms)

# reassociation lets LLVM vectorise the dot products; no "nnan"/"ninf" (the code compares with sentinels)
_FM = {"reassoc", "contract", "nsz", "arcp"}


def _llvm_prefetch():
    """``prefetch(a, i, j)``: the LLVM prefetch hint (read, keep in all cache levels) for ``&a[i, j]``."""
    from llvmlite import binding as llvm
    from llvmlite import ir

    # opaque pointers (LLVM >= 15) name the intrinsic by address space; typed pointers by pointee
    name = "llvm.prefetch.p0" if llvm.llvm_version_info[0] >= 15 else "llvm.prefetch.p0i8"

    @intrinsic
    def prefetch(typingctx, a, i, j):
        def codegen(context, builder, signature, args):
            aty = signature.args[0]
            ary = context.make_array(aty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aty, ary, [args[1], args[2]], wraparound=False)
            i8p = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                                name)
            builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return types.void(a, i, j), codegen

    return prefetch


def _no_prefetch(a, i, j):
    pass


try:  # a hint only: where this numba/LLVM cannot compile it, the scans run without
    _prefetch = _llvm_prefetch()

    @njit(cache=True)
    def _probe(a):
        _prefetch(a, 0, 0)

    _probe(np.zeros((1, 1), np.float32))
    HAVE_PREFETCH = True
except Exception:  # pragma: no cover - depends on the installed numba / llvmlite
    _prefetch = njit(inline="always")(_no_prefetch)
    HAVE_PREFETCH = False


@njit(inline="always", fastmath=_FM)
def _dot_row(a, r, x):
    """``a[r] . x`` in float32 (a float32 row, or an int8 code row widened)."""
    s = np.float32(0.0)
    for t in range(x.shape[0]):
        s += np.float32(a[r, t]) * x[t]
    return s


@njit(inline="always", fastmath=_FM)
def _idot_row(a, r, x):
    """``a[r] . x`` exactly in int32 (int8 code row, int16 query; the caller keeps the sum in range)."""
    s = np.int32(0)
    for t in range(x.shape[0]):
        s += np.int32(a[r, t]) * np.int32(x[t])
    return s


@njit(inline="always", fastmath=_FM)
def _idots_ahead(a, lo, hi, x, out, nlo, nhi, ahead):
    """``out[i - lo] = a[i] . x`` (int8 code rows, the int16 query, exact int32 sums) that also prefetches the
    row ``ahead`` rows on (every 64-byte line), running on from ``hi`` into the next range ``nlo..nhi`` (the
    next leaf): the hardware prefetcher follows a stream but not the jump to the next leaf, whose first rows
    would otherwise arrive cold. 1,300 int8 rows in 10 leaves not in cache, 8 rows ahead: 41 vs 51 us; the
    kernel at beam 4: 93 vs 100 us at 1e5, 108 vs 117 at 1e6 (interleaved blocks of 200 queries, this
    project's 2-core EPYC; measured on the float32 form this replaced). Integer products instead of widening
    the codes to float32: 2-6% less kernel time at 1e5 and 1e6, the same hits (one-process A/B, 2026-12-24).
    On float32 rows of ``z`` (33 lines each) prefetching was slower, so the live tree's scan does without."""
    dim = x.shape[0]
    for r in range(lo, hi):
        p = r + ahead
        if p >= hi:
            p = nlo + (p - hi)
            if p >= nhi:
                p = -1
        if p >= 0:
            for t in range(0, dim, 64):
                _prefetch(a, p, t)
        out[r - lo] = _idot_row(a, r, x)


@njit(cache=True, nogil=True)
def quantize_query(qs):
    r"""The query's spatial part on an integer grid for the code scan: ``(qi int16, step, err)`` with
    ``qs ~= step * qi`` and, for every int8 code row ``c``, ``|c . qs - step * (c . qi)| <= err`` (``|c|_2 <=
    127 sqrt(n)``, Cauchy-Schwarz against the rounding residual). The grid has at most 16,383 levels, and fewer
    where ``127 n`` levels would overflow the int32 sum of ``n`` products. On the 1e5 benchmark memories
    ``scale_r * err`` is 2.4% (median; at most 3.2%) of the code bound it is added to
    (:func:`.beam.code_error_slack`), on both generators."""
    n = qs.shape[0]
    levels = max(1, min(16383, (2 ** 31 - 1) // (127 * max(n, 1))))
    qmax = 0.0
    for t in range(n):
        qmax = max(qmax, abs(np.float64(qs[t])))
    step = qmax / levels if qmax > 0 else 1.0
    qi = np.empty(n, np.int16)
    res2 = 0.0
    for t in range(n):
        v = min(max(np.rint(np.float64(qs[t]) / step), -levels), levels)
        qi[t] = np.int16(v)
        d = np.float64(qs[t]) - v * step
        res2 += d * d
    return qi, step, 127.0 * math.sqrt(n) * math.sqrt(res2) * (1.0 + 1e-6)


@njit(inline="always", fastmath=_FM)
def _dots(a, lo, hi, x, out):
    """``out[i - lo] = a[i] . x`` for rows ``lo..hi`` in float32 (float32 rows, or int8 codes widened), one
    row at a time. A leaf is a contiguous slice and a single sequential stream is what the hardware
    prefetcher follows: on 1,300 int8 rows not in cache it takes 46 us where four interleaved rows (four
    vector accumulators, four streams in flight) took 83, and the whole kernel 89 vs 121 us at 1e5 memories,
    beam 4 (118 vs 163 at beam 6; blocks of 200 queries interleaved, this project's 2-core EPYC). numba
    compiles one version per row dtype."""
    for r in range(lo, hi):
        out[r - lo] = _dot_row(a, r, x)


@njit(cache=True, nogil=True, fastmath=_FM)
def beam_search(centroid, c_c0, snorm, omega, cos_omega, child_start, child_count, is_leaf, entry_start, entry_count,
                z, q, qn2, c, bw, k, max_children, max_depth, mode, codes, scale, slack, x0, leaf_mu, use_codes,
                max_leaves):
    """``mode``: 0 ranks children contained-first then by ``phi`` (App. C.1), 1 by centroid distance, 2
    contained-first then by centroid distance (``rank="cone"``). With ``use_codes`` the leaves are scanned on
    ``codes``/``scale``/``slack``/``x0``/``leaf_mu`` (:class:`.beam.LeafCodes`). ``q [n+1]`` is the query and
    ``qn2`` its ``|q_s|^2`` as numpy's float32 dot gives it (so that both backends put the same ``q_0`` on the
    hyperboloid); the time-flipped query is made here. ``max_leaves > 0`` scans only that many of the collected
    leaves, those best by the descent's own key, and more in that order while they hold fewer than ``k``
    entries (:func:`.beam.select_leaves`, the numpy form); 0 scans them all.

    Returns ``(rows [<=k] nearest first, their similarities exp(-d_L) (float64), their z rows [<=k, n+1],
    trace [5, T], info)``: ``trace`` holds, per scored node, its id, ``cos(phi)``, ``omega``, inside (0/1) and
    selected (0/1) (:func:`.beam.trace_depths` reads it); ``info`` is ``[candidates, fallback, D, S,
    depth_end[D], scanned leaves..., skipped leaves...]`` with ``S`` the number scanned. Five arrays, not one
    per field: each returned array costs the caller about a microsecond to box and free. With ``fallback`` (the leaves hold fewer than k entries) rows, similarities
    and vectors are unset. The hits' rows are copied here because the caller returns them
    (``SearchResult.vectors``) and they are in cache now."""
    dim = q.shape[0]
    q0 = math.sqrt(1.0 / c + qn2)
    qf = q.copy()
    qf[0] = -q0
    qs = np.empty(dim - 1, np.float32)
    qs[:] = q[1:]
    qn = math.sqrt(qn2) * (1.0 + 1e-4)
    cap = bw * max_children
    beam = np.empty(bw, np.int64)
    beam_key = np.zeros(bw, np.float64)  # each beam node's key: a collected leaf is ranked by it
    beam[0] = 0
    nb = 1
    leaves = np.empty(bw * (max_depth + 2), np.int64)
    leaf_key = np.empty(bw * (max_depth + 2), np.float64)
    nl = 0
    cand = np.empty(cap, np.int64)
    keys = np.empty(cap, np.float64)
    coss = np.empty(cap, np.float64)
    cips = np.empty(max(max_children, 1), np.float32)
    tr = np.empty((5, cap * (max_depth + 1)), np.float64)  # per scored node: id, cos(phi), omega, inside, selected
    depth_end = np.empty(max_depth + 2, np.int64)
    tpos = 0
    nd = 0
    while nb > 0:
        m = 0
        for b in range(nb):
            node = beam[b]
            if is_leaf[node]:
                leaves[nl] = node
                leaf_key[nl] = beam_key[b]
                nl += 1
                continue
            a = child_start[node]
            _dots(centroid, a, a + child_count[node], qf, cips)  # the children are contiguous rows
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
            j = cand[i]
            tr[0, tpos + i] = j
            tr[1, tpos + i] = coss[i]
            tr[2, tpos + i] = omega[j]
            tr[3, tpos + i] = 1.0 if coss[i] >= cos_omega[j] else 0.0
            tr[4, tpos + i] = 0.0
        for i in range(nb):
            beam[i] = cand[order[i]]
            beam_key[i] = keys[order[i]]
            tr[4, tpos + order[i]] = 1.0
        tpos += m
        depth_end[nd] = tpos
        nd += 1
    n_all = nl
    if 0 < max_leaves < nl:  # the best max_leaves by key (ties: collected first), more while < k entries
        lorder = np.argsort(leaf_key[:nl], kind="mergesort")
        keep = np.zeros(nl, np.bool_)
        got = 0
        for i in range(nl):
            if i >= max_leaves and got >= k:
                break
            keep[lorder[i]] = True
            got += entry_count[leaves[lorder[i]]]
        kept = np.empty(nl, np.int64)
        nk = 0
        for i in range(nl):  # scanned in collection order, as without a budget; the skipped ones after
            if keep[i]:
                kept[nk] = leaves[i]
                nk += 1
        ns = nk
        for i in range(nl):
            if not keep[i]:
                kept[ns] = leaves[i]
                ns += 1
        leaves[:nl] = kept
        nl = nk
    total = 0
    biggest = 1
    for i in range(nl):
        total += entry_count[leaves[i]]
        biggest = max(biggest, entry_count[leaves[i]])
    kk = min(k, total)
    top_ip = np.full(max(kk, 1), -np.inf, np.float64)
    top_row = np.full(max(kk, 1), -1, np.int64)
    fallback = total < k
    buf = np.empty(biggest, np.float32)
    if not fallback and not use_codes:
        worst = 0
        for i in range(nl):
            a = entry_start[leaves[i]]
            n_leaf = entry_count[leaves[i]]
            _dots(z, a, a + n_leaf, qf, buf)  # each leaf is a contiguous slice of z
            for r in range(a, a + n_leaf):
                ip = np.float64(buf[r - a])
                if ip > top_ip[worst]:
                    top_ip[worst] = ip
                    top_row[worst] = r
                    for s in range(kk):  # k is small: find the new worst by a scan
                        if top_ip[s] < top_ip[worst]:
                            worst = s
    elif not fallback:
        # pass 1 on the codes: an estimate and an error bound per row; tau = the k-th largest lower bound
        est = np.empty(total, np.float64)
        bnd = np.empty(total, np.float64)
        rows = np.empty(total, np.int64)
        lbs = np.full(kk, -np.inf, np.float64)
        worst = 0
        pos = 0
        mu1 = np.empty(1, np.float32)
        qi, qstep, qerr = quantize_query(qs)  # codes times an integer query: exact sums, one bound more
        ibuf = np.empty(biggest, np.int32)
        for i in range(nl):
            leaf = leaves[i]
            a = entry_start[leaf]
            n_leaf = entry_count[leaf]
            _dots(leaf_mu, leaf, leaf + 1, qs, mu1)
            muq = np.float64(mu1[0])
            nxt = leaves[i + 1] if i + 1 < nl else leaves[i]
            nlo = entry_start[nxt] if i + 1 < nl else 0
            nhi = nlo + entry_count[nxt] if i + 1 < nl else 0
            _idots_ahead(codes, a, a + n_leaf, qi, ibuf, nlo, nhi, 8)
            for r in range(a, a + n_leaf):
                xq = np.float64(x0[r]) * q0
                sc = np.float64(scale[r])
                e = muq + sc * qstep * np.float64(ibuf[r - a]) - xq
                d = np.float64(slack[r]) * qn + 1e-6 * xq + sc * qerr
                est[pos] = e
                bnd[pos] = d
                rows[pos] = r
                pos += 1
                lb = e - d
                if lb > lbs[worst]:
                    lbs[worst] = lb
                    for s in range(kk):
                        if lbs[s] < lbs[worst]:
                            worst = s
        tau = lbs[worst]
        # pass 2: the exact <z, q>_L (float64) of every row that may still be in the top k
        worst = 0
        for p in range(total):
            if est[p] + bnd[p] < tau:
                continue
            r = rows[p]
            ip = 0.0
            for t in range(dim):
                ip += np.float64(z[r, t]) * np.float64(qf[t])
            if ip > top_ip[worst]:
                top_ip[worst] = ip
                top_row[worst] = r
                for s in range(kk):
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
    sim = np.exp(-dist)
    vec = np.empty((kk, dim), np.float32)
    if not fallback:
        for s in range(kk):
            vec[s] = z[top_row[s]]
    info = np.empty(4 + nd + n_all, np.int64)
    info[0] = total
    info[1] = 1 if fallback else 0
    info[2] = nd
    info[3] = nl
    info[4:4 + nd] = depth_end[:nd]
    info[4 + nd:] = leaves[:n_all]
    return top_row[:kk], sim, vec, tr[:, :tpos], info


@njit(cache=True, nogil=True, error_model="numpy")  # no zero-division checks (scale is never 0): ~10% faster, same bits
def quantize_leaves_into(z, leaves, entry_start, entry_count, gamma, codes, scale, slack, leaf_mu, x0):
    """numba form of :func:`.beam.leaf_codes` (same arithmetic, one pass per leaf) for the given ``leaves``,
    written into ``codes, scale, slack, leaf_mu, x0`` (the rows and nodes of other leaves are not touched, so
    two threads can each code some of the leaves); see there and :func:`.beam.code_error_slack` for the
    formulas. ``x0`` (the time coordinates) comes from the same pass: a strided read of ``z[:, 0]`` alone
    touches every page of ``z``."""
    ns = z.shape[1] - 1
    acc = np.zeros(ns, np.float64)
    mu = np.zeros(ns, np.float64)
    res = np.zeros(ns, np.float64)
    for leaf in leaves:
        a = entry_start[leaf]
        b = a + entry_count[leaf]
        if b <= a:
            continue
        acc[:] = 0.0
        for r in range(a, b):  # row by row, as numpy's mean over axis 0
            for t in range(ns):
                acc[t] += np.float64(z[r, t + 1])
        mun = 0.0
        for t in range(ns):
            leaf_mu[leaf, t] = np.float32(acc[t] / (b - a))
            mu[t] = np.float64(leaf_mu[leaf, t])
            mun += mu[t] * mu[t]
        mun = math.sqrt(mun)
        for r in range(a, b):
            x0[r] = z[r, 0]
            m = 0.0
            for t in range(ns):
                res[t] = np.float64(z[r, t + 1]) - mu[t]
                m = max(m, abs(res[t]))
            sc = np.float32(m / 127.0)
            if sc == 0:
                sc = np.float32(1.0)
            sc64 = np.float64(sc)
            e2 = 0.0
            c2 = 0.0
            for t in range(ns):
                cd = min(max(np.rint(res[t] / sc64), -127.0), 127.0)
                codes[r, t] = np.int8(cd)
                rec = cd * sc64
                e2 += (res[t] - rec) ** 2
                c2 += rec * rec
            scale[r] = sc
            s = math.sqrt(e2) * (1.0 + 1e-6) + gamma * (mun + math.sqrt(c2)) + 1e-30
            slack[r] = np.nextafter(np.float32(s), np.float32(np.inf))


def quantize_leaves(z, leaves, entry_start, entry_count, num_nodes, gamma, split_rows=1 << 16):
    """``(codes, scale, slack, leaf_mu, x0)`` of every row of ``leaves`` (:func:`quantize_leaves_into`); from
    ``split_rows`` rows on, two threads each code the leaves of about half of the rows (the same arrays)."""
    n_rows, dim = z.shape
    ns = dim - 1
    codes = np.zeros((n_rows, ns), np.int8)
    scale = np.zeros(n_rows, np.float32)
    slack = np.zeros(n_rows, np.float32)
    x0 = np.zeros(n_rows, np.float32)
    leaf_mu = np.zeros((num_nodes, ns), np.float32)
    out = (codes, scale, slack, leaf_mu, x0)
    leaves = np.asarray(leaves, np.int64)
    if leaves.size < 2 or n_rows < split_rows:
        quantize_leaves_into(z, leaves, entry_start, entry_count, gamma, *out)
        return out
    rows = np.cumsum(entry_count[leaves])
    half = int(np.searchsorted(rows, rows[-1] // 2))
    half = min(max(half, 1), leaves.size - 1)
    a, b = leaves[:half], leaves[half:]
    in_two_halves(lambda: quantize_leaves_into(z, a, entry_start, entry_count, gamma, *out),
                  lambda: quantize_leaves_into(z, b, entry_start, entry_count, gamma, *out))
    return out
