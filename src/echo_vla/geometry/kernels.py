r"""The Lorentz formulas once, unchecked, in each backend that runs them (Sec. 3.1, App. A.1, Eq. 6).

Every distance, map and geodesic of the package is computed here; the checked public functions of
:mod:`echo_vla.geometry.lorentz` validate their arguments and call these, the fusion's per-step path and the
memory's numpy and numba search call them directly on points the pipeline made itself. Variants of one
formula sit side by side: torch (any float dtype, autograd-safe) and numpy (``np_``, the batch-size-1 control
loop, where a torch call's dispatch costs more than the arithmetic); the memory package compiles
:func:`np_dist_from_norms` with numba into its beam search.

Float32 safety lives inside each function:

* distances are ``2/sqrt(c) asinh(sqrt(c L)/2)`` on the squared chord ``L = <x-y, x-y>_L`` whose time
  difference is computed without cancellation, not ``acosh(-c <x, y>_L)`` (no clamp around 1, which float32
  cannot represent, and a finite gradient at ``x == y``);
* ``logmap0`` uses ``asinh`` of the space norm, not ``acosh`` of ``x_0``;
* norms are clamped by a dtype-dependent epsilon, ``sinh``/``cosh`` arguments are capped so their squares
  cannot overflow;
* every function that returns a point recomputes ``x_0`` from the space part, so outputs lie on L^n.

Nothing here validates its inputs: callers pass finite float32/float64 points (time coordinate first).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "eps",
    "angle_eps",
    "max_tangent_norm",
    "safe_norm",
    "time_from_space",
    "project",
    "time_diff",
    "sq_chord",
    "dist_from_chord",
    "dist",
    "dist0",
    "logmap0",
    "expmap0",
    "geodesic",
    "np_logmap0",
    "np_expmap0",
    "np_dist",
    "np_dist_from_norms",
    "np_dist_from_inner",
    "np_geodesic",
]


# --------------------------------------------------------------------------------------------------
# dtype-dependent clamps
# --------------------------------------------------------------------------------------------------
def eps(dtype: torch.dtype | np.dtype) -> float:
    """Smallest squared quantity treated as non-zero (clamps that are meaningful in this dtype)."""
    return 1e-12 if dtype in (torch.float32, np.float32) else 1e-30


def angle_eps(dtype: torch.dtype) -> float:
    """Margin that keeps acos/asin arguments away from +-1, where their gradients are infinite."""
    return 1e-6 if dtype == torch.float32 else 1e-12


def max_tangent_norm(dtype: torch.dtype) -> float:
    """Largest ``sqrt(c)|v|`` fed to sinh/cosh before the square of the result overflows."""
    return 40.0 if dtype == torch.float32 else 300.0


# --------------------------------------------------------------------------------------------------
# torch
# --------------------------------------------------------------------------------------------------
def safe_norm(x: Tensor, dim: int = -1, keepdim: bool = True) -> Tensor:
    """Euclidean norm with a finite gradient at zero (the clamp zeroes it there)."""
    sq = (x * x).sum(dim=dim, keepdim=keepdim)
    return torch.sqrt(torch.clamp_min(sq, eps(x.dtype)))


def time_from_space(x_space: Tensor, *, c: float = 1.0) -> Tensor:
    """``x_0 = sqrt(1/c + ||x_space||^2)``, shape ``[..., 1]``: the time coordinate that puts a point on L^n."""
    return torch.sqrt(1.0 / c + (x_space * x_space).sum(-1, keepdim=True))


def project(x: Tensor, c: float) -> Tensor:
    """``x`` with its time coordinate recomputed from the space part (onto L^n)."""
    xs = x[..., 1:]
    return torch.cat([time_from_space(xs, c=c), xs], dim=-1)


def time_diff(x: Tensor, y: Tensor, c: float) -> Tensor:
    """``x_0 - y_0`` without cancellation: ``(x_s - y_s).(x_s + y_s) / (x_0 + y_0)``, ``[..., 1]``."""
    xs, ys = x[..., 1:], y[..., 1:]
    return ((xs - ys) * (xs + ys)).sum(-1, keepdim=True) / (time_from_space(xs, c=c) + time_from_space(ys, c=c))


def sq_chord(x: Tensor, y: Tensor, c: float) -> Tensor:
    r"""Squared Lorentzian distance ``||x - y||_L^2 = -2/c - 2 <x, y>_L >= 0`` (Law et al., 2019), ``[..., 1]``.

    ``||x_s - y_s||^2 - (x_0 - y_0)^2`` with the time difference of :func:`time_diff`; ``x``, ``y`` broadcast.
    """
    ds = x[..., 1:] - y[..., 1:]
    dt = time_diff(x, y, c)
    return torch.clamp_min((ds * ds).sum(-1, keepdim=True) - dt * dt, 0.0)


def dist_from_chord(L: Tensor, c: float) -> Tensor:
    r"""Sec. 3.1: ``d_L = acosh(-c <x, y>_L) / sqrt(c) = 2/sqrt(c) asinh(sqrt(c L) / 2)`` from the squared
    chord ``L`` (``acosh(1 + 2 s^2) = 2 asinh(s)``); exactly 0, with a zero gradient, where ``c L`` is below
    the dtype's epsilon."""
    cl = c * L
    e = eps(L.dtype)
    out = (2.0 / math.sqrt(c)) * torch.asinh(torch.sqrt(torch.clamp_min(cl, e)) / 2.0)
    return torch.where(cl > e, out, torch.zeros_like(out))


