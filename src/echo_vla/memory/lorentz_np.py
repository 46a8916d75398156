r"""NumPy fast paths of a few :mod:`echo_vla.geometry` functions, for the batch-size-1 control loop.

Torch dispatch costs a few microseconds per op, which dominates a search that touches a handful of small
matrices. These functions compute the same quantities on numpy arrays in the layouts the memory keeps
(cached norms, precomputed inner products); the distance formulas themselves are the numpy kernels of
:mod:`echo_vla.geometry.kernels`. Each docstring names the geometry function it mirrors, and
``tests/test_memory_geometry_np.py`` checks that they agree. They take the
Minkowski inner products precomputed by one matrix product against the *time-flipped* query
``q' = (-q_0, q_1, ..., q_n)``, because ``z @ q' = <z, q>_L`` for every row ``z`` at once (Eq. 1).
"""

from __future__ import annotations

import math

import numpy as np

from echo_vla.geometry.kernels import np_dist_from_inner, np_dist_from_norms

__all__ = [
    "flip_time",
    "minkowski_rows",
    "dist_rows",
    "half_aperture_np",
    "exterior_angle_from_inner",
    "centroid_from_sum",
    "two_means_np",
    "nearer_second",
    "split_direction",
    "x0_band",
    "x0_deviation",
]

_ANGLE_EPS = 1e-6


def flip_time(q: np.ndarray) -> np.ndarray:
    """``q' = (-q_0, q_1..q_n)``: the vector whose Euclidean dot product with ``z`` is ``<z, q>_L``."""
    out = np.array(q, dtype=np.float32, copy=True)
    out[..., 0] = -out[..., 0]
    return out


def x0_band(z0: float, tol: float, c: float, slack: float) -> tuple[float, float]:
    r"""``(lo, hi)``: every stored point ``x`` within ``d_L(x, z) < tol`` of ``z`` has its time coordinate
    ``x_0`` in ``[lo, hi]``, so a near-duplicate search reads one coordinate per row and scores only those.

    ``d_L(x, z) >= |r_x - r_z|`` with ``r = acosh(sqrt(c) x_0') / sqrt(c)`` (the triangle inequality through the
    origin), where ``x_0' = sqrt(1/c + |x_s|^2)`` is the time coordinate :func:`dist_rows` lifts from the space
    part; ``slack`` bounds ``|x_0 / x_0' - 1|`` for the stored rows (their float32 rounding, or what a caller's
    off-hyperboloid rows measure), and the float64 rounding of this function is covered by ``1e-9`` on ``tol``
    and ``1e-12`` on the bounds. Scalars only (numba compiles it into the insertion kernel).
    """
    sc = math.sqrt(c)
    r = math.acosh(max(sc * z0, 1.0)) / sc
    t = tol * (1.0 + 1e-9)
    lo = math.cosh(sc * max(r - t, 0.0)) / sc * (1.0 - slack) * (1.0 - 1e-12)
    hi = math.cosh(sc * (r + t)) / sc * (1.0 + slack) * (1.0 + 1e-12)
    return lo, hi


def x0_deviation(z: np.ndarray, c: float = 1.0, chunk: int = 65536) -> float:
    """``max_i |z_i,0 / z_i,0' - 1|``, with ``z_0' = sqrt(1/c + |z_s|^2)`` in float64: how far stored rows'
    time coordinates are from the ones :func:`dist_rows` lifts (the ``slack`` of :func:`x0_band`); 0 for none."""
    worst = 0.0
    for a in range(0, len(z), chunk):
        b = np.asarray(z[a: a + chunk], dtype=np.float64)
        lift = np.sqrt(1.0 / c + np.einsum("ij,ij->i", b[:, 1:], b[:, 1:]))
        if b.size:
            worst = max(worst, float(np.max(np.abs(b[:, 0] / lift - 1.0))))
    return worst


