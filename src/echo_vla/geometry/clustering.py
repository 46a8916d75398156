r"""Lorentzian centroid and Lorentzian k-means (App. B.1: the binary splits of the memory tree)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .lorentz import check_curvature, check_points, fp32_safe, pairwise_dist, time_from_space

__all__ = ["lorentz_centroid", "lorentz_kmeans"]


@fp32_safe
def lorentz_centroid(x: Tensor, weights: Tensor | None = None, *, c: float = 1.0) -> Tensor:
    r"""Weighted Lorentzian centroid over dim -2 (Law et al., 2019, closed form).

    ``mu = s / (sqrt(c) sqrt(-<s, s>_L))`` with ``s = sum_i w_i x_i``: the point of L^n that minimises
    ``sum_i w_i ||x_i - mu||_L^2``, the weighted squared Lorentzian distance. ``x [..., N, n+1]``,
    ``weights [..., N]`` (non-negative, not all zero; uniform when None) -> ``[..., n+1]``.

    Computed in float64 from the space parts (time coordinates recomputed there): ``-<s, s>_L`` cancels
    badly in float32 for far points. The result has ``x``'s dtype.
    """
    c = check_curvature(c)
    check_points(x, "x")
    if x.dim() < 2:
        raise ValueError(f"lorentz_centroid needs x [..., N, n+1], got shape {tuple(x.shape)}")
    if weights is None:
        weights = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
    else:
        if weights.shape != x.shape[:-1]:
            raise ValueError(f"weights must have shape {tuple(x.shape[:-1])}, got {tuple(weights.shape)}")
        if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
            raise ValueError("weights must be finite and non-negative")
        if bool((weights.sum(-1) <= 0).any()):
            raise ValueError("weights must not be all zero")
    xs = x[..., 1:].double()
    w = weights.double().unsqueeze(-1)
    s0 = (w * time_from_space(xs, c=c)).sum(-2)
    ss = (w * xs).sum(-2)
    return _normalise_sum(s0, ss, c).to(x.dtype)


def _normalise_sum(s0: Tensor, ss: Tensor, c: float) -> Tensor:
    """Scale a time-like sum ``s = (s0, ss)`` onto L^n: ``s / (sqrt(c) sqrt(-<s, s>_L))`` (in float64)."""
    s0, ss64 = s0.double(), ss.double()
    neg_sq = torch.clamp_min(s0 * s0 - (ss64 * ss64).sum(-1, keepdim=True), 1e-300)
    mu_s = ss64 / (math.sqrt(c) * torch.sqrt(neg_sq))
    return torch.cat([time_from_space(mu_s, c=c), mu_s], dim=-1).to(ss.dtype)


def _kmeanspp(x: Tensor, k: int, gen: torch.Generator, c: float) -> Tensor:
    """k-means++ seeding with probabilities proportional to the squared geodesic distance."""
    n = x.shape[0]
    first = int(torch.randint(n, (1,), generator=gen))
    centers = [x[first]]
    d2 = pairwise_dist(x, x[first : first + 1], c=c).squeeze(-1) ** 2
    for _ in range(1, k):
        total = d2.sum()
        if float(total) <= 0:  # all remaining points coincide with a centre
            idx = int(torch.randint(n, (1,), generator=gen))
        else:
            idx = int(torch.multinomial(d2 / total, 1, generator=gen))
        centers.append(x[idx])
        d2 = torch.minimum(d2, pairwise_dist(x, x[idx : idx + 1], c=c).squeeze(-1) ** 2)
    return torch.stack(centers)


@torch.no_grad()
def lorentz_kmeans(
    x: Tensor, k: int, *, iters: int = 25, seed: int = 0, c: float = 1.0, weights: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    r"""Lorentzian k-means: k-means++ seeding, assignment by geodesic distance, closed-form centroid update.

    ``x [N, n+1]`` -> ``(labels [N] long, centroids [k, n+1])``. Seeded (``torch.Generator``); an empty
    cluster is re-seeded with the point farthest from its current centroid, so every cluster ends
    non-empty when ``N >= k``. ``weights [N]`` (e.g. duplicate counts) weight the centroid updates.
    """
    c = check_curvature(c)
    check_points(x, "x")
    if x.dim() != 2:
        raise ValueError(f"lorentz_kmeans needs x [N, n+1], got shape {tuple(x.shape)}")
    n = x.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}], got {k}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    w = torch.ones(n, dtype=x.dtype, device=x.device) if weights is None else weights.to(x.dtype)
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    x = torch.cat([time_from_space(x[:, 1:], c=c), x[:, 1:]], dim=-1)
    centroids = _kmeanspp(x, k, gen, c)
    labels = torch.full((n,), -1, dtype=torch.long, device=x.device)
    for _ in range(iters):
        d = pairwise_dist(x, centroids, c=c)
        new_labels = d.argmin(dim=1)
        own = d.gather(1, new_labels[:, None]).squeeze(1)
        counts = torch.bincount(new_labels, minlength=k)
        for empty in torch.nonzero(counts == 0).flatten().tolist():
            # take the point farthest from its centroid among clusters that can spare one
            movable = counts[new_labels] > 1
            far = int(torch.where(movable, own, torch.full_like(own, -1.0)).argmax())
            counts[new_labels[far]] -= 1
            new_labels[far] = empty
            counts[empty] = 1
            own[far] = -1.0
        if torch.equal(new_labels, labels):
            break
        labels = new_labels
        assign = torch.zeros(k, n, dtype=x.dtype, device=x.device)
        assign[labels, torch.arange(n)] = w
        # every cluster's weighted Lorentzian centroid from one product with the assignment matrix
        sums = assign @ x
        centroids = _normalise_sum(sums[:, :1], sums[:, 1:], c)
    return labels, centroids
