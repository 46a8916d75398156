r"""Optional numba kernels of :class:`~echo_vla.memory.live.LiveConeTree` insertion (Eq. 4), used when numba
is installed. They compute what the numpy path of ``live.py`` computes (``tests/test_memory_live.py`` checks
that both build the same tree; the lift's ``|z_s|^2`` is summed in order here and by BLAS there, so ``z_0``
may differ in its last bit): the lift onto the hyperboloid, the Eq. 4 descent (``eq4_choose_child`` at every
node, through ``cos_exterior_angle``), the near-duplicate screen of the leaf, and the centroid refresh of the
path (``centroid_from_sum``, ``half_aperture_np``). Import fails cleanly without numba.

They release the GIL (``nogil``), so that a search in another thread runs while the writer descends. Each
return to Python must take the GIL back, which a busy reader's Python holds, so the common-case insertion is
one call: :func:`lift_place_and_write` (one ``insert``: lift, descent, slot, path centroids) and
:func:`place_and_write_many` (a stretch of a batch). None changes the tree's structure (``add_to_path``
rewrites float rows in place, which a concurrent search may see half-written: a ranking drift of one insert,
never an invalid node; see ``live.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from echo_vla.geometry.kernels import np_dist_from_norms
from echo_vla.memory.lorentz_np import x0_band

# the band of near-duplicate candidates (lorentz_np.x0_band) and the distance dist_rows computes, compiled
# into the descent
_x0_band = njit(inline="always")(x0_band)
_dist_from_norms = njit(inline="always")(np_dist_from_norms)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def descend(centroid, c_c0, snorm, cos_omega, child_start, child_count, is_leaf, depth, entry_start, entry_count,
            zbuf, zf, z0, c, W, max_depth, path, dup_tol, x0_slack):
    # zf: the time-flipped point in float32 (inner products are float32 BLAS, as in the search kernel)
    """Eq. 4 descent of the time-flipped point ``zf`` from the root; fills ``path`` (root first).

    Returns ``(length, branch_at, dup_slot, dup_d)``: ``branch_at >= 0`` is the node under which Eq. 4 opens a
    new branch (the path ends there); otherwise the path ends at a leaf and ``dup_slot`` is, of its entries
    that can lie within ``dup_tol`` (their ``x_0`` in :func:`.lorentz_np.x0_band` with ``x0_slack``), the
    nearest, and ``dup_d`` its distance in float64 from the space parts, as ``lorentz_np.dist_rows`` computes
    it (-1 / inf for none, or with ``dup_tol = 0``). Only those entries are read whole: a leaf of 170 entries is
    340 KB of ``zbuf``, their ``x_0`` 170 cache lines."""
    node = 0
    path[0] = 0
    ln = 1
    while not is_leaf[node]:
        a = child_start[node]
        cnt = child_count[node]
        if cnt == 0:
            return ln, node, -1, np.inf
        best_in = -1
        best_cos = -np.inf
        best_ip = -1
        best_ipv = -np.inf
        ips = np.dot(centroid[a: a + cnt], zf)  # BLAS gemv on the contiguous children
        for j in range(a, a + cnt):
            ip = np.float64(ips[j - a])
            cip = c * ip
            den = cip * cip - 1.0
            if den < 1e-12:
                den = 1e-12
            sn = snorm[j]
            if sn < 1e-12:
                sn = 1e-12
            cphi = (z0 + cip * c_c0[j]) / (sn * math.sqrt(den))
            if cphi >= cos_omega[j] and cphi > best_cos:
                best_cos = cphi
                best_in = j
            if ip > best_ipv:
                best_ipv = ip
                best_ip = j
        if best_in >= 0:
            node = best_in
        elif cnt < W and depth[node] + 1 <= max_depth:
            return ln, node, -1, np.inf
        else:
            node = best_ip
        path[ln] = node
        ln += 1
    s0 = entry_start[node]
    n = entry_count[node]
    dup = -1
    dd = np.inf
    if n > 0 and dup_tol > 0:
        lo, hi = _x0_band(z0, dup_tol, c, x0_slack)
        sy = 0.0
        for t in range(1, zf.shape[0]):
            sy += np.float64(zf[t]) * np.float64(zf[t])
        for r in range(s0, s0 + n):
            x0 = np.float64(zbuf[r, 0])
            if x0 < lo or x0 > hi:
                continue
            sx = 0.0
            dot = 0.0
            for t in range(1, zf.shape[0]):
                xv = np.float64(zbuf[r, t])
                sx += xv * xv
                dot += xv * np.float64(zf[t])
            d = _dist_from_norms(sx, sy, dot, c)
            if d < dd:
                dd = d
                dup = r
    return ln, -1, dup, dd


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def add_to_path(sums, centroid, snorm, c_c0, omega, cos_omega, path, ln, z, count, c, K):
    """``sums[path] += count * z`` and the path's centroids, ``||mu_s||``, ``c mu_0``, ``omega``, ``cos omega``
    recomputed from the sums: ``mu = s / (sqrt(c) |<s, s>_L|^(1/2))`` with ``mu_0`` from the space part
    (``centroid_from_sum``), ``omega = asin(min(2K / (sqrt(c) ||mu_s||), 1 - 1e-6))`` (``half_aperture_np``),
    in float64; the centroid row is stored in float32 and the cached quantities are taken from that row."""
    dim = z.shape[0]
    sc = math.sqrt(c)
    for p in range(ln):
        i = path[p]
        sq = 0.0
        for t in range(dim):
            sums[i, t] += count * z[t]
        ss = 0.0
        for t in range(1, dim):
            ss += sums[i, t] * sums[i, t]
        sq = ss - sums[i, 0] * sums[i, 0]
        if -sq < 1e-30:
            sq = -1e-30
        scale = 1.0 / (sc * math.sqrt(-sq))
        xs2 = 0.0
        for t in range(1, dim):
            x = sums[i, t] * scale
            centroid[i, t] = np.float32(x)
            xf = np.float64(centroid[i, t])
            xs2 += xf * xf
        x0 = math.sqrt(1.0 / c + ss * scale * scale)
        centroid[i, 0] = np.float32(x0)
        sn = math.sqrt(xs2)
        if sn < 1e-12:
            sn = 1e-12
        snorm[i] = sn
        c_c0[i] = c * np.float64(centroid[i, 0])
        r = sn if sn > 1e-6 else 1e-6
        ratio = 2.0 * K / (sc * r)
        if ratio > 1.0 - 1e-6:
            ratio = 1.0 - 1e-6
        om = math.asin(ratio)
        omega[i] = om
        cos_omega[i] = math.cos(om)


@njit(cache=True, nogil=True)
def lift_row(zin, c, z, zf):
    """``z``: ``zin`` in float64 with ``z_0 = sqrt(1/c + ||z_s||^2)`` recomputed on the hyperboloid (Eq. 1), the
    squares summed in order; ``zf``: ``z`` in float32 with its time coordinate negated (the descent's
    float32 product with it is the Lorentz inner product). Returns False, and leaves both half written, when
    ``zin[0]`` or a space coordinate is not finite (``||z_s||^2`` is finite iff every one is).

    Compiled without fastmath, and not inlined by numba, so that every caller (one row, a batch, the step by
    step path) gets the same bits."""
    n2 = 0.0
    for t in range(1, zin.shape[0]):
        x = np.float64(zin[t])
        z[t] = x
        n2 += x * x
    if not (math.isfinite(n2) and math.isfinite(np.float64(zin[0]))):
        return False
    z[0] = math.sqrt(1.0 / c + n2)
    for t in range(z.shape[0]):
        zf[t] = np.float32(z[t])
    zf[0] = -zf[0]
    return True


@njit(cache=True, nogil=True)
def lift_rows(zin, c, z, zf):
    """:func:`lift_row` for every row of ``zin [B, n+1]`` into ``z`` / ``zf``; returns the first row that is not
    finite, or -1."""
    for i in range(zin.shape[0]):
        if not lift_row(zin[i], c, z[i], zf[i]):
            return i
    return -1


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def place_and_write(centroid, c_c0, snorm, omega, cos_omega, sums, child_start, child_count, is_leaf, depth,
                    entry_start, entry_count, entry_cap, zbuf, slot_row, zf, z, c, K, W, max_depth, path, dup_tol,
                    x0_slack, dup_screen, row, count):
    """:func:`descend` and, when the insertion needs nothing of Python, its write, in one GIL-free call.

    Returns ``(length, branch_at, dup_slot, dup_d, leaf)``: the first four as :func:`descend` returns them;
    ``leaf >= 0`` when ``z`` (float64, ``z[0]`` on the hyperboloid) went into the leaf's next free slot
    (``zbuf``, ``slot_row = row``) and the path's sums and centroids took ``count * z`` (:func:`add_to_path`);
    the caller then publishes the slot by raising ``entry_count[leaf]``. ``leaf = -1`` (nothing written) where
    Eq. 4 opens a branch, the leaf's nearest candidate passes the near-duplicate screen (``dup_d <
    dup_screen``, a little over ``dup_tol``; confirmed by the caller), or the leaf's region is full."""
    ln, branch_at, dslot, dd = descend(centroid, c_c0, snorm, cos_omega, child_start, child_count, is_leaf, depth,
                                        entry_start, entry_count, zbuf, zf, z[0], c, W, max_depth, path, dup_tol,
                                        x0_slack)
    if branch_at >= 0 or (dslot >= 0 and dd < dup_screen):
        return ln, branch_at, dslot, dd, -1
    leaf = path[ln - 1]
    n = entry_count[leaf]
    if n >= entry_cap[leaf]:
        return ln, branch_at, dslot, dd, -1
    s = entry_start[leaf] + n
    for t in range(z.shape[0]):
        zbuf[s, t] = np.float32(z[t])
    slot_row[s] = row
    add_to_path(sums, centroid, snorm, c_c0, omega, cos_omega, path, ln, z, count, c, K)
    return ln, branch_at, dslot, dd, leaf


