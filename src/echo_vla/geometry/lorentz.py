r"""Lorentz-model hyperbolic geometry (Sec. 3.1, App. B.2).

The hyperboloid of curvature ``-c`` (``c > 0``) is

    L^n = {x in R^{n+1} : <x, x>_L = -1/c, x_0 > 0},   <x, y>_L = -x_0 y_0 + sum_i x_i y_i   (Eq. 1).

Points are full ``n+1`` vectors with the time coordinate first. Tangent vectors at the origin
``o = (1/sqrt(c), 0, ..., 0)`` are given by their ``n`` space coordinates (the 513 -> 512 of App. C.2);
tangent vectors at any other base point are ``n+1`` vectors.

The formulas themselves, with their float32 safety, are the unchecked functions of
:mod:`echo_vla.geometry.kernels`; the functions here validate their arguments (curvature, dtype, shape,
finiteness), run half precision in float32, and call them. The safety measures:

* distances use ``2/sqrt(c) * asinh(sqrt(c * L) / 2)`` on the squared chord ``L = <x-y, x-y>_L``, whose
  time difference is computed without cancellation, instead of ``acosh(-c <x, y>_L)``: no clamp around 1
  (which float32 cannot represent), finite gradients at ``x == y``, and near points keep their precision;
* ``logmap0`` uses ``asinh`` of the space norm, not ``acosh`` of ``x_0``;
* ``x / sinh(x)``-style factors are evaluated through safe norms whose clamps depend on the dtype;
* every function that returns a point recomputes ``x_0`` from the space part, so outputs lie on the manifold;
* half-precision inputs are computed in float32 with autocast off, and returned in float32.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TypeVar

import torch
from torch import Tensor

from . import kernels as _k
from .kernels import time_from_space

__all__ = [
    "check_curvature",
    "check_points",
    "origin",
    "inner",
    "lorentz_norm",
    "time_from_space",
    "project",
    "project_tangent",
    "sq_chord",
    "dist",
    "dist0",
    "pairwise_dist",
    "similarity",
    "expmap0",
    "logmap0",
    "expmap",
    "logmap",
    "geodesic",
    "transport",
    "half_aperture",
    "exterior_angle",
    "exterior_angle_logmap",
    "entailment_loss",
]

F = TypeVar("F", bound=Callable[..., Tensor])


# --------------------------------------------------------------------------------------------------
# half precision
# --------------------------------------------------------------------------------------------------
def fp32_safe(fn: F) -> F:
    """Run ``fn`` in float32 or float64 with autocast off; half-precision tensor args are upcast."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        args = tuple(_upcast(a) for a in args)
        kwargs = {k: _upcast(v) for k, v in kwargs.items()}
        device = next((a.device.type for a in args if isinstance(a, Tensor)), "cpu")
        if torch.is_autocast_enabled(device):
            with torch.autocast(device_type=device, enabled=False):
                return fn(*args, **kwargs)
        return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _upcast(a):
    if isinstance(a, Tensor) and a.dtype in (torch.float16, torch.bfloat16):
        return a.float()
    return a


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------
def check_curvature(c: float) -> float:
    """Validate the curvature magnitude ``c > 0`` (the manifold has sectional curvature ``-c``)."""
    c = float(c)
    if not math.isfinite(c) or c <= 0:
        raise ValueError(f"curvature c must be a finite number > 0, got {c}")
    return c