def dist(x: Tensor, y: Tensor, c: float, keepdim: bool = False) -> Tensor:
    """Geodesic distance ``d_L(x, y)`` (Sec. 3.1) through the squared chord; ``x``, ``y`` broadcast."""
    out = dist_from_chord(sq_chord(x, y, c), c)
    return out if keepdim else out.squeeze(-1)


def dist0(x: Tensor, c: float, keepdim: bool = False) -> Tensor:
    """Distance from the origin, ``d_L(o, x) = asinh(sqrt(c) ||x_space||) / sqrt(c)``."""
    r = safe_norm(x[..., 1:], keepdim=keepdim)
    return torch.asinh(math.sqrt(c) * r) / math.sqrt(c)


def logmap0(x: Tensor, c: float) -> Tensor:
    r"""Logarithmic map at the origin (App. A.1, App. C.2's 513 -> 512): ``x [..., n+1]`` ->
    ``asinh(sqrt(c)|x_s|) x_s / (sqrt(c)|x_s|)`` in ``R^n``, written with ``asinh`` of the space norm rather
    than ``acosh`` of ``x_0``, which loses precision and has an infinite gradient near the origin."""
    sc = math.sqrt(c)
    xs = x[..., 1:]
    r = safe_norm(xs)
    return (torch.asinh(sc * r) / (sc * r)) * xs


def expmap0(v: Tensor, c: float) -> Tensor:
    r"""Exponential map at the origin (App. A.1): ``v [..., n]`` ->
    ``(cosh(sqrt(c)|v|)/sqrt(c), sinh(sqrt(c)|v|) v / (sqrt(c)|v|))``, with ``sqrt(c)|v|`` capped at
    :func:`max_tangent_norm` so the time coordinate cannot overflow."""
    sc = math.sqrt(c)
    r = safe_norm(v)
    rc = torch.clamp_max(sc * r, max_tangent_norm(v.dtype))
    xs = (torch.sinh(rc) / (sc * r)) * v
    return torch.cat([time_from_space(xs, c=c), xs], dim=-1)


def geodesic(x: Tensor, y: Tensor, rho: Tensor, c: float, d: Tensor | None = None) -> Tensor:
    r"""Eq. (6): ``Exp_x(rho Log_x(y))`` for ``x, y [..., n+1]`` and ``rho`` in [0, 1] (``[...]`` or 0-d).

    The closed form ``(sinh((1 - rho) D) x + sinh(rho D) y) / sinh(D)`` with ``D = sqrt(c) d_L(x, y)`` (the
    hyperbolic slerp): it equals the exp/log composition but adds two points with non-negative weights, so it
    keeps float32 precision far from the origin where ``Exp_x(rho Log_x(y))`` cancels. ``d`` (``[...]``) may be
    passed when the caller already has ``d_L(x, y)``. ``sinh(a D) / sinh(D)`` is evaluated as
    ``exp((a - 1) D) expm1(-2 a D) / expm1(-2 D)``, which cannot overflow; below ``D = 1e-4`` the weights are
    their limits ``1 - rho`` and ``rho``. The time coordinate is recomputed from the space part.
    """
    if d is None:
        d = dist(x, y, c)
    D = torch.clamp_min(math.sqrt(c) * d, 1e-4).unsqueeze(-1)
    r = rho.unsqueeze(-1)
    den = torch.expm1(-2.0 * D)
    wx = torch.exp(-r * D) * torch.expm1(-2.0 * (1.0 - r) * D) / den
    wy = torch.exp((r - 1.0) * D) * torch.expm1(-2.0 * r * D) / den
    near = (math.sqrt(c) * d).unsqueeze(-1) < 1e-4
    wx, wy = torch.where(near, 1.0 - r, wx), torch.where(near, r, wy)
    return project(wx * x + wy * y, c)


