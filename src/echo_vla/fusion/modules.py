"""The fusion pathway (Sec. 3.3 "Memory alignment", Sec. 3.4, App. C.2, App. D.2).

retrieved memories --logmap0--> K_ret + 1 tangent slots --cross-attention(query = logmap0 z_t)--> z_mem;
short-term buffer --mean in the tangent space at the origin--> z_short (Eq. 7);
gate beta = sigmoid(MLP([z_short, z_mem])), z_ctx = beta z_short + (1 - beta) z_mem (Eq. 8);
v_prior = D(z_ctx); residual = proj(alpha_t (v_prior - h_last)), alpha_t = alpha_0 s_t (Eq. 9).

z_short, z_mem and z_ctx live in the tangent space at the origin (n = 512 coordinates), where means and
convex combinations are well defined (see docs/architecture.md).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import nn

from echo_vla import geometry
from echo_vla.geometry import kernels


# ------------------------------------------------------------------------------------ pure functions
def tangent_mean(z: torch.Tensor, *, c: float = 1.0, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (7): ``z_short = mean_{h in B} log0(E(h))`` over the buffer axis.

    ``z [B, T, n+1]`` Lorentz points -> ``[B, n]`` tangent mean at the origin. ``mask [B, T]`` (True = use)
    drops padded buffer slots; a row with no valid slot gets the origin (zero tangent vector).
    """
    v = geometry.logmap0(z.float(), c=c)
    if mask is None:
        return v.mean(dim=-2)
    w = mask.to(v.dtype).unsqueeze(-1)
    return (v * w).sum(dim=-2) / w.sum(dim=-2).clamp_min(1.0)


def gate_mix(beta: torch.Tensor, z_short: torch.Tensor, z_mem: torch.Tensor) -> torch.Tensor:
    """Eq. (8): ``z_ctx = beta z_short + (1 - beta) z_mem``; ``beta [B, 1]`` in [0, 1]."""
    return beta * z_short + (1.0 - beta) * z_mem


def injection_strength(s_t: torch.Tensor, alpha_0: float) -> torch.Tensor:
    """App. D.2: ``alpha_t = alpha_0 s_t`` with ``s_t`` clamped to [0, 1], so ``alpha_t in [0, alpha_0]``."""
    return float(alpha_0) * s_t.float().clamp(0.0, 1.0)


def match_similarity(score: torch.Tensor, tau: float) -> torch.Tensor:
    """s_t of App. D.2 measured on the retrieval's match, with a temperature: ``exp(-d_L(q, m) / tau)``.

    ``score`` is a Lorentz retriever's score of its best hit, ``exp(-d_L(q, m))`` (cone tree, live tree,
    exact kNN), where ``q`` is the vector that asked and ``m`` the memory it matched: so
    ``score ** (1 / tau)``. ``tau = 1`` is the paper's similarity; a small ``tau`` keeps s_t near 1 only for a
    near-identical match (``EchoConfig.match_tau``). Scores <= 0 (no hit) give 0; float32 safety: the log is
    taken of the score clamped to [1e-30, 1], so ``d`` stays finite and non-negative.
    """
    s = score.float()
    d = -torch.log(s.clamp(1e-30, 1.0))
    return torch.where(s > 0, torch.exp(-d / float(tau)), torch.zeros_like(s))


def match_similarity_np(score: float, tau: float) -> float:
    """:func:`match_similarity` for one score (the one-query step)."""
    if not score > 0:
        return 0.0
    d = -float(np.log(min(max(float(score), 1e-30), 1.0)))
    return float(np.exp(-d / float(tau)))


def prior_difference(alpha_t: torch.Tensor, v_prior: torch.Tensor, h_last: torch.Tensor) -> torch.Tensor:
    """The argument of proj in Eq. (9): ``alpha_t (v_prior - h_last)``; ``alpha_t [B]`` or ``[B, 1]``."""
    a = alpha_t.reshape(-1, *([1] * (v_prior.dim() - 1)))
    return a * (v_prior.float() - h_last.float())


