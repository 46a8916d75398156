"""The hyperbolic autoencoder (Sec. 3.1, App. A.1): Euclidean hidden states <-> Lorentz memory vectors."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from echo_vla import geometry
from echo_vla.geometry import kernels

# Learnable curvature stays in this range (as MERU does): outside it float32 cones and distances degrade.
CURVATURE_RANGE = (0.1, 10.0)


def _float32_region(device_type: str):
    """Autocast off, so that the Lorentz math runs in float32 under bf16/fp16 autocast."""
    return torch.autocast(device_type=device_type, enabled=False)


def _autocast_on(device_type: str) -> bool:
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4 takes no device argument
        return torch.is_autocast_enabled()


def to_unit(z: torch.Tensor, sqrt_c: torch.Tensor) -> torch.Tensor:
    """Map a point of L^n with curvature -c to the unit hyperboloid (c = 1): ``sqrt(c) z``.

    ``z -> sqrt(c) z`` is a similarity of the two hyperboloids: distances scale by ``sqrt(c)``
    (``d_c(x, y) = d_1(sqrt(c) x, sqrt(c) y) / sqrt(c)``) and the cone angles phi and omega are unchanged.
    Running the geometry at c = 1 on rescaled points keeps c a differentiable tensor, which the geometry
    functions (they take c as a Python float) cannot.
    """
    return z * sqrt_c


def from_unit(z1: torch.Tensor, sqrt_c: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_unit`; also ``expmap0_c(v) = expmap0_1(sqrt(c) v) / sqrt(c)``."""
    return z1 / sqrt_c


def soft_cap(v: torch.Tensor, radius: float | torch.Tensor) -> torch.Tensor:
    """``radius * tanh(|v| / radius) * v / |v|``: the identity near 0, norms saturate below ``radius``.

    Bounds the distance of every latent from the origin, so that pairwise distances stay below
    ``2 * radius`` and the float32 cone and distance formulas (which square cosh of them) cannot
    overflow however large the encoder's raw output is; at the default radius 10 it shrinks a tangent
    vector of norm 2 by 1.3%.
    """
    sq = (v * v).sum(dim=-1, keepdim=True)
    norm = torch.sqrt(torch.clamp_min(sq, 1e-30 if v.dtype == torch.float64 else 1e-12))
    return v * (radius * torch.tanh(norm / radius) / norm)


def soft_cap_np(v: np.ndarray, radius: np.float32) -> np.ndarray:
    """:func:`soft_cap` on float32 numpy rows."""
    sq = np.einsum("...i,...i->...", v, v)[..., None]
    norm = np.sqrt(np.maximum(sq, np.float32(1e-12)))
    return v * (radius * np.tanh(norm / radius) / norm)


def mlp_np(x: np.ndarray, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor) -> np.ndarray:
    """``W2 gelu(W1 x + b1) + b2`` for float32 numpy rows ``x [..., in]`` (the exact erf GELU of ``nn.GELU()``).

    The matrix products run in torch, on its thread pool (``torch.set_num_threads``): numpy's BLAS would
    spread each matrix-vector product over its own threads, which on a busy machine costs far more than it
    saves.
    """
    xt = torch.from_numpy(np.ascontiguousarray(x))
    if xt.dim() == 1:
        y = torch.addmv(b2, w2, torch.nn.functional.gelu(torch.addmv(b1, w1, xt)))
    else:
        y = torch.nn.functional.linear(torch.nn.functional.gelu(torch.nn.functional.linear(xt, w1, b1)), w2, b2)
    return y.numpy()