@njit(cache=True, nogil=True)
def lift_place_and_write(centroid, c_c0, snorm, omega, cos_omega, sums, child_start, child_count, is_leaf, depth,
                         entry_start, entry_count, entry_cap, zbuf, slot_row, zin, z, zf, c, K, W, max_depth, path,
                         dup_tol, x0_slack, dup_screen, row, count):
    """One ``insert`` in one GIL-free call: :func:`lift_row` of the raw vector ``zin`` into the buffers ``z`` /
    ``zf``, then :func:`place_and_write`. Returns its five values; ``leaf = -2`` (nothing read or written) when
    ``zin`` is not finite. A writer beside a searching thread gives the GIL up once per entry, not once per
    numpy call of the lift."""
    if not lift_row(zin, c, z, zf):
        return 0, -1, -1, np.inf, -2
    return place_and_write(centroid, c_c0, snorm, omega, cos_omega, sums, child_start, child_count, is_leaf, depth,
                           entry_start, entry_count, entry_cap, zbuf, slot_row, zf, z, c, K, W, max_depth, path,
                           dup_tol, x0_slack, dup_screen, row, count)


@njit(cache=True, nogil=True)
def place_and_write_many(centroid, c_c0, snorm, omega, cos_omega, sums, child_start, child_count, is_leaf, depth,
                         entry_start, entry_count, entry_cap, zbuf, slot_row, zfs, zs, c, K, W, max_depth, path,
                         dup_tol, x0_slack, dup_screen, rows, counts, i0, since_check, leaf_capacity, min_split_size,
                         check_every):
    """:func:`place_and_write` for rows ``i0, i0+1, ...`` of ``zs`` / ``zfs``, each published on its own
    (``entry_count[leaf] += 1`` after its slot and path are written) with the live tree's split check, in one
    GIL-free call: a writer beside busy readers takes the GIL once per batch, not once per entry.

    Stops at the first row that needs Python and returns ``(i, status, published, length, branch_at,
    dup_slot, dup_d, leaf)``: ``status`` 0 when every row is in (``i = len(zs)``), 1 when row ``i`` was not
    written (``place_and_write`` returned ``leaf = -1``; the descent fields are its), 2 when row ``i`` was
    published and its ``leaf`` is due for the Eq. 5 check (``since_check[leaf]`` already reset);
    ``published`` counts the rows this call published."""
    published = 0
    for i in range(i0, zs.shape[0]):
        ln, branch_at, dslot, dd, leaf = place_and_write(
            centroid, c_c0, snorm, omega, cos_omega, sums, child_start, child_count, is_leaf, depth, entry_start,
            entry_count, entry_cap, zbuf, slot_row, zfs[i], zs[i], c, K, W, max_depth, path, dup_tol, x0_slack,
            dup_screen, rows[i], counts[i])
        if leaf < 0:
            return i, 1, published, ln, branch_at, dslot, dd, -1
        n = entry_count[leaf] + 1
        entry_count[leaf] = n  # publishes the slot: after its row, its z and the path's centroids
        published += 1
        k = since_check[leaf] + 1
        since_check[leaf] = k
        if n > leaf_capacity or (n >= min_split_size and k >= check_every):
            since_check[leaf] = 0
            return i, 2, published, ln, branch_at, dslot, dd, leaf
    return zs.shape[0], 0, published, 0, -1, -1, np.inf, -1