# --------------------------------------------------------------------------------------------------
# numpy (float32 rows of the one-query control step; float64 rows of the memory's scoring)
# --------------------------------------------------------------------------------------------------
_F32_EPS = np.float32(1e-12)


def _np_norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.einsum("...i,...i->...", x, x)[..., None], _F32_EPS))


def _np_time(xs: np.ndarray, c: float) -> np.ndarray:
    """``x_0 = sqrt(1/c + |x_s|^2)`` (``[..., 1]``)."""
    return np.sqrt(np.float32(1.0 / c) + np.einsum("...i,...i->...", xs, xs)[..., None])


def np_logmap0(x: np.ndarray, c: float) -> np.ndarray:
    """:func:`logmap0` on float32 rows ``[..., n+1]`` (App. A.1 / C.2)."""
    sc = np.float32(math.sqrt(c))
    xs = x[..., 1:]
    r = sc * _np_norm(xs)
    return (np.arcsinh(r) / r) * xs


def np_expmap0(v: np.ndarray, c: float) -> np.ndarray:
    """:func:`expmap0` on float32 rows ``[..., n]`` (App. A.1)."""
    sc = np.float32(math.sqrt(c))
    r = sc * _np_norm(v)
    xs = (np.sinh(np.minimum(r, np.float32(40.0))) / r) * v
    return np.concatenate([_np_time(xs, c), xs], axis=-1)


def np_dist(x: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """:func:`dist` on float32 rows (Sec. 3.1, cancellation-free squared chord), ``[...]``; rows broadcast."""
    xs, ys = x[..., 1:], y[..., 1:]
    ds = xs - ys
    dt = np.einsum("...i,...i->...", ds, xs + ys) / (_np_time(xs, c) + _np_time(ys, c))[..., 0]
    cl = np.float32(c) * np.maximum(np.einsum("...i,...i->...", ds, ds) - dt * dt, np.float32(0.0))
    out = np.float32(2.0 / math.sqrt(c)) * np.arcsinh(np.sqrt(np.maximum(cl, _F32_EPS)) / np.float32(2.0))
    return np.where(cl > _F32_EPS, out, np.float32(0.0)).astype(np.float32, copy=False)


def np_dist_from_norms(sx: np.ndarray, sy: np.ndarray | float, dot: np.ndarray, c: float) -> np.ndarray:
    r"""``d_L(x, y)`` in float64 from ``sx = |x_s|^2``, ``sy = |y_s|^2`` and ``dot = x_s . y_s`` (Sec. 3.1), for
    arrays or scalars (numba compiles it for scalars: keep it to numpy ufuncs and arithmetic).

    ``L = sx + sy - 2 dot - (x_0 - y_0)^2`` with ``x_0 - y_0 = (sx - sy) / (x_0 + y_0)``, then
    ``2/sqrt(c) asinh(sqrt(c L)/2)``: the squared chord from dot products, so that one matrix-vector product
    scores the k hits of a search (cancellation-safe to ~1e-14 in float64).
    """
    x0 = np.sqrt(1.0 / c + sx)
    y0 = np.sqrt(1.0 / c + sy)
    dt = (sx - sy) / (x0 + y0)
    L = np.maximum(sx + sy - 2.0 * dot - dt * dt, 0.0)
    return (2.0 / np.sqrt(c)) * np.arcsinh(np.sqrt(c * L) / 2.0)


def np_dist_from_inner(ip: np.ndarray, c: float = 1.0) -> np.ndarray:
    """``d_L = acosh(-c <x, y>_L) / sqrt(c)`` (Sec. 3.1) from the inner product, in float64.

    Loses precision for near-identical points (``-c <x, y>_L`` near 1); rankings and k-means++ seeding use
    it, reported scores use :func:`np_dist_from_norms`.
    """
    zz = np.maximum(-c * np.asarray(ip, dtype=np.float64), 1.0)
    return np.arccosh(zz) / np.sqrt(c)


def np_geodesic(x: np.ndarray, y: np.ndarray, rho: float, c: float, d: float) -> np.ndarray:
    """:func:`geodesic` (Eq. 6, closed form) for one pair of float32 points, given ``d = d_L(x, y)``."""
    f = np.float32
    Dn = f(math.sqrt(c)) * f(d)
    if Dn < 1e-4:  # the weights' limits
        wx, wy = f(1.0) - f(rho), f(rho)
    else:
        D, r = Dn, f(rho)
        den = np.expm1(f(-2.0) * D)
        wx = np.exp(-r * D) * np.expm1(f(-2.0) * (f(1.0) - r) * D) / den
        wy = np.exp((r - f(1.0)) * D) * np.expm1(f(-2.0) * r * D) / den
    xs = (wx * x + wy * y)[1:]
    return np.concatenate([_np_time(xs, c), xs])
