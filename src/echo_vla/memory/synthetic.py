r"""Hierarchical synthetic memories for tests, benchmarks and the ``memory build --synthetic`` demo.

A fixed random hierarchy (suite -> task -> sub-goal -> segment) is laid out in the tangent space at the
origin: every level's direction is its parent's plus an angular perturbation that shrinks with depth, at a
radius that grows with depth, so children lie farther from the origin than their parents (the layout the
HAE's entailment loss, Eq. 3, trains towards). Memories are noisy instances of random segments, mapped onto
L^n by ``geometry.expmap0``. Nearest neighbours therefore mostly share a segment, and otherwise a sub-goal:
the structure a memory tree can exploit, with realistic overlap at the boundaries: within a sub-goal, memories
vary continuously along a few shared latent directions, so sibling segments overlap and no partition is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import expmap0

__all__ = ["SyntheticConfig", "synthetic_memories"]


@dataclass
class SyntheticConfig:
    """Shape of the synthetic hierarchy. ``spread[l]`` is the tangent of the angular perturbation a level-l
    node adds to its parent's direction. Memories vary around their segment along ``latent_dims`` directions
    shared by the segment's parent (continuous factors such as object positions, ``latent_spread``), so
    neighbouring segments overlap, plus isotropic noise (``instance_spread``)."""

    dim: int = 513
    branching: tuple[int, ...] = (8, 8, 8, 16)
    spread: tuple[float, ...] = (1.0, 0.5, 0.3, 0.2)
    instance_spread: float = 0.05
    latent_dims: int = 8
    latent_spread: float = 0.3
    instance_radius: float = 3.0
    radius_jitter: float = 0.1

    def __post_init__(self) -> None:
        if self.dim < 3:
            raise ValueError(f"dim must be >= 3, got {self.dim}")
        if len(self.branching) != len(self.spread):
            raise ValueError("branching and spread need one value per level")


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def synthetic_memories(n: int, config: SyntheticConfig | None = None, *, seed: int = 0,
                       hierarchy_seed: int = 0, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` memories: ``z [n, dim] float32`` on L^n and their path ``[n, levels] int64`` (suite, task, ...).

    ``hierarchy_seed`` fixes the hierarchy, ``seed`` the sampled instances, so held-out queries come from
    the same hierarchy with another ``seed``. ``out`` (``[n, dim]`` float32, e.g. an ``np.memmap`` for more
    memories than fit in memory) receives ``z`` chunk by chunk and is returned as it; the values are the same.
    """
    cfg = config or SyntheticConfig()
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if out is not None and (out.shape != (n, cfg.dim) or out.dtype != np.float32):
        raise ValueError(f"out must be float32 of shape {(n, cfg.dim)}, got {out.dtype} {out.shape}")
    space = cfg.dim - 1
    hrng = np.random.default_rng(hierarchy_seed)
    dirs = [np.zeros((1, space))]
    for b, s in zip(cfg.branching, cfg.spread, strict=True):
        parent = np.repeat(dirs[-1], b, axis=0)
        noise = hrng.standard_normal(parent.shape) / np.sqrt(space)
        dirs.append(_unit(parent + s * noise) if dirs[-1].any() else _unit(noise))
    leaf_dirs = dirs[-1]
    num_leaves = leaf_dirs.shape[0]
    fan = cfg.branching[-1]
    num_parents = num_leaves // fan
    m = cfg.latent_dims
    bases = hrng.standard_normal((num_parents, m, space)).astype(np.float32) / np.sqrt(space) if m else None
    rng = np.random.default_rng(seed)
    leaf = rng.integers(num_leaves, size=n)
    z = np.empty((n, cfg.dim), np.float32) if out is None else out
    chunk = 65536
    for a in range(0, n, chunk):
        lf = leaf[a: a + chunk]
        noise = rng.standard_normal((lf.size, space)) / np.sqrt(space)
        u = leaf_dirs[lf] + cfg.instance_spread * noise
        if m:
            coef = rng.standard_normal((lf.size, 1, m)).astype(np.float32)
            u = u + cfg.latent_spread * (coef @ bases[lf // fan])[:, 0]
        u = _unit(u)
        r = cfg.instance_radius + cfg.radius_jitter * rng.standard_normal((lf.size, 1))
        v = torch.from_numpy((u * r).astype(np.float32))
        z[a: a + lf.size] = expmap0(v).numpy()
    strides = np.cumprod((1,) + tuple(reversed(cfg.branching)))[::-1][1:]
    path = np.stack([(leaf // s) % b for s, b in zip(strides, cfg.branching, strict=True)], axis=1)
    return z, path