def check_points(x: Tensor, name: str = "x", *, min_dim: int = 2) -> Tensor:
    """Validate a tensor of Lorentz points or vectors: floating, last dim >= ``min_dim``, finite."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.dim() == 0 or x.shape[-1] < min_dim:
        raise ValueError(
            f"{name} must have a last dimension of at least {min_dim} (time coordinate first, then space), "
            f"got shape {tuple(x.shape)}"
        )
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf")
    return x


def _check_same_dim(x: Tensor, y: Tensor, xname: str = "x", yname: str = "y") -> None:
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"{xname} and {yname} must have the same last dimension, got {x.shape[-1]} and {y.shape[-1]}"
        )


# --------------------------------------------------------------------------------------------------
# basic operations
# --------------------------------------------------------------------------------------------------
def origin(n: int, *, c: float = 1.0, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """The origin ``o = (1/sqrt(c), 0, ..., 0)`` of ``L^n`` (the apex of the hyperboloid)."""
    c = check_curvature(c)
    o = torch.zeros(n + 1, dtype=dtype, device=device)
    o[0] = 1.0 / math.sqrt(c)
    return o


@fp32_safe
def inner(x: Tensor, y: Tensor, *, keepdim: bool = False) -> Tensor:
    """Minkowski inner product ``<x, y>_L = -x_0 y_0 + sum_i x_i y_i`` (Eq. 1)."""
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    prod = x * y
    out = prod[..., 1:].sum(-1, keepdim=keepdim) - (prod[..., :1] if keepdim else prod[..., 0])
    return out


@fp32_safe
def lorentz_norm(u: Tensor, *, keepdim: bool = False) -> Tensor:
    """``||u||_L = sqrt(max(<u, u>_L, 0))`` of a tangent vector (space-like, so ``<u, u>_L >= 0``)."""
    check_points(u, "u")
    sq = (u[..., 1:] * u[..., 1:]).sum(-1, keepdim=True) - u[..., :1] * u[..., :1]
    out = torch.sqrt(torch.clamp_min(sq, _k.eps(u.dtype)))
    return out if keepdim else out.squeeze(-1)


@fp32_safe
def project(x: Tensor, *, c: float = 1.0) -> Tensor:
    """Project onto ``L^n`` by recomputing the time coordinate from the space part."""
    c = check_curvature(c)
    check_points(x, "x")
    return _k.project(x, c)


@fp32_safe
def project_tangent(x: Tensor, u: Tensor, *, c: float = 1.0) -> Tensor:
    """Project ``u`` onto the tangent space at ``x``: ``u + c <x, u>_L x`` (so that ``<x, u>_L = 0``)."""
    c = check_curvature(c)
    return u + c * inner(x, u, keepdim=True) * x


@fp32_safe
def sq_chord(x: Tensor, y: Tensor, *, c: float = 1.0, keepdim: bool = False) -> Tensor:
    r"""Squared Lorentzian distance ``||x - y||_L^2 = -2/c - 2 <x, y>_L >= 0`` (Law et al., 2019).

    Computed as ``||x_s - y_s||^2 - (x_0 - y_0)^2`` with the time difference free of cancellation;
    the time coordinates are recomputed from the space parts, so slightly-off inputs do not matter.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    out = _k.sq_chord(x, y, c)
    return out if keepdim else out.squeeze(-1)


@fp32_safe
def dist(x: Tensor, y: Tensor, *, c: float = 1.0, keepdim: bool = False) -> Tensor:
    r"""Geodesic distance ``d_L(x, y) = acosh(-c <x, y>_L) / sqrt(c)`` (Sec. 3.1), elementwise.

    Evaluated as ``2/sqrt(c) * asinh(sqrt(c L) / 2)`` with ``L`` the squared chord (:func:`sq_chord`);
    the two are equal because ``acosh(1 + 2 s^2) = 2 asinh(s)``. Zero with a finite (zero) gradient at
    ``x == y``.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    return _k.dist(x, y, c, keepdim=keepdim)


@fp32_safe
def dist0(x: Tensor, *, c: float = 1.0, keepdim: bool = False) -> Tensor:
    """Distance from the origin, ``asinh(sqrt(c) ||x_space||) / sqrt(c)``."""
    c = check_curvature(c)
    check_points(x, "x")
    return _k.dist0(x, c, keepdim=keepdim)


@fp32_safe
def pairwise_dist(x: Tensor, y: Tensor, *, c: float = 1.0) -> Tensor:
    r"""All distances ``d_L(x_i, y_j)``: ``x [..., N, n+1]``, ``y [..., M, n+1]`` -> ``[..., N, M]``.

    One matrix product gives ``-c <x_i, y_j>_L``; the distance is then ``2/sqrt(c) asinh(sqrt(c L)/2)``
    with ``L = -2/c - 2 <x, y>_L``, which keeps gradients finite on the diagonal. For many near-identical
    far points prefer :func:`dist`, which avoids the cancellation of the matrix form.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    if x.dim() < 2 or y.dim() < 2:
        raise ValueError(f"pairwise_dist needs x [..., N, n+1] and y [..., M, n+1], got {tuple(x.shape)}, {tuple(y.shape)}")
    xs, ys = x[..., 1:], y[..., 1:]
    x0, y0 = time_from_space(xs, c=c), time_from_space(ys, c=c)
    ip = xs @ ys.transpose(-1, -2) - x0 @ y0.transpose(-1, -2)
    return _k.dist_from_chord(torch.clamp_min(-2.0 / c - 2.0 * ip, 0.0), c)


def similarity(x: Tensor, y: Tensor, *, c: float = 1.0) -> Tensor:
    """Retrieval similarity ``exp(-d_L(x, y))`` in (0, 1]: 1 for identical points."""
    return torch.exp(-dist(x, y, c=c))