class HyperbolicAutoencoder(nn.Module):
    """MLP autoencoder whose latent space is the Lorentz model L^n (App. A.1).

    Encoder: (h - mean) / scale -> Linear -> GELU -> Dropout -> Linear -> alpha * v -> soft_cap -> expmap0, giving a
    Lorentz vector of ``latent_dim + 1`` coordinates (time first). Decoder: logmap0 -> Linear -> GELU ->
    Dropout -> Linear -> * scale + mean. ``alpha`` is a learnable scale on the tangent vector (as in MERU),
    initialised to ``latent_dim ** -0.5`` so that training starts near the origin where expmap0 is close
    to the identity; it is clamped to at most 1. ``mean``/``scale`` are an input normaliser (buffers:
    per-feature mean, one global RMS scale) that ``train_hae`` fits on the training data; they make the
    model insensitive to the overall magnitude of the backbone's hidden states. The geometry runs in
    float32 even when the MLPs run under bf16/fp16 autocast or in low-precision weights.

    Args:
        in_dim: width of the Euclidean hidden states ``h``.
        latent_dim: n, the dimension of the hyperbolic space (paper: 512).
        hidden_dim: width of the hidden layer of encoder and decoder (paper: not stated; 1024 sits
            between a 2048-wide VLM hidden state and the 512-d latent).
        dropout: dropout after the hidden activation of encoder and decoder.
        c: curvature magnitude (the manifold is <x, x>_L = -1/c).
        learn_curvature: learn c (log-parametrised, clamped to ``CURVATURE_RANGE``, excluded from weight
            decay by ``train_hae``). Off by default: a memory bank stores Lorentz vectors for a fixed c.
        max_radius: bound on ``sqrt(c) d_L(o, z)`` through a smooth cap on the tangent vector
            (:func:`soft_cap`); keeps the float32 geometry finite for any input magnitude.
    """

    def __init__(
        self,
        in_dim: int,
        latent_dim: int = 512,
        hidden_dim: int = 1024,
        dropout: float = 0.1,
        c: float = 1.0,
        learn_curvature: bool = False,
        max_radius: float = 10.0,
    ) -> None:
        super().__init__()
        for name, value in (("in_dim", in_dim), ("latent_dim", latent_dim), ("hidden_dim", hidden_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not 0.0 <= float(dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        if not (math.isfinite(float(c)) and float(c) > 0):
            raise ValueError(f"curvature c must be a finite positive number, got {c!r}")
        if not (math.isfinite(float(max_radius)) and float(max_radius) > 0):
            raise ValueError(f"max_radius must be a finite positive number, got {max_radius!r}")
        lo, hi = CURVATURE_RANGE
        if learn_curvature and not lo <= float(c) <= hi:
            raise ValueError(f"learnable curvature must start inside {CURVATURE_RANGE}, got c={c!r}")
        self.in_dim = in_dim
        self.latent_dim = latent_dim
        self.hidden_dim = hidden_dim
        self.dropout = float(dropout)
        self.learn_curvature = bool(learn_curvature)
        self.max_radius = float(max_radius)

        self.encoder = nn.Sequential(
            nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden_dim, latent_dim)
        )
        self.decoder = nn.Sequential(
            nn.Linear(latent_dim, hidden_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden_dim, in_dim)
        )
        self.log_alpha = nn.Parameter(torch.tensor(-0.5 * math.log(latent_dim), dtype=torch.float32))
        log_c = torch.tensor(math.log(float(c)), dtype=torch.float32)
        if self.learn_curvature:
            self.log_c = nn.Parameter(log_c)
        else:
            self.register_buffer("log_c", log_c)
        self.register_buffer("input_mean", torch.zeros(in_dim, dtype=torch.float32))
        self.register_buffer("input_scale", torch.ones((), dtype=torch.float32))
        self.register_buffer("normalizer_fitted", torch.zeros((), dtype=torch.bool))

    # -- parameters with constraints ------------------------------------------------------------------
    def curvature(self) -> torch.Tensor:
        """c as a float32 scalar tensor (differentiable when learnable), clamped to the safe range."""
        log_c = self.log_c.float()
        if self.learn_curvature:
            lo, hi = CURVATURE_RANGE
            log_c = log_c.clamp(math.log(lo), math.log(hi))
        return log_c.exp()

    @property
    def c(self) -> float:
        """The current curvature as a Python float (what the memory and fusion packages read)."""
        return float(self.curvature().detach())

    def alpha(self) -> torch.Tensor:
        """MERU-style tangent scale, at most 1 so that it can only shrink the encoder's output."""
        return self.log_alpha.float().clamp(max=0.0).exp()

    @torch.no_grad()
    def clamp_parameters_(self) -> None:
        """Project the constrained parameters back into range after an optimiser step."""
        self.log_alpha.clamp_(max=0.0)
        if self.learn_curvature:
            lo, hi = CURVATURE_RANGE
            self.log_c.clamp_(math.log(lo), math.log(hi))

    @torch.no_grad()
    def fit_normalizer(self, h: torch.Tensor) -> None:
        """Set the input normaliser from data ``[N, in_dim]``: per-feature mean, global RMS scale."""
        h = self._check_input(h).reshape(-1, self.in_dim).double()
        if h.shape[0] < 2:
            raise ValueError("fit_normalizer needs at least 2 samples")
        mean = h.mean(dim=0)
        rms = (h - mean).pow(2).mean().sqrt()
        # Constant inputs have no spread to normalise; keep scale 1 rather than dividing by ~0.
        scale = rms if rms > 1e-12 * (1.0 + mean.abs().max()) else torch.ones((), dtype=torch.float64)
        self.input_mean.copy_(mean.float())
        self.input_scale.copy_(scale.float())
        self.normalizer_fitted.fill_(True)

    # -- inference without autograd ------------------------------------------------------------------
    def _inference_tensors(self) -> tuple[torch.Tensor, ...]:
        # read through the modules' own dicts: nn.Module attribute lookup costs a microsecond a name, and this
        # runs on every inference call to check the cache
        e, d = self._modules["encoder"]._modules, self._modules["decoder"]._modules
        e0, e3, d0, d3 = e["0"]._parameters, e["3"]._parameters, d["0"]._parameters, d["3"]._parameters
        own = {**self._parameters, **self._buffers}
        return (e0["weight"], e0["bias"], e3["weight"], e3["bias"], d0["weight"], d0["bias"], d3["weight"],
                d3["bias"], own["log_alpha"], own["log_c"], own["input_mean"], own["input_scale"])

    def inference_arrays(self) -> dict[str, Any] | None:
        """Weights for a no-grad, eval-mode forward pass on numpy vectors (the fusion's one-query path).

        The normaliser's scale is folded into the first encoder Linear (``W / scale``) and into the last
        decoder Linear (``scale W``, ``scale b``); the mean stays a separate subtraction and addition, which
        keeps the result as accurate as :meth:`encode` for inputs far from zero. The MLP weights stay torch
        tensors (detached; see :func:`mlp_np`), the mean is a numpy view. ``c``, ``sqrt(c)``, alpha
        and the soft-cap radius are float32 scalars. Cached, rebuilt when any parameter or buffer changes
        (in place or replaced). ``None`` where this path does not apply: training mode (dropout), weights
        that are not float32 CPU tensors, or a non-default activation.
        """
        if self.training:
            return None
        tensors = self._inference_tensors()
        key = tuple((t.data_ptr(), t._version) for t in tensors)
        cached = getattr(self, "_inference_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        arrays = None
        acts = (self.encoder[1], self.decoder[1])
        if (all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
                and all(type(a) is nn.GELU and a.approximate == "none" for a in acts)):
            with torch.no_grad():
                w1, b1, w2, b2, w3, b3, w4, b4 = (t.detach() for t in tensors[:8])
                scale = self.input_scale.detach()
                c = self.curvature().detach()

                arrays = {
                    "enc": (w1 / scale, b1, w2, b2), "dec": (w3, b3, w4 * scale, b4 * scale),
                    "mean": self.input_mean.detach().numpy(),
                    "alpha": np.float32(self.alpha().detach().item()),
                    "radius": np.float32((self.max_radius * c.rsqrt()).item()),
                    "sqrt_c": np.float32(c.sqrt().item()),
                    "c": float(c.item()),
                }
        self._inference_cache = (key, arrays)
        return arrays

    def encode_np(self, h: np.ndarray, arrays: dict[str, Any]) -> np.ndarray:
        """:meth:`encode` of float32 rows ``h [..., in_dim]`` with :meth:`inference_arrays` (no checks
        beyond finiteness of the result): ``[..., latent_dim + 1]``."""
        x = h - arrays["mean"]
        u = mlp_np(x, *arrays["enc"])
        v = soft_cap_np(u * arrays["alpha"], arrays["radius"])
        s = arrays["sqrt_c"]
        # expmap0 at c = 1 of sqrt(c) v, scaled back (as encode does through to_unit/from_unit)
        z = kernels.np_expmap0(v * s, 1.0) / s
        if not np.isfinite(z).all():
            raise ValueError("v contains NaN or Inf (the hidden states are not finite)")
        return z

    def decode_tangent_np(self, v: np.ndarray, arrays: dict[str, Any]) -> np.ndarray:
        """:meth:`decode_tangent` of float32 tangent rows ``[..., latent_dim]`` with :meth:`inference_arrays`."""
        return mlp_np(v, *arrays["dec"]) + arrays["mean"]

    # -- forward maps ---------------------------------------------------------------------------------
    def _check_input(self, h: torch.Tensor) -> torch.Tensor:
        if not isinstance(h, torch.Tensor):
            raise ValueError(f"expected a torch.Tensor of hidden states, got {type(h).__name__}")
        if h.ndim < 1 or h.shape[-1] != self.in_dim:
            raise ValueError(
                f"hidden states must have last dimension in_dim={self.in_dim}, got shape {tuple(h.shape)}"
            )
        if not h.is_floating_point():
            raise ValueError(f"hidden states must be floating point, got {h.dtype}")
        return h

    def normalize(self, h: torch.Tensor) -> torch.Tensor:
        """(h - mean) / scale in float32; the space the reconstruction loss is measured in."""
        h = self._check_input(h)
        with _float32_region(h.device.type):
            return (h.float() - self.input_mean) / self.input_scale

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of ``normalize``."""
        with _float32_region(x.device.type):
            return x.float() * self.input_scale + self.input_mean

    @staticmethod
    def _to_mlp(x: torch.Tensor, mlp: nn.Sequential) -> torch.Tensor:
        # Under autocast the Linear layers cast for themselves; otherwise match low-precision weights.
        return x if _autocast_on(x.device.type) else x.to(mlp[0].weight.dtype)

    def encode_tangent(self, h: torch.Tensor) -> torch.Tensor:
        """Tangent vector at the origin ``[..., latent_dim]`` (float32), before ``expmap0``."""
        x = self.normalize(h)
        u = self.encoder(self._to_mlp(x, self.encoder))
        with _float32_region(u.device.type):
            return soft_cap(u.float() * self.alpha(), self.max_radius * self.curvature().rsqrt())

    def encode(self, h: torch.Tensor) -> torch.Tensor:
        """Map hidden states ``[..., in_dim]`` to Lorentz vectors ``[..., latent_dim + 1]`` (float32)."""
        v = self.encode_tangent(h)
        with _float32_region(v.device.type):
            s = self.curvature().sqrt()
            return from_unit(geometry.expmap0(v * s), s)

    def decode_tangent(self, v: torch.Tensor) -> torch.Tensor:
        """Reconstruct hidden states from tangent vectors at the origin ``[..., latent_dim]``."""
        return self.denormalize(self.decode_normalized(v))

    def decode_normalized(self, v: torch.Tensor) -> torch.Tensor:
        """The decoder MLP alone: tangent vectors -> normalised hidden states (float32)."""
        if v.shape[-1] != self.latent_dim:
            raise ValueError(
                f"tangent vectors must have last dimension latent_dim={self.latent_dim}, got {tuple(v.shape)}"
            )
        return self.decoder(self._to_mlp(v, self.decoder)).float()

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Map Lorentz vectors ``[..., latent_dim + 1]`` back to hidden states ``[..., in_dim]``."""
        if not isinstance(z, torch.Tensor) or z.ndim < 1 or z.shape[-1] != self.latent_dim + 1:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(
                f"Lorentz vectors must have last dimension latent_dim+1={self.latent_dim + 1}, got {shape}"
            )
        with _float32_region(z.device.type):
            s = self.curvature().sqrt()
            v = geometry.logmap0(to_unit(z.float(), s)) / s
        return self.decode_tangent(v)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(z, h_hat)``."""
        z = self.encode(h)
        return z, self.decode(z)

    def config_dict(self) -> dict:
        """Constructor arguments (what a checkpoint's JSON config records)."""
        return {
            "in_dim": self.in_dim,
            "latent_dim": self.latent_dim,
            "hidden_dim": self.hidden_dim,
            "dropout": self.dropout,
            "c": self.c,
            "learn_curvature": self.learn_curvature,
            "max_radius": self.max_radius,
        }

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, latent_dim={self.latent_dim}, c={self.c:.4g}, learn_curvature={self.learn_curvature}"
