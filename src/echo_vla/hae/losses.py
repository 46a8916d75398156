"""The HAE objective (Eq. 2, Eq. 3, App. A.2) and the evaluation metrics of the learned hierarchy."""

from __future__ import annotations

import math

import torch

from echo_vla import geometry
from echo_vla.hae.config import HAEConfig
from echo_vla.hae.model import HyperbolicAutoencoder

LOSS_TERMS = ("recon", "dist", "entail", "norm", "contrast", "total")


def reconstruction_loss(x: torch.Tensor, x_hat: torch.Tensor) -> torch.Tensor:
    """``L_recon`` (Eq. 2): mean squared error, measured on normalised inputs (see ``model.normalize``)."""
    return (x_hat.float() - x.float()).pow(2).mean()


def latent_norm_loss(r: torch.Tensor, r_min: float, r_max: float) -> torch.Tensor:
    """Latent-norm regulariser (App. A.2): ``mean(max(0, r_min - r)^2 + max(0, r - r_max)^2)``, r = d_L(o, z)."""
    return (torch.relu(r_min - r).pow(2) + torch.relu(r - r_max).pow(2)).mean()


def parent_child_contrastive_loss(z_parent: torch.Tensor, z_child: torch.Tensor, same_parent: torch.Tensor,
                                  temperature: float = 0.1) -> torch.Tensor:
    """InfoNCE over Lorentz distances: each parent's own children against every other child in the batch.

    ``-mean_i log( sum_{j in P(i)} exp(-d_L(p_i, c_j) / T) / sum_j exp(-d_L(p_i, c_j) / T) )`` with ``P(i)``
    the children whose parent is ``p_i`` (``same_parent [B, B]`` bool, diagonal true). Siblings count as
    positives, so a parent with several sub-goals is never pushed away from its own children.
    """
    logits = -geometry.pairwise_dist(z_parent, z_child) / float(temperature)
    log_all = torch.logsumexp(logits, dim=1)
    log_pos = torch.logsumexp(logits.masked_fill(~same_parent, float("-inf")), dim=1)
    return (log_all - log_pos).mean()


def _nan_terms(device: torch.device) -> dict[str, torch.Tensor]:
    nan = torch.tensor(math.nan, device=device)
    return {name: nan for name in LOSS_TERMS}


