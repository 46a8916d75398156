r"""Geometric memory synthesis (Sec. 3.2, Eq. 6).

``z_syn = Exp_{z_i}(rho Log_{z_i}(z_j))`` with ``rho = s_j / (s_i + s_j)``, the similarity of the query to
``z_j`` normalised over the two retrieved memories: the virtual memory sits closer to whichever memory the
query resembles more. ``z_syn`` is a temporary vector for the current step; nothing here stores it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry import check_points, geodesic, similarity

__all__ = ["synthesis_rho", "synthesize"]


def synthesis_rho(s_i: Tensor | float, s_j: Tensor | float) -> Tensor:
    r"""``rho = s_j / (s_i + s_j)`` in [0, 1] from two non-negative similarities (0.5 when both are 0)."""
    s_i = torch.as_tensor(s_i, dtype=torch.float32)
    s_j = torch.as_tensor(s_j, dtype=torch.float32)
    if not bool(torch.isfinite(s_i).all() and torch.isfinite(s_j).all()):
        raise ValueError("similarities contain NaN or Inf")
    if bool((s_i < 0).any() or (s_j < 0).any()):
        raise ValueError("similarities must be >= 0")
    total = s_i + s_j
    return torch.where(total > 0, s_j / torch.clamp_min(total, 1e-30), torch.full_like(total, 0.5))


def synthesize(q: Tensor, z_i: Tensor, z_j: Tensor, s_i: Tensor | float | None = None,
               s_j: Tensor | float | None = None, *, c: float = 1.0) -> Tensor:
    r"""The synthesized memory of Eq. 6 between the two best retrieved memories ``z_i`` and ``z_j``.

    ``q``, ``z_i``, ``z_j``: Lorentz points ``[..., n+1]``; ``s_i``, ``s_j``: the query's similarities to
    them (``exp(-d_L)``, as :class:`SearchResult.scores` reports); when omitted they are computed from
    ``q``. Returns ``z_syn [..., n+1]`` on the manifold, on the geodesic from ``z_i`` (``rho = 0``) to
    ``z_j`` (``rho = 1``).
    """
    check_points(q, "q")
    check_points(z_i, "z_i")
    check_points(z_j, "z_j")
    if s_i is None:
        s_i = similarity(q, z_i, c=c)
    if s_j is None:
        s_j = similarity(q, z_j, c=c)
    rho = synthesis_rho(s_i, s_j).to(z_i.dtype)
    return geodesic(z_i, z_j, rho, c=c)
