"""Training configuration of the hyperbolic autoencoder (App. A.2)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields


@dataclass
class HAEConfig:
    """Loss weights and optimisation settings for :func:`echo_vla.hae.train_hae`.

    The optimiser settings are the paper's (App. A.2: AdamW, lr 1e-3, weight decay 1e-6, batch 256).
    The paper does not give lambda, gamma or the latent-norm weight; the defaults are chosen so that no
    term dominates at the start of training on normalised inputs (reconstruction MSE ~ 1):

    - ``lambda_dist = 0.1`` (lambda, Eq. 2): the pull d_L(z_p, z_c) between a task and its sub-goals is a
      graph regulariser; at 1.0 it competes with reconstruction and collapses sibling sub-goals.
    - ``gamma_entail = 1.0`` (gamma, Eq. 2): the cone penalty (Eq. 3) is a hinge that is zero once the
      child sits inside the parent's cone, so a unit weight enforces the hierarchy without a lasting cost.
    - ``norm_weight = 0.1``, ``norm_radius = 2.0``, ``norm_min_radius = 0.0``: the latent-norm regulariser
      (App. A.2) is a squared hinge on the distance r from the origin outside
      ``[norm_min_radius, norm_radius]``. The upper side keeps latents where float32 cones stay usable
      (omega = asin(2K / sinh(r)) is ~0.05 rad at r = 2 and vanishes exponentially beyond) without pulling
      points toward the origin, which would turn every cone into a half-space. The lower side is off by
      default; set it (with a larger weight) to keep parents out of the apex region r < asinh(2K), where
      omega is clamped to pi/2 and the cone constraint is a half-space.
    - ``K = 0.1``: the cone constant of App. B.2.
    - ``contrast_weight = 0`` (off, the paper's objective): a contrastive parent-child term, MERU-style.
      ``lambda d_L(z_p, z_c)`` only pulls a child toward its parent; with one parent per scene (first-frame
      parents, docs/eval.md "Memory that matters") retrieval also needs a child to be *nearer* its own
      parent than other scenes' children are, which only a push can teach. ``contrast_temperature`` scales
      the distances in its softmax.
    """

    lambda_dist: float = 0.1
    gamma_entail: float = 1.0
    norm_weight: float = 0.1
    norm_radius: float = 2.0
    norm_min_radius: float = 0.0
    K: float = 0.1
    contrast_weight: float = 0.0
    contrast_temperature: float = 0.1
    lr: float = 1e-3
    weight_decay: float = 1e-6
    batch_size: int = 256
    max_steps: int = 3000
    val_fraction: float = 0.1
    eval_every: int = 100
    patience: int = 10
    min_delta: float = 1e-4
    grad_clip: float = 1.0
    max_consecutive_nonfinite: int = 20
    fit_normalizer: bool = True
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first setting that is out of range."""
        nonneg = ("lambda_dist", "gamma_entail", "norm_weight", "norm_radius", "weight_decay", "min_delta",
                  "contrast_weight")
        for name in nonneg:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"HAEConfig.{name} must be a finite number >= 0, got {value!r}")
        for name in ("K", "lr", "grad_clip", "contrast_temperature"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"HAEConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("batch_size", "max_steps", "eval_every", "patience", "max_consecutive_nonfinite"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"HAEConfig.{name} must be a positive integer, got {value!r}")
        r = self.norm_min_radius
        if not (isinstance(r, (int, float)) and math.isfinite(r) and 0 <= r < self.norm_radius):
            raise ValueError(f"HAEConfig.norm_min_radius must be in [0, norm_radius), got {r!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"HAEConfig.val_fraction must be in [0, 1), got {self.val_fraction!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> HAEConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown HAEConfig field(s): {', '.join(unknown)}")
        return cls(**data)
