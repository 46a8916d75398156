r"""Optional numba kernels of :class:`~echo_vla.memory.live.LiveConeTree` insertion (Eq. 4), used when numba
is installed. They compute what the numpy path of ``live.py`` computes (``tests/test_memory_live.py`` checks
that both build the same tree; the lift's ``|z_s|^2`` is summed in order here and by BLAS there, so ``z_0``
may differ in its last bit): the lift onto the hyperboloid, the Eq. 4 descent (``eq4_choose_child`` at every
node, through ``cos_exterior_angle``), the near-duplicate screen of the leaf, the centroid refresh of the
path (``centroid_from_sum``, ``half_aperture_np``) and the Eq. 5 split (the violation ratio, Lorentzian 2-means
on the draws of the numpy path, the rows' move into the halves' regions). Import fails cleanly without numba.

They release the GIL (``nogil``), so that a search in another thread runs while the writer descends. Each
return to Python must take the GIL back, which a busy reader's Python holds, so the common-case insertion is
one call: :func:`lift_place_and_write` (one ``insert``: lift, descent, slot, path centroids) and
:func:`place_and_write_many` (a stretch of a batch); a split check is at most three
(:func:`violation_ratio_rows`, :func:`split_mask`, :func:`split_write`). None changes the published structure (``add_to_path`` rewrites float rows in place, which
a concurrent search may see half-written: a ranking drift of one insert, never an invalid node;
``split_write`` fills new regions of the copy that ``live.py`` publishes after it; see ``live.py``).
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


# ---------------------------------------------------------------------------------------------- Eq. 5 splits
# What LiveConeTree._maybe_split and _split compute with numpy (builder.violation_ratio, lorentz_np.two_means_np,
# nearer_second, the halves' sums), in at most three GIL-free calls: a split check beside a searching thread
# gives the GIL up two or three times, not at each of the dozens of numpy calls of the Python path. The products are float32 BLAS (np.dot) as
# there, the rest float64 in the same order of operations, so that both backends make the same decisions on
# the same draws; reductions that numpy sums pairwise are summed in order here (last-bit differences).

@njit(cache=True, nogil=True)
def _flip32(x, out):
    for t in range(x.shape[0]):
        out[t] = np.float32(x[t])
    out[0] = -out[0]


@njit(cache=True, nogil=True)
def violation_ratio_rows(centroid, block, w, K, c):
    r"""``r_viol(mu) = sum_z w_z 1[phi(mu, z) > omega(mu)] / sum_z w_z`` (Eq. 5) of the rows ``block`` under the
    float32 centroid row ``centroid``: ``phi`` from ``<mu, z>_L`` (float32 product) as
    ``lorentz_np.exterior_angle_from_inner``, ``omega`` as ``half_aperture_np`` (``builder.violation_ratio``)."""
    flip = np.empty(centroid.shape[0], np.float32)
    _flip32(centroid, flip)
    ip = np.dot(block, flip)
    sn2 = 0.0
    for t in range(1, centroid.shape[0]):
        x = np.float64(centroid[t])
        sn2 += x * x
    snorm = math.sqrt(sn2)
    r = snorm if snorm > 1e-6 else 1e-6
    ratio = 2.0 * K / (math.sqrt(c) * r)
    if ratio > 1.0 - 1e-6:
        ratio = 1.0 - 1e-6
    omega = math.asin(ratio)
    apex0 = np.float64(centroid[0])
    sd = snorm if snorm > 1e-12 else 1e-12
    num = 0.0
    den = 0.0
    for i in range(block.shape[0]):
        cip = c * np.float64(ip[i])
        d2 = cip * cip - 1.0
        if d2 < 1e-12:
            d2 = 1e-12
        cphi = (np.float64(block[i, 0]) + cip * apex0) / (sd * math.sqrt(d2))
        cphi = min(max(cphi, -1.0 + 1e-6), 1.0 - 1e-6)
        if math.acos(cphi) > omega:
            num += w[i]
        den += w[i]
    return num / den if den > 0 else np.nan  # no weight: NaN, as numpy's 0 / 0 (never <= tau, so it splits)


@njit(cache=True, nogil=True)
def _centroid_from_sum_row(s, c, out):
    """``lorentz_np.centroid_from_sum`` of one float64 sum into ``out`` (float64)."""
    ss = 0.0
    for t in range(1, s.shape[0]):
        ss += s[t] * s[t]
    sq = -(s[0] * s[0]) + ss
    scale = 1.0 / (math.sqrt(c) * math.sqrt(max(-sq, 1e-30)))
    xs2 = 0.0
    for t in range(1, s.shape[0]):
        x = s[t] * scale
        out[t] = x
        xs2 += x * x
    out[0] = math.sqrt(1.0 / c + xs2)


@njit(cache=True, nogil=True)
def _direction(cents, out):
    """``lorentz_np.split_direction`` of the float32-rounded centroids: ``flip_time(mu_1 - mu_0)``, the
    difference in float64, the result in float32."""
    for t in range(cents.shape[1]):
        out[t] = np.float32(np.float64(np.float32(cents[1, t])) - np.float64(np.float32(cents[0, t])))
    out[0] = -out[0]


@njit(cache=True, nogil=True)
def _assign(x, cents, d32, out):
    """``out[i] = <x_i, mu_1 - mu_0>_L > 0`` (``lorentz_np.nearer_second``; ``d32`` a work buffer); returns how
    many rows went to the second centroid."""
    _direction(cents, d32)
    prod = np.dot(x, d32)
    k = 0
    for i in range(x.shape[0]):
        out[i] = prod[i] > 0
        k += out[i]
    return k


@njit(cache=True, nogil=True)
def two_means_rows(x, w, first, u, iters, c):
    r"""``lorentz_np.two_means_np(x, w, iters=iters, c=c)`` (App. B.1) given its generator's two draws:
    ``first`` (``rng.integers(n)``) and ``u`` (the ``rng.random()`` behind ``rng.choice(n, p=d2 / d2.sum())``,
    the k-means++ second centre by inverse CDF). Returns the float64 centroids ``[2, n+1]`` (the caller rounds
    them to float32, as ``two_means_np`` returns them). All squared distances zero (every row ``x[first]``):
    the second centre is row ``int(u n)``, where numpy draws another integer."""
    n, dim = x.shape
    flip = np.empty(dim, np.float32)
    _flip32(x[first], flip)
    ip = np.dot(x, flip)
    sc = math.sqrt(c)
    cdf = np.empty(n)
    total = 0.0
    for i in range(n):
        d = math.acosh(max(-c * np.float64(ip[i]), 1.0)) / sc
        cdf[i] = d * d
        total += cdf[i]
    if total > 0:
        acc = 0.0
        for i in range(n):
            acc += cdf[i] / total
            cdf[i] = acc
        last = cdf[n - 1]
        second = n - 1
        for i in range(n):  # searchsorted(cdf / cdf[-1], u, side="right")
            if cdf[i] / last > u:
                second = i
                break
    else:
        second = min(int(u * n), n - 1)
    cents = np.empty((2, dim))
    for t in range(dim):
        cents[0, t] = np.float64(x[first, t])
        cents[1, t] = np.float64(x[second, t])
    w32 = np.empty(n, np.float32)
    for i in range(n):
        w32[i] = np.float32(w[i])
    total_sum = np.dot(w32, x)
    labels = np.zeros(n, np.bool_)
    new = np.zeros(n, np.bool_)
    wl = np.empty(n, np.float32)
    d32 = np.empty(dim, np.float32)
    s = np.empty(dim)
    for it in range(iters):
        k = _assign(x, cents, d32, new)
        if k == 0 or k == n:  # keep both clusters non-empty: move the worst-fitting point
            _flip32(cents[1] if new[0] else cents[0], flip)
            fit = np.dot(x, flip)
            far = 0
            for i in range(1, n):
                if fit[i] < fit[far]:
                    far = i
            new[far] = not new[far]
        changed = 0
        for i in range(n):
            if it == 0 or new[i] != labels[i]:
                changed += 1
            labels[i] = new[i]
        if changed == 0:
            break
        for i in range(n):
            wl[i] = w32[i] if labels[i] else np.float32(0.0)
        s1 = np.dot(wl, x)
        for t in range(dim):
            s[t] = np.float64(total_sum[t]) - np.float64(s1[t])
        _centroid_from_sum_row(s, c, cents[0])
        for t in range(dim):
            s[t] = np.float64(s1[t])
        _centroid_from_sum_row(s, c, cents[1])
    return cents


@njit(cache=True, nogil=True)
def split_mask(block, w, fit, first, u, iters, c, mask):
    """The Eq. 5 split of a leaf whose rows are ``block`` (count weights ``w``; ``LiveConeTree._maybe_split``,
    after its violation check): Lorentzian 2-means on the rows ``fit`` (all, or the caller's sample) and
    ``mask`` the rows nearer the second centroid. Returns 1 when ``mask`` splits the leaf, 2 when 2-means
    leaves one side empty."""
    n = block.shape[0]
    if fit.shape[0] == n:
        cents = two_means_rows(block, w, first, u, iters, c)
    else:
        x = np.empty((fit.shape[0], block.shape[1]), np.float32)
        wf = np.empty(fit.shape[0])
        for j in range(fit.shape[0]):
            for t in range(block.shape[1]):
                x[j, t] = block[fit[j], t]
            wf[j] = w[fit[j]]
        cents = two_means_rows(x, wf, first, u, iters, c)
    k = _assign(block, cents, np.empty(block.shape[1], np.float32), mask)
    return 1 if 0 < k < n else 2


@njit(cache=True, nogil=True)
def split_write(zbuf, slot_row, count, s, n, mask, starts, sums, targets):
    """The rows ``zbuf[s:s+n]`` and their ``slot_row`` into the regions ``starts[0]`` (``mask`` False) and
    ``starts[1]`` (True), each in row order, and ``sums[targets[h]]`` the count-weighted sum of half ``h``
    (float32 product, stored in float64, as ``LiveConeTree._split`` computes it). Returns the halves' sizes.
    The regions are new: the rows read are not overwritten (a search of the previous view still reads them)."""
    dim = zbuf.shape[1]
    j = np.empty(2, np.int64)
    j[0] = starts[0]
    j[1] = starts[1]
    for i in range(n):
        h = 1 if mask[i] else 0
        r = s + i
        d = j[h]
        for t in range(dim):
            zbuf[d, t] = zbuf[r, t]
        slot_row[d] = slot_row[r]
        j[h] = d + 1
    for h in range(2):
        a = starts[h]
        m = j[h] - a
        wh = np.empty(m, np.float32)
        for i in range(m):
            wh[i] = np.float32(count[slot_row[a + i]])
        sm = np.dot(wh, zbuf[a: a + m])
        for t in range(dim):
            sums[targets[h], t] = np.float64(sm[t])
    return j[0] - starts[0], j[1] - starts[1]