def hae_loss(
    model: HyperbolicAutoencoder,
    h_parent: torch.Tensor,
    h_child: torch.Tensor,
    config: HAEConfig | None = None,
    h_recon: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """``L_AE = L_recon + lambda d_L(z_p, z_c) + gamma L_entail + eta L_norm`` (Eq. 2, Eq. 3, App. A.2).

    ``h_parent`` and ``h_child`` are paired ``[B, in_dim]`` hidden states (row i of each is one
    task / sub-goal pair); ``h_recon`` optional extra ``[M, in_dim]`` states that only enter the
    reconstruction term. Returns float32 scalar tensors ``recon, dist, entail, norm, contrast`` (unweighted;
    ``contrast`` is 0 unless ``config.contrast_weight > 0``, and rows with identical parent states count as one
    parent) and ``total`` (weighted sum). All geometry runs in float32, also under autocast. When the encoder produces
    non-finite values every term is NaN, which the trainer counts and skips, instead of raising.
    """
    config = config or HAEConfig()
    if h_parent.shape != h_child.shape or h_parent.ndim != 2:
        raise ValueError(
            f"h_parent and h_child must be paired [B, in_dim] tensors, got {tuple(h_parent.shape)} and {tuple(h_child.shape)}"
        )
    parts = [h_parent, h_child] + ([h_recon] if h_recon is not None and h_recon.shape[0] > 0 else [])
    h = torch.cat(parts, dim=0)
    b = h_parent.shape[0]
    v = model.encode_tangent(h)
    if not bool(torch.isfinite(v).all()):
        return _nan_terms(v.device)
    # The MLPs run under the caller's autocast; the Lorentz math and the loss terms in float32.
    with torch.autocast(device_type=v.device.type, enabled=False):
        s = model.curvature().sqrt()
        z1 = geometry.expmap0(v * s)  # the latents on the unit hyperboloid, see model.to_unit
        v_back = geometry.logmap0(z1) / s
    x_hat = model.decode_normalized(v_back)
    with torch.autocast(device_type=v.device.type, enabled=False):
        recon = reconstruction_loss(model.normalize(h), x_hat)
        zp1, zc1 = z1[:b], z1[b : 2 * b]
        dist = (geometry.dist(zp1, zc1) / s).mean()
        entail = geometry.entailment_loss(zp1, zc1, K=config.K)
        r = geometry.dist0(z1[: 2 * b]) / s
        norm = latent_norm_loss(r, config.norm_min_radius, config.norm_radius)
        total = recon + config.lambda_dist * dist + config.gamma_entail * entail + config.norm_weight * norm
        contrast = torch.zeros((), device=v.device)
        if config.contrast_weight > 0:
            hp = h_parent.float()
            same = (hp[:, None, :] == hp[None, :, :]).all(dim=-1)
            contrast = parent_child_contrastive_loss(zp1, zc1, same, config.contrast_temperature)
            total = total + config.contrast_weight * contrast
    return {"recon": recon, "dist": dist, "entail": entail, "norm": norm, "contrast": contrast, "total": total}


@torch.no_grad()
def hierarchy_metrics(
    model: HyperbolicAutoencoder,
    parents: torch.Tensor,
    children: torch.Tensor,
    K: float = 0.1,
    batch_size: int = 4096,
) -> dict[str, float]:
    """Held-out quality of a trained HAE on paired ``[N, in_dim]`` parents and children.

    - ``r2``: reconstruction R^2 = 1 - SS_res / SS_tot over all parents and children and all features
      (in the input space; SS_tot around the per-feature mean of these samples);
    - ``violation_rate``: fraction of pairs with ``phi(z_p, z_c) > omega(z_p)`` (child outside the cone);
    - ``parent_norm`` / ``child_norm``: mean distance from the origin of the parents / children;
    - ``parent_closer_rate``: fraction of pairs whose parent is closer to the origin than its child;
    - ``mean_dist``: mean d_L(z_p, z_c).
    Runs in eval mode (no dropout) and restores the model's mode.
    """
    if parents.shape != children.shape or parents.ndim != 2:
        raise ValueError(
            f"parents and children must be paired [N, in_dim] tensors, got {tuple(parents.shape)} and {tuple(children.shape)}"
        )
    was_training = model.training
    model.eval()
    try:
        c = model.c
        ss_res = 0.0
        h_all = torch.cat([parents, children], dim=0).double()
        mean = h_all.mean(dim=0)
        ss_tot = float((h_all - mean).pow(2).sum())
        phi, omega, rp, rc, d = [], [], [], [], []
        for i in range(0, parents.shape[0], batch_size):
            hp, hc = parents[i : i + batch_size], children[i : i + batch_size]
            zp, zc = model.encode(hp), model.encode(hc)
            for h, z in ((hp, zp), (hc, zc)):
                ss_res += float((model.decode(z).double() - h.double()).pow(2).sum())
            phi.append(geometry.exterior_angle(zp, zc, c=c))
            omega.append(geometry.half_aperture(zp, K=K, c=c))
            rp.append(geometry.dist0(zp, c=c))
            rc.append(geometry.dist0(zc, c=c))
            d.append(geometry.dist(zp, zc, c=c))
        phi_t, omega_t, rp_t, rc_t = torch.cat(phi), torch.cat(omega), torch.cat(rp), torch.cat(rc)
        return {
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
            "violation_rate": float((phi_t > omega_t).float().mean()),
            "parent_norm": float(rp_t.mean()),
            "child_norm": float(rc_t.mean()),
            "parent_closer_rate": float((rp_t < rc_t).float().mean()),
            "mean_dist": float(torch.cat(d).mean()),
        }
    finally:
        model.train(was_training)