# --------------------------------------------------------------------------------------------------
# exponential and logarithmic maps
# --------------------------------------------------------------------------------------------------
@fp32_safe
def expmap0(v: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Exponential map at the origin (App. A.1, the encoder's last operation).

    ``v [..., n]`` (space coordinates of a tangent vector at the origin) ->
    ``(cosh(sqrt(c)|v|)/sqrt(c), sinh(sqrt(c)|v|) v / (sqrt(c)|v|))``. ``sqrt(c)|v|`` is capped at 40 in
    float32 (300 in float64) so that the time coordinate cannot overflow.
    """
    c = check_curvature(c)
    check_points(v, "v", min_dim=1)
    return _k.expmap0(v, c)


@fp32_safe
def logmap0(x: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Logarithmic map at the origin (App. A.1, the decoder's first operation; App. C.2's 513 -> 512).

    ``x [..., n+1]`` -> ``asinh(sqrt(c)|x_s|) x_s / (sqrt(c)|x_s|)`` in ``R^n``: written with ``asinh`` of
    the space norm rather than ``acosh`` of ``x_0``, which loses precision and has an infinite gradient near
    the origin.
    """
    c = check_curvature(c)
    check_points(x, "x")
    return _k.logmap0(x, c)


@fp32_safe
def expmap(x: Tensor, u: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Exponential map at ``x``: ``cosh(sqrt(c)|u|_L) x + sinh(sqrt(c)|u|_L) u / (sqrt(c)|u|_L)``.

    ``u [..., n+1]`` is first projected onto the tangent space at ``x``; the result is projected onto L^n.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(u, "u")
    _check_same_dim(x, u, "x", "u")
    x = project(x, c=c)
    u = project_tangent(x, u, c=c)
    sc = math.sqrt(c)
    n = lorentz_norm(u, keepdim=True)
    nc = torch.clamp_max(sc * n, _k.max_tangent_norm(u.dtype))
    y = torch.cosh(nc) * x + (torch.sinh(nc) / (sc * n)) * u
    return project(y, c=c)


@fp32_safe
def logmap(x: Tensor, y: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Logarithmic map at ``x``: ``Log_x(y) = d_L(x, y) (y + c<x,y>_L x) / ||y + c<x,y>_L x||_L``.

    Uses ``||y + c<x,y>_L x||_L = sinh(sqrt(c) d) / sqrt(c)``, so the factor is
    ``sqrt(c) d / sinh(sqrt(c) d)``, which tends to 1 as ``y -> x``; the result is re-projected onto the
    tangent space at ``x``.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    x, y = project(x, c=c), project(y, c=c)
    d = dist(x, y, c=c, keepdim=True)
    u = y + c * inner(x, y, keepdim=True) * x
    t = math.sqrt(c) * d
    factor = torch.where(t > 1e-4, t / torch.sinh(torch.clamp_min(t, 1e-4)), 1.0 - t * t / 6.0)
    return project_tangent(x, factor * u, c=c)


@fp32_safe
def geodesic(x: Tensor, y: Tensor, rho: Tensor | float, *, c: float = 1.0) -> Tensor:
    r"""Point at fraction ``rho`` along the geodesic from ``x`` to ``y``: ``Exp_x(rho Log_x(y))`` (Eq. 6).

    For rho in [0, 1], the closed form of :func:`echo_vla.geometry.kernels.geodesic` (the hyperbolic slerp),
    which keeps float32 precision far from the origin where ``expmap(x, logmap(x, y))`` cancels; outside
    [0, 1] the exp/log composition.
    ``rho`` broadcasts against the leading dimensions (a float or a tensor of shape ``[...]``); ``rho = 0``
    gives ``x``, ``rho = 1`` gives ``y``, and ``d(x, geodesic(x, y, rho)) = rho d(x, y)`` for rho in [0, 1].
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    _check_same_dim(x, y)
    rho_t = torch.as_tensor(rho, dtype=x.dtype, device=x.device)
    if not bool(torch.isfinite(rho_t).all()):
        raise ValueError("rho contains NaN or Inf")
    if bool(((rho_t < 0) | (rho_t > 1)).any()):
        return expmap(x, (rho_t.unsqueeze(-1) if rho_t.dim() else rho_t) * logmap(x, y, c=c), c=c)
    return _k.geodesic(x, y, rho_t, c)


@fp32_safe
def transport(x: Tensor, y: Tensor, v: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Parallel transport of ``v`` from ``T_x`` to ``T_y`` along the geodesic:

    ``PT(v) = v + <y, v>_L / (1/c - <x, y>_L) (x + y)``.
    """
    c = check_curvature(c)
    check_points(x, "x")
    check_points(y, "y")
    check_points(v, "v")
    _check_same_dim(x, y)
    _check_same_dim(x, v, "x", "v")
    x, y = project(x, c=c), project(y, c=c)
    v = project_tangent(x, v, c=c)
    # 1/c - <x, y>_L = 2/c + L/2, with L the cancellation-free squared chord.
    denom = 2.0 / c + 0.5 * sq_chord(x, y, c=c, keepdim=True)
    return v + (inner(y, v, keepdim=True) / denom) * (x + y)


# --------------------------------------------------------------------------------------------------
# entailment cones (App. B.2, Eq. 3)
# --------------------------------------------------------------------------------------------------
@fp32_safe
def half_aperture(x: Tensor, K: float = 0.1, *, c: float = 1.0) -> Tensor:
    r"""Cone half-aperture ``omega(x) = asin(2K / (sqrt(c) ||x_space||))`` (App. B.2).

    Clamped near the apex: where the ratio reaches 1 (points within ``2K/sqrt(c)`` of the origin's axis) the
    cone is a half-space, ``omega = pi/2`` (minus a margin that keeps the gradient of asin finite).
    """
    c = check_curvature(c)
    check_points(x, "x")
    if not K > 0:
        raise ValueError(f"cone constant K must be > 0, got {K}")
    r = _k.safe_norm(x[..., 1:], keepdim=False)
    ratio = 2.0 * K / (math.sqrt(c) * r)
    return torch.asin(torch.clamp(ratio, max=1.0 - _k.angle_eps(x.dtype)))


@fp32_safe
def exterior_angle(apex: Tensor, x: Tensor, *, c: float = 1.0) -> Tensor:
    r"""Exterior angle ``phi(apex, x)`` at ``apex`` of the triangle (origin, apex, x) (App. B.2, docs/architecture.md).

    0 when ``x`` lies straight on from ``apex``, away from the origin; pi when it lies toward the origin.
    Closed form (MERU's "oxy angle")::

        cos(phi) = (x_0 + c<apex, x>_L apex_0) / (||apex_s|| sqrt((c<apex, x>_L)^2 - 1))

    evaluated with ``c<apex, x>_L = -(1 + cL/2)`` and ``x_0 - apex_0`` free of cancellation, so that near
    points keep their precision; the argument of acos is kept inside (-1, 1) so the gradient stays finite.
    """
    c = check_curvature(c)
    check_points(apex, "apex")
    check_points(x, "x")
    _check_same_dim(apex, x, "apex", "x")
    eps = _k.eps(apex.dtype)
    L = sq_chord(apex, x, c=c, keepdim=True)
    zm1 = 0.5 * c * L  # z - 1, with z = -c <apex, x>_L >= 1
    apex0 = time_from_space(apex[..., 1:], c=c)
    # x_0 - z apex_0 = (x_0 - apex_0) - (z - 1) apex_0
    numer = -_k.time_diff(apex, x, c) - zm1 * apex0
    # sqrt(z^2 - 1) = sqrt(z - 1) sqrt(z + 1): the product form would overflow float32 beyond d ~ 44
    sinh_term = torch.sqrt(torch.clamp_min(zm1, eps)) * torch.sqrt(zm1 + 2.0)
    denom = _k.safe_norm(apex[..., 1:]) * sinh_term
    cos_phi = numer / denom
    a = _k.angle_eps(apex.dtype)
    return torch.acos(torch.clamp(cos_phi, -1.0 + a, 1.0 - a)).squeeze(-1)


@fp32_safe
def exterior_angle_logmap(apex: Tensor, x: Tensor, *, c: float = 1.0) -> Tensor:
    r"""``phi`` through log maps, App. B.2's formula: with ``u = Log_apex(x)``, ``a = Log_apex(origin)``,

    ``arccos(<u, a>_L / (||u||_L ||a||_L))`` is the *interior* angle at the apex; the exterior angle is pi
    minus it. Slower than :func:`exterior_angle`; kept as the reference the closed form is tested against.
    """
    c = check_curvature(c)
    o = origin(apex.shape[-1] - 1, c=c, dtype=apex.dtype, device=apex.device).expand_as(apex)
    u = logmap(apex, x, c=c)
    a = logmap(apex, o, c=c)
    cos_int = inner(u, a) / (lorentz_norm(u) * lorentz_norm(a))
    e = _k.angle_eps(apex.dtype)
    return math.pi - torch.acos(torch.clamp(cos_int, -1.0 + e, 1.0 - e))


def entailment_loss(parent: Tensor, child: Tensor, K: float = 0.1, *, c: float = 1.0) -> Tensor:
    r"""``L_entail = mean over pairs of max(0, phi(z_p, z_c) - omega(z_p))`` (Eq. 3)."""
    phi = exterior_angle(parent, child, c=c)
    omega = half_aperture(parent, K=K, c=c)
    return torch.relu(phi - omega).mean()