def minkowski_rows(z: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``<z_i, q>_L`` for every row of ``z`` (mirrors ``geometry.inner``)."""
    return z @ flip_time(q)


def dist_rows(x: np.ndarray, y: np.ndarray, c: float = 1.0) -> np.ndarray:
    r"""``d_L(x_i, y)`` in float64 through the squared chord (mirrors ``geometry.dist``), for rows ``x [k, n+1]``
    (or one point) and one point or matching rows ``y``: the norms and dot products of
    :func:`~echo_vla.geometry.kernels.np_dist_from_norms`, so that the k hits of a search are scored in
    microseconds."""
    single = np.ndim(x) == 1
    xs = np.atleast_2d(x)[:, 1:].astype(np.float64)
    ys = np.asarray(y)[..., 1:].astype(np.float64)
    sx = np.einsum("ij,ij->i", xs, xs)
    if ys.ndim == 1:
        sy = float(ys @ ys)
        dot = xs @ ys
    else:
        ys = np.broadcast_to(ys, xs.shape)
        sy = np.einsum("ij,ij->i", ys, ys)
        dot = np.einsum("ij,ij->i", xs, ys)
    d = np_dist_from_norms(sx, sy, dot, c)
    return d[0] if single else d


def half_aperture_np(space_norm: np.ndarray, K: float = 0.1, c: float = 1.0) -> np.ndarray:
    """``omega = asin(2K / (sqrt(c) ||x_space||))``, clamped to ~pi/2 near the apex (App. B.2).

    Mirrors ``geometry.half_aperture``; takes the space norms so that callers can cache them.
    """
    r = np.maximum(np.asarray(space_norm, dtype=np.float64), 1e-6)
    ratio = 2.0 * K / (np.sqrt(c) * r)
    return np.arcsin(np.minimum(ratio, 1.0 - _ANGLE_EPS))


def exterior_angle_from_inner(
    ip: np.ndarray, apex0: np.ndarray, apex_snorm: np.ndarray, x0: float | np.ndarray, c: float = 1.0
) -> np.ndarray:
    r"""Exterior angle ``phi(apex, x)`` from ``<apex, x>_L`` (mirrors ``geometry.exterior_angle``).

    ``cos(phi) = (x_0 + c<apex, x>_L apex_0) / (||apex_s|| sqrt((c<apex, x>_L)^2 - 1))`` (MERU's oxy angle,
    App. B.2 / docs/architecture.md): 0 when ``x`` lies straight on from ``apex`` away from the origin.
    """
    cip = c * np.asarray(ip, dtype=np.float64)
    numer = x0 + cip * apex0
    denom = np.maximum(apex_snorm, 1e-12) * np.sqrt(np.maximum(cip * cip - 1.0, 1e-12))
    return np.arccos(np.clip(numer / denom, -1.0 + _ANGLE_EPS, 1.0 - _ANGLE_EPS))


def centroid_from_sum(s: np.ndarray, c: float = 1.0) -> np.ndarray:
    r"""Lorentzian centroid from a (weighted) sum of points: ``s / (sqrt(c) |<s, s>_L|^{1/2})``.

    Mirrors ``geometry.lorentz_centroid`` (Law et al., 2019), which minimises the weighted squared Lorentzian
    distance; the time coordinate is recomputed from the space part so that the result lies on L^n.
    Works on one sum ``[n+1]`` or rows ``[M, n+1]``.
    """
    s = np.asarray(s, dtype=np.float64)
    sq = -(s[..., 0] ** 2) + (s[..., 1:] ** 2).sum(-1)
    scale = 1.0 / (np.sqrt(c) * np.sqrt(np.maximum(-sq, 1e-30)))
    xs = s[..., 1:] * scale[..., None]
    x0 = np.sqrt(1.0 / c + (xs * xs).sum(-1, keepdims=True))
    return np.concatenate([x0, xs], axis=-1)


def two_means_np(
    x: np.ndarray, weights: np.ndarray | None = None, *, iters: int = 10, seed: int = 0, c: float = 1.0,
    return_settled: bool = False,
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, bool]:
    r"""Lorentzian 2-means on numpy (mirrors ``geometry.lorentz_kmeans(x, 2, ...)``, App. B.1).

    k-means++ seeding (second centre drawn with probability proportional to the squared geodesic distance
    to the first), assignment to the nearer centroid -- the larger Minkowski inner product, since
    ``d_L = acosh(-c<x, mu>_L)/sqrt(c)`` is decreasing in it -- and the closed-form weighted centroid update
    (:func:`centroid_from_sum`). The tree splits thousands of nodes while it is built, where the torch
    version's per-call validation dominates. ``x [N, n+1]`` -> ``(labels [N] int64, centroids [2, n+1])``.

    ``labels`` is the last assignment step's; with ``return_settled`` a third value says whether it is also
    the plain assignment to the returned centroids (the steps stopped because no label changed, and no point
    was moved to keep a cluster non-empty), which saves a caller that needs it one more product.
    """
    x = np.asarray(x, dtype=np.float32)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"two_means_np needs at least 2 points, got {n}")
    if iters < 1:
        raise ValueError(f"two_means_np needs iters >= 1, got {iters}")
    w = np.ones(n, np.float64) if weights is None else np.asarray(weights, dtype=np.float64)
    rng = np.random.default_rng(seed)
    first = int(rng.integers(n))
    d2 = np_dist_from_inner(x @ flip_time(x[first]), c) ** 2
    total = float(d2.sum())
    second = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
    cents = np.stack([x[first], x[second]]).astype(np.float64)
    labels: np.ndarray | None = None
    w32 = w.astype(np.float32)
    total_sum = (w32 @ x).astype(np.float64)
    settled = False
    for _ in range(iters):
        new = nearer_second(x, cents.astype(np.float32))  # the centroids returned: `settled` holds for them
        moved = bool(new.all() or not new.any())
        if moved:  # keep both clusters non-empty: move the worst-fitting point
            far = int(np.argmin(x @ flip_time(cents[int(new[0])])))
            new[far] = not new[far]
        changed = n if labels is None else int(np.count_nonzero(new != labels))
        labels = new
        if changed == 0:
            settled = not moved
            break
        s1 = ((w32 * labels) @ x).astype(np.float64)  # in float32 like total_sum: no float64 copy of x
        cents = centroid_from_sum(np.stack([total_sum - s1, s1]), c)
    labels = labels.astype(np.int64)
    if return_settled:
        return labels, cents.astype(np.float32), settled
    return labels, cents.astype(np.float32)


def split_direction(cents: np.ndarray) -> np.ndarray:
    """``flip_time(mu_1 - mu_0)`` in float32, the difference taken in float64: the vector whose product with a
    row is ``<x, mu_1 - mu_0>_L`` (the test of :func:`nearer_second`)."""
    return flip_time(np.asarray(cents[1], np.float64) - np.asarray(cents[0], np.float64))


def nearer_second(x: np.ndarray, cents: np.ndarray) -> np.ndarray:
    r"""Rows of ``x`` nearer to ``cents[1]`` than to ``cents[0]`` (the assignment step of :func:`two_means_np`).

    ``d_L`` decreases in ``<x, mu>_L``, so the test is ``<x, mu_1 - mu_0>_L > 0``: one float32 product of ``x``
    with :func:`split_direction`, which also avoids the cancellation of comparing two large inner products.
    Ties go to ``cents[0]``.
    """
    return (np.asarray(x, np.float32) @ split_direction(cents)) > 0
