"""Unchecked mirrors of the ``echo_vla.geometry`` maps and a hand-written cross-attention for the per-step
hot path of :class:`~echo_vla.fusion.EchoMemory` (inference only, no autograd).

``echo_vla.geometry`` validates every argument (``isfinite`` over the whole tensor, dtype and shape checks,
an autocast guard) on every call; one control step calls it a dozen times on tensors the pathway produced
itself, and those checks cost more than the arithmetic. The functions here run the same formulas (same
float32 safety: asinh-based distances and logmap0, dtype-dependent clamps, time coordinates recomputed from
the space part) without the checks. ``tests/test_fusion_fast.py`` asserts that each agrees with its
``geometry`` counterpart and that :func:`attend` agrees with ``nn.MultiheadAttention``. Inputs must be
float32/float64 points the pathway made (encoder outputs, stored memories); nothing here is public API.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn


def _eps(dtype: torch.dtype) -> float:
    return 1e-12 if dtype == torch.float32 else 1e-30


def _max_tangent_norm(dtype: torch.dtype) -> float:
    return 40.0 if dtype == torch.float32 else 300.0


def _safe_norm(x: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp_min((x * x).sum(-1, keepdim=True), _eps(x.dtype)))


def _time(xs: Tensor, c: float) -> Tensor:
    """``x_0 = sqrt(1/c + |x_s|^2)`` (``[..., 1]``), as ``geometry.time_from_space``."""
    return torch.sqrt(1.0 / c + (xs * xs).sum(-1, keepdim=True))


def _inner(x: Tensor, y: Tensor) -> Tensor:
    """``<x, y>_L`` (Eq. 1), ``[..., 1]``."""
    p = x * y
    return p[..., 1:].sum(-1, keepdim=True) - p[..., :1]


def _project(x: Tensor, c: float) -> Tensor:
    xs = x[..., 1:]
    return torch.cat([_time(xs, c), xs], dim=-1)


def logmap0(x: Tensor, c: float) -> Tensor:
    """App. A.1 / C.2: ``asinh(sqrt(c)|x_s|) x_s / (sqrt(c)|x_s|)`` (``geometry.logmap0``)."""
    sc = math.sqrt(c)
    xs = x[..., 1:]
    r = _safe_norm(xs)
    return (torch.asinh(sc * r) / (sc * r)) * xs


def expmap0(v: Tensor, c: float) -> Tensor:
    """App. A.1: ``(cosh(sqrt(c)|v|)/sqrt(c), sinh(sqrt(c)|v|) v / (sqrt(c)|v|))`` (``geometry.expmap0``)."""
    sc = math.sqrt(c)
    r = _safe_norm(v)
    rc = torch.clamp_max(sc * r, _max_tangent_norm(v.dtype))
    xs = (torch.sinh(rc) / (sc * r)) * v
    return torch.cat([_time(xs, c), xs], dim=-1)


def dist(x: Tensor, y: Tensor, c: float) -> Tensor:
    """Sec. 3.1: ``d_L = 2/sqrt(c) asinh(sqrt(c L)/2)`` on the cancellation-free squared chord ``L``
    (``geometry.dist``), ``[...]``; ``x`` and ``y`` broadcast."""
    xs, ys = x[..., 1:], y[..., 1:]
    ds = xs - ys
    dt = (ds * (xs + ys)).sum(-1, keepdim=True) / (_time(xs, c) + _time(ys, c))
    cl = c * torch.clamp_min((ds * ds).sum(-1, keepdim=True) - dt * dt, 0.0)
    eps = _eps(cl.dtype)
    out = (2.0 / math.sqrt(c)) * torch.asinh(torch.sqrt(torch.clamp_min(cl, eps)) / 2.0)
    return torch.where(cl > eps, out, torch.zeros_like(out)).squeeze(-1)


def similarity(x: Tensor, y: Tensor, c: float) -> Tensor:
    """Retrieval similarity ``exp(-d_L(x, y))`` (``geometry.similarity``)."""
    return torch.exp(-dist(x, y, c))


def geodesic(x: Tensor, y: Tensor, rho: Tensor, c: float, d: Tensor | None = None) -> Tensor:
    r"""Eq. (6): ``Exp_x(rho Log_x(y))`` for ``x, y [..., n+1]`` and ``rho [...]`` (``geometry.geodesic``).

    On the hyperboloid the geodesic has the closed form
    ``(sinh((1 - rho) D) x + sinh(rho D) y) / sinh(D)`` with ``D = sqrt(c) d_L(x, y)`` (the hyperbolic
    analogue of slerp; ``geometry.geodesic`` gets the same point through Log_x and Exp_x), which takes a
    handful of operations instead of two maps; ``d`` may be passed when the caller already has
    ``d_L(x, y)``. Below ``D = 1e-4`` the weights are their limits ``1 - rho`` and ``rho``. The time
    coordinate is recomputed from the space part, so the result lies on the manifold.
    """
    if d is None:
        d = dist(x, y, c)
    D = torch.clamp_min(math.sqrt(c) * d, 1e-4).unsqueeze(-1)
    r = rho.unsqueeze(-1)
    # sinh(a D) / sinh(D) = exp((a - 1) D) expm1(-2 a D) / expm1(-2 D): no overflow for any D
    den = torch.expm1(-2.0 * D)
    wx = torch.exp(-r * D) * torch.expm1(-2.0 * (1.0 - r) * D) / den
    wy = torch.exp((r - 1.0) * D) * torch.expm1(-2.0 * r * D) / den
    near = (math.sqrt(c) * d).unsqueeze(-1) < 1e-4
    wx, wy = torch.where(near, 1.0 - r, wx), torch.where(near, r, wy)
    return _project(wx * x + wy * y, c)


def attend(attn: nn.MultiheadAttention, query: Tensor, memory: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor]:
    """App. C.2 cross-attention with ``attn``'s parameters: ``(out [B, n], head-averaged weights [B, S])``.

    The same function as ``attn(query[:, None], memory, memory, key_padding_mask=~valid)``, reassociated for
    one query over few slots: instead of projecting every slot to keys and values (2 S matrix-vector
    products), the query is pulled back through W_k (``score_hs = (W_k,h^T q_h) . m_s``) and the values are
    mixed before W_v (``sum_s a_hs W_v,h m_s = W_v,h (sum_s a_hs m_s)``, the weights summing to 1), so each
    projection is applied once. ``q_h . b_k,h`` is the same for every slot of a head and cancels in the
    softmax. Requires the packed in-projection with biases (``nn.MultiheadAttention``'s default layout).
    """
    B, S, n = memory.shape
    H = attn.num_heads
    d = n // H
    w, b = attn.in_proj_weight, attn.in_proj_bias
    qh = torch.nn.functional.linear(query, w[:n], b[:n]) * (d**-0.5)  # [B, n], heads contiguous
    # per head: W_k,h^T q_h, batched over heads: [H, B, d] @ [H, d, n] -> [H, B, n]
    qk = torch.bmm(qh.view(B, H, d).transpose(0, 1), w[n : 2 * n].view(H, d, n))
    scores = torch.bmm(qk.transpose(0, 1), memory.transpose(1, 2))  # [B, H, S]
    if valid is not None:
        scores = scores.masked_fill(~valid.unsqueeze(1), float("-inf"))
    a = torch.softmax(scores, dim=-1)
    mixed = torch.bmm(a, memory)  # [B, H, n]
    # per head: W_v,h (sum_s a_hs m_s): [H, B, n] @ [H, n, d] -> [H, B, d]
    vals = torch.bmm(mixed.transpose(0, 1), w[2 * n :].view(H, d, n).transpose(1, 2))
    out = torch.nn.functional.linear(vals.transpose(0, 1).reshape(B, n) + b[2 * n :], attn.out_proj.weight,
                                     attn.out_proj.bias)
    return out, a.mean(dim=1)


# ----------------------------------------------------------------------------------------------------
# numpy mirrors for one query without autograd (EchoMemory's inference path)
#
# A torch call costs a few microseconds of dispatch however small its tensor; the step's Lorentz math is a
# few dozen operations on 513-d vectors, where numpy costs about a microsecond each. The functions below are
# the formulas above on float32 numpy arrays (rows ``[..., n+1]``), with the same float32 safety.
# ----------------------------------------------------------------------------------------------------
_F32_EPS = np.float32(1e-12)


def _np_norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.einsum("...i,...i->...", x, x)[..., None], _F32_EPS))


def _np_time(xs: np.ndarray, c: float) -> np.ndarray:
    """``x_0 = sqrt(1/c + |x_s|^2)`` (``[..., 1]``)."""
    return np.sqrt(np.float32(1.0 / c) + np.einsum("...i,...i->...", xs, xs)[..., None])


def np_logmap0(x: np.ndarray, c: float) -> np.ndarray:
    """:func:`logmap0` on numpy rows (App. A.1 / C.2)."""
    sc = np.float32(math.sqrt(c))
    xs = x[..., 1:]
    r = sc * _np_norm(xs)
    return (np.arcsinh(r) / r) * xs


def np_expmap0(v: np.ndarray, c: float) -> np.ndarray:
    """:func:`expmap0` on numpy rows (App. A.1)."""
    sc = np.float32(math.sqrt(c))
    r = sc * _np_norm(v)
    xs = (np.sinh(np.minimum(r, np.float32(40.0))) / r) * v
    return np.concatenate([_np_time(xs, c), xs], axis=-1)


def np_dist(x: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """:func:`dist` on numpy rows (Sec. 3.1, cancellation-free squared chord), ``[...]``."""
    xs, ys = x[..., 1:], y[..., 1:]
    ds = xs - ys
    dt = np.einsum("...i,...i->...", ds, xs + ys) / (_np_time(xs, c) + _np_time(ys, c))[..., 0]
    cl = np.float32(c) * np.maximum(np.einsum("...i,...i->...", ds, ds) - dt * dt, np.float32(0.0))
    out = np.float32(2.0 / math.sqrt(c)) * np.arcsinh(np.sqrt(np.maximum(cl, _F32_EPS)) / np.float32(2.0))
    return np.where(cl > _F32_EPS, out, np.float32(0.0)).astype(np.float32, copy=False)


def np_geodesic(x: np.ndarray, y: np.ndarray, rho: float, c: float, d: float) -> np.ndarray:
    """:func:`geodesic` (Eq. 6, closed form) for one pair of points, given ``d = d_L(x, y)``."""
    f = np.float32
    Dn = f(math.sqrt(c)) * f(d)
    if Dn < 1e-4:  # the weights' limits
        wx, wy = f(1.0) - f(rho), f(rho)
    else:
        D, r = Dn, f(rho)
        den = np.expm1(f(-2.0) * D)
        wx = np.exp(-r * D) * np.expm1(f(-2.0) * (f(1.0) - r) * D) / den
        wy = np.exp((r - f(1.0)) * D) * np.expm1(f(-2.0) * r * D) / den
    p = wx * x + wy * y
    xs = p[1:]
    return np.concatenate([_np_time(xs, c), xs])


def np_softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def np_attend(w_in: Tensor, b_in: Tensor, w_out: Tensor, b_out: Tensor, heads: int, query: np.ndarray,
              memory: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`attend` for one query ``[n]`` over ``memory [S, n]`` (``valid [S]`` bool) with the packed
    in-projection ``w_in [3n, n]``, ``b_in [3n]`` and the out-projection: ``(out [n], head-averaged weights
    [S])``, the same reassociation (W_k pulled back onto the query, slots mixed before W_v).

    The products with the weight matrices run in torch (its thread pool; see ``hae.model.mlp_np``), the
    ``[H, S]`` scores and the softmax in numpy.
    """
    S, n = memory.shape
    H = heads
    d = n // H
    qh = torch.addmv(b_in[:n], w_in[:n], torch.from_numpy(query)) * (d**-0.5)  # [n], heads contiguous
    qk = torch.bmm(qh.view(H, 1, d), w_in[n : 2 * n].view(H, d, n)).view(H, n).numpy()
    scores = qk @ memory.T  # [H, S]
    if not valid.all():
        scores = np.where(valid[None], scores, np.float32(-np.inf))
    a = np_softmax(scores)
    mixed = torch.from_numpy(a @ memory)  # [H, n]
    vals = torch.bmm(w_in[2 * n :].view(H, d, n), mixed.view(H, n, 1)).view(n)
    out = torch.addmv(b_out, w_out, vals + b_in[2 * n :])
    return out.numpy(), a.mean(axis=0)