def synthesis_weight(s_i: torch.Tensor, s_j: torch.Tensor) -> torch.Tensor:
    """rho for Eq. (6) from the normalised similarities: ``s_j / (s_i + s_j)``, in [0, 1].

    The synthesised point moves from z_i toward z_j in proportion to how well z_j matches the query, so
    two equally good memories give the geodesic midpoint and an irrelevant z_j leaves z_i. Negative
    similarities count as 0; two zero similarities give the midpoint.
    """
    s_i, s_j = s_i.float().clamp_min(0.0), s_j.float().clamp_min(0.0)
    total = s_i + s_j
    return torch.where(total > 0, s_j / total.clamp_min(1e-30), torch.full_like(total, 0.5))


def synthesis_weight_np(s_i: float, s_j: float) -> float:
    """:func:`synthesis_weight` for one pair of similarities (the one-query step), ``s_j / (s_i + s_j)``."""
    s_i, s_j = max(s_i, 0.0), max(s_j, 0.0)
    return s_j / (s_i + s_j) if s_i + s_j > 0 else 0.5


# -------------------------------------------------------------------------------------------- modules
class MemoryAlignment(nn.Module):
    """App. C.2: standard multi-head cross-attention (8 heads, d_k = 64 for n = 512).

    Query ``q [B, n]`` (logmap0 of the current latent state), memory ``[B, K_ret + 1, n]`` (logmap0 of the
    retrieved memories plus one synthesised or null slot). The value and output projections start as the
    identity so that, before training, ``z_mem`` is an attention-weighted average of the memories in the
    tangent space: already a meaningful prior, not a random rotation of one.
    """

    def __init__(self, dim: int = 512, heads: int = 8) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.dim, self.heads = dim, heads
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        with torch.no_grad():
            self.attn.in_proj_weight[2 * dim :].copy_(torch.eye(dim))
            self.attn.in_proj_bias.zero_()
            self.attn.out_proj.weight.copy_(torch.eye(dim))
            self.attn.out_proj.bias.zero_()

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    def forward(
        self, query: torch.Tensor, memory: torch.Tensor, valid: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(z_mem [B, n], weights [B, K_ret + 1])``; ``valid [B, K_ret + 1]`` masks missing slots."""
        if query.dim() != 2 or memory.dim() != 3 or memory.shape[0] != query.shape[0]:
            raise ValueError(f"expected query [B, n] and memory [B, S, n], got {tuple(query.shape)} and {tuple(memory.shape)}")
        if query.shape[1] != self.dim or memory.shape[2] != self.dim:
            raise ValueError(f"alignment is {self.dim}-d, got query {query.shape[1]} and memory {memory.shape[2]}")
        pad = None
        if valid is not None:
            if valid.shape != memory.shape[:2]:
                raise ValueError(f"valid must be {tuple(memory.shape[:2])}, got {tuple(valid.shape)}")
            if not valid.any(dim=1).all():
                raise ValueError("every row needs at least one valid memory slot")
            pad = ~valid.bool()
        out, weights = self.attn(query.float().unsqueeze(1), memory.float(), memory.float(), key_padding_mask=pad,
                                 need_weights=True, average_attn_weights=True)
        return out.squeeze(1), weights.squeeze(1)


class ShortTermBuffer:
    """The encoded latent states of the current episode (bounded, oldest dropped), Eq. (7).

    Holds Lorentz points ``[B, n+1]`` pushed once per action chunk; :meth:`mean` is z_short. Each point's
    ``log0`` is computed once, when it is pushed, into a ring of ``max_len`` slots, so reading z_short is one
    mean over the ring, not a log map of the whole buffer per step.
    """

    def __init__(self, max_len: int = 64, c: float = 1.0) -> None:
        if max_len < 1:
            raise ValueError(f"short-term buffer max_len must be >= 1, got {max_len}")
        self.max_len, self.c = int(max_len), float(c)
        self._points: deque[torch.Tensor] = deque(maxlen=self.max_len)
        self._ring: torch.Tensor | None = None  # [max_len, B, n] tangent vectors, written round-robin
        self._next = 0

    @property
    def _items(self) -> deque[torch.Tensor]:
        """The buffered Lorentz points, oldest first (the serving layer snapshots and restores them)."""
        return self._points

    @_items.setter
    def _items(self, items: deque[torch.Tensor]) -> None:
        points = list(items)[-self.max_len :]
        self.reset()
        for z in points:
            self.push(z)

    def reset(self) -> None:
        self._points.clear()
        self._next = 0

    def push(self, z: torch.Tensor) -> None:
        if z.dim() == 1:
            z = z.unsqueeze(0)
        if self._points and self._points[-1].shape != z.shape:
            raise ValueError(f"buffer holds {tuple(self._points[-1].shape)} points, got {tuple(z.shape)}")
        z = geometry.check_points(z.detach().float(), "z")
        self._points.append(z)
        with torch.no_grad():
            v = kernels.logmap0(z, self.c)
            if self._ring is None or self._ring.shape[1:] != v.shape:
                self._ring = torch.empty(self.max_len, *v.shape)
            self._ring[self._next] = v
        self._next = (self._next + 1) % self.max_len

    def push_np(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Push one point ``z [n+1]`` whose ``log0`` the caller computed (``v [n]``, float32, finite: the
        encoder's own output) and return z_short ``[n]``: :meth:`push` then :meth:`mean` without torch calls."""
        if self._points and self._points[-1].shape != (1, z.shape[-1]):
            raise ValueError(f"buffer holds {tuple(self._points[-1].shape)} points, got {(1, z.shape[-1])}")
        self._points.append(torch.from_numpy(z.reshape(1, -1)))
        if self._ring is None or self._ring.shape[1:] != (1, v.shape[-1]):
            self._ring = torch.empty(self.max_len, 1, v.shape[-1])
        ring = self._ring.numpy()
        ring[self._next, 0] = v
        self._next = (self._next + 1) % self.max_len
        return ring[: len(self._points), 0].mean(axis=0)

    def __len__(self) -> int:
        return len(self._points)

    def mean(self) -> torch.Tensor:
        """z_short ``[B, n]`` (tangent space at the origin)."""
        if not self._points or self._ring is None:
            raise ValueError("the short-term buffer is empty; push the current state before reading z_short")
        return self._ring[: len(self._points)].mean(dim=0)


class FusionGate(nn.Module):
    """App. D.2: two-layer MLP + sigmoid on ``[z_short, z_mem]`` -> scalar beta in [0, 1] per row."""

    def __init__(self, dim: int = 512, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 * dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        with torch.no_grad():  # start balanced: beta = 0.5
            self.net[2].weight.mul_(0.01)
            self.net[2].bias.zero_()

    def forward(self, z_short: torch.Tensor, z_mem: torch.Tensor) -> torch.Tensor:
        """beta ``[B, 1]``."""
        return torch.sigmoid(self.net(torch.cat([z_short.float(), z_mem.float()], dim=-1)))


class ResidualInjector(nn.Module):
    """Eq. (9): ``residual = proj(alpha_t (v_prior - h_last))``, proj: D -> D_expert, zero-initialised.

    proj is linear without bias, so a row with alpha_t = 0 gets exactly 0. With proj at zero the residual is
    exactly 0 everywhere, so attaching ECHO leaves the policy's actions unchanged
    until the pathway is trained.
    """

    def __init__(self, in_dim: int, expert_dim: int, alpha_0: float = 0.03) -> None:
        super().__init__()
        if not 0.0 <= alpha_0 <= 1.0:
            raise ValueError(f"alpha_0 must be in [0, 1], got {alpha_0}")
        self.alpha_0 = float(alpha_0)
        # no bias: a bias would be a memory-independent offset, i.e. fine-tuning of the base policy
        self.proj = nn.Linear(in_dim, expert_dim, bias=False)
        nn.init.zeros_(self.proj.weight)

    def forward(self, v_prior: torch.Tensor, h_last: torch.Tensor, s_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(residual [B, 1, D_expert], alpha_t [B])``."""
        alpha_t = injection_strength(s_t.reshape(-1), self.alpha_0)
        residual = self.proj(prior_difference(alpha_t, v_prior, h_last))
        return residual.unsqueeze(1), alpha_t
