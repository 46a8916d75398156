r"""A hyperbolic-aware 2-D view of the memory: tangent-space PCA at the Lorentzian centroid, then the disk.

1. ``mu`` = Lorentzian centroid of the points (Law et al., 2019; ``geometry.lorentz_centroid``).
2. ``u_i = Log_mu(z_i)``, parallel-transported to the origin: ``v_i = PT_{mu -> o}(u_i)``, whose time
   coordinate is 0, so ``v_i`` is a Euclidean vector in ``R^n`` with ``|v_i| = d_L(mu, z_i)``.
3. PCA of the ``v_i`` (uncentred: the centroid must stay at the centre) keeps the two leading directions,
   ``y_i = W^T v_i`` in ``R^2``, and ``Exp_0(y_i)`` puts them on the 2-D hyperboloid ``L^2``.
4. Lorentz -> Poincaré ball: ``p = x_s / (1 + sqrt(c) x_0)`` (radius ``1/sqrt(c)``), rescaled by
   ``sqrt(c)`` onto the unit disk.

Distances from the centroid are kept exactly for points whose tangent vectors lie in the PCA plane, and
shrink for the rest (the projection is a contraction of the tangent space). ``scale`` multiplies the 2-D
tangent vectors before step 3's ``Exp_0``: the picture of the same configuration in a disk whose distances
are all ``scale`` times longer (a zoom that keeps the disk conformal; figures say the factor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from echo_vla.geometry import expmap0, logmap, lorentz_centroid, origin, transport

__all__ = ["lorentz_to_poincare", "PoincareProjection", "fit_poincare_projection"]


def lorentz_to_poincare(x: np.ndarray, c: float = 1.0) -> np.ndarray:
    r"""Lorentz model -> Poincaré ball: ``p = x_s / (1 + sqrt(c) x_0)`` (the stereographic map from
    ``(-1/sqrt(c), 0, ..., 0)``), so ``|p| < 1/sqrt(c)``. ``x [..., n+1]`` -> ``[..., n]``.

    ``x_0`` is recomputed from the space part in float64, so points with a float32 time coordinate that
    drifted off the hyperboloid still land inside the ball.
    """
    if c <= 0:
        raise ValueError(f"curvature c must be > 0, got {c}")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] < 2:
        raise ValueError(f"Lorentz points need shape [..., n+1] with n >= 1, got {x.shape}")
    xs = x[..., 1:]
    x0 = np.sqrt(1.0 / c + (xs * xs).sum(-1, keepdims=True))
    return xs / (1.0 + math.sqrt(c) * x0)


@dataclass
class PoincareProjection:
    """A fitted projection: centroid ``mu [n+1]`` and the two tangent directions ``W [n, 2]`` at the origin."""

    mu: np.ndarray
    components: np.ndarray
    explained: np.ndarray  # fraction of the squared tangent norm each of the two directions carries
    c: float = 1.0
    scale: float = 1.0  # radial zoom: hyperbolic distances from the centroid are drawn multiplied by this

    def tangent(self, z: np.ndarray) -> np.ndarray:
        """Step 2: ``PT_{mu -> o}(Log_mu(z))`` as ``[..., n]`` space coordinates (float64)."""
        zt = torch.as_tensor(np.asarray(z, dtype=np.float64))
        mu = torch.as_tensor(self.mu, dtype=torch.float64).expand_as(zt)
        o = origin(zt.shape[-1] - 1, c=self.c, dtype=torch.float64).expand_as(zt)
        v = transport(mu, o, logmap(mu, zt, c=self.c), c=self.c)
        return v[..., 1:].numpy()

    def transform(self, z: np.ndarray) -> np.ndarray:
        """Lorentz points ``[N, n+1]`` -> unit-disk coordinates ``[N, 2]`` (distances from the centroid
        times :attr:`scale`)."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.mu.shape[0]:
            raise ValueError(f"points must be [N, {self.mu.shape[0]}], got shape {z.shape}")
        if z.shape[0] == 0:
            return np.zeros((0, 2))
        y = self.tangent(z) @ self.components * self.scale
        x2 = expmap0(torch.as_tensor(y), c=self.c).numpy()
        return lorentz_to_poincare(x2, c=self.c) * math.sqrt(self.c)


def fit_poincare_projection(z: np.ndarray, c: float = 1.0, weights: np.ndarray | None = None) -> PoincareProjection:
    """Fit steps 1-3 on Lorentz points ``z [N, n+1]`` (``N >= 1``, ``n >= 2``); ``weights`` weight the
    centroid and the PCA (e.g. merge counts)."""
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 3:
        raise ValueError(f"need Lorentz points [N>=1, n+1>=3] to project, got shape {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError("points contain NaN or Inf")
    w = None if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float64))
    mu = lorentz_centroid(torch.as_tensor(z), w, c=c).numpy()
    proj = PoincareProjection(mu=mu, components=np.eye(z.shape[1] - 1, 2), explained=np.zeros(2), c=c)
    v = proj.tangent(z)
    if weights is not None:
        v = v * np.sqrt(np.asarray(weights, dtype=np.float64))[:, None]
    # Uncentred PCA = SVD of the raw tangent vectors: the centroid stays at the disk's centre.
    _, s, vt = np.linalg.svd(v, full_matrices=False)
    comps = np.zeros((v.shape[1], 2))
    k = min(2, vt.shape[0])
    comps[:, :k] = vt[:k].T
    # Fix each direction's sign (largest |loading| positive) so the picture does not flip between runs.
    for j in range(k):
        i = int(np.argmax(np.abs(comps[:, j])))
        if comps[i, j] < 0:
            comps[:, j] = -comps[:, j]
    total = float((s**2).sum())
    explained = np.zeros(2)
    if total > 0:
        explained[:k] = (s[:k] ** 2) / total
    proj.components, proj.explained = comps, explained
    return proj
