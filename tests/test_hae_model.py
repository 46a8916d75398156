"""HyperbolicAutoencoder: shapes, manifold constraint, curvature, float32 geometry under autocast, loss terms."""

from __future__ import annotations

import pytest
import torch

from echo_vla import geometry
from echo_vla.hae import HAEConfig, HyperbolicAutoencoder, hae_loss, latent_norm_loss


def _manifold_residual(z: torch.Tensor, c: float) -> torch.Tensor:
    """|<z, z>_L + 1/c| relative to z_0^2, in float64."""
    z = z.double()
    return (geometry.inner(z, z) + 1.0 / c).abs() / z[..., 0] ** 2


@torch.no_grad()
def test_default_latent_is_512_and_starts_near_origin():
    torch.manual_seed(0)
    model = HyperbolicAutoencoder(64).eval()
    assert model.latent_dim == 512 and model.in_dim == 64 and model.c == 1.0
    z = model.encode(torch.randn(32, 64))
    assert z.shape == (32, 513) and z.dtype == torch.float32
    assert float(_manifold_residual(z, 1.0).max()) < 1e-6
    # The MERU-style scale 1/sqrt(512) keeps initial latents close to the origin.
    assert float(geometry.dist0(z).mean()) < 0.5


def test_encode_decode_shapes_any_leading_dims():
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32).eval()
    h = torch.randn(2, 3, 16)
    z = model.encode(h)
    assert z.shape == (2, 3, 9)
    assert model.decode(z).shape == (2, 3, 16)
    z2, h_hat = model(h)
    assert torch.equal(z, z2) and h_hat.shape == h.shape


@pytest.mark.parametrize("c", [0.5, 2.0])
@torch.no_grad()
def test_points_lie_on_the_manifold_of_curvature_c(c):
    torch.manual_seed(1)
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32, c=c).eval()
    with torch.no_grad():
        model.log_alpha.fill_(0.0)  # full-size tangent vectors, far from the origin
    z = model.encode(10 * torch.randn(64, 16))
    assert abs(model.c - c) < 1e-6
    assert float(_manifold_residual(z, c).max()) < 1e-5
    # decode inverts logmap0 of the encoder: tangent vectors round-trip through expmap0 / logmap0
    v = model.encode_tangent(10 * torch.randn(8, 16))
    s = model.curvature().sqrt()
    z = geometry.expmap0(v * s) / s
    assert torch.allclose(geometry.logmap0(z, c=c), v, rtol=1e-4, atol=1e-5)


def test_bad_inputs_raise_clear_errors():
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32)
    with pytest.raises(ValueError, match="in_dim=16"):
        model.encode(torch.randn(4, 15))
    with pytest.raises(ValueError, match="floating point"):
        model.encode(torch.ones(4, 16, dtype=torch.long))
    with pytest.raises(ValueError, match="latent_dim\\+1=9"):
        model.decode(torch.randn(4, 8))
    with pytest.raises(ValueError, match="NaN"):
        model.decode(torch.full((2, 9), float("nan")))
    for kwargs, word in (({"in_dim": 0}, "in_dim"), ({"in_dim": 4, "c": -1.0}, "curvature"),
                         ({"in_dim": 4, "dropout": 1.5}, "dropout"),
                         ({"in_dim": 4, "c": 50.0, "learn_curvature": True}, "learnable curvature")):  # fmt: skip
        with pytest.raises(ValueError, match=word):
            HyperbolicAutoencoder(**kwargs)


def test_learnable_curvature_gets_gradient_and_stays_clamped():
    torch.manual_seed(2)
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32, learn_curvature=True)
    model.fit_normalizer(torch.randn(64, 16))
    hp, hc = torch.randn(32, 16), torch.randn(32, 16)
    hae_loss(model, hp, hc)["total"].backward()
    assert model.log_c.grad is not None and float(model.log_c.grad.abs()) > 0
    with torch.no_grad():
        model.log_c.fill_(10.0)
    model.clamp_parameters_()
    assert model.c == pytest.approx(10.0, rel=1e-5)
    fixed = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32)
    assert "log_c" not in dict(fixed.named_parameters())


@torch.no_grad()
def test_geometry_runs_in_float32_under_bf16_autocast():
    torch.manual_seed(3)
    model = HyperbolicAutoencoder(32, latent_dim=16, hidden_dim=64).eval()
    with torch.no_grad():
        model.log_alpha.fill_(0.0)
    h = 3 * torch.randn(64, 32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hidden = model.encoder[0](h)
        assert hidden.dtype == torch.bfloat16  # the MLP does run in bf16
        v = model.encode_tangent(h)
        z = model.encode(h)
        h_hat = model.decode(z)
    assert v.dtype == torch.float32 and z.dtype == torch.float32 and h_hat.dtype == torch.float32
    # expmap0 was evaluated in float32 on the (bf16-computed) tangent vector, not in bf16
    assert torch.equal(z, geometry.expmap0(v))
    assert float(_manifold_residual(z, 1.0).max()) < 1e-6
    bf16_residual = _manifold_residual(geometry.expmap0(v).bfloat16().float(), 1.0).max()
    assert float(bf16_residual) > 1e-4  # what bf16 geometry would have given


def test_loss_under_autocast_is_float32_finite_and_close_to_float32():
    torch.manual_seed(4)
    model = HyperbolicAutoencoder(32, latent_dim=16, hidden_dim=64, dropout=0.0)
    hp, hc = torch.randn(64, 32), torch.randn(64, 32)
    model.fit_normalizer(torch.cat([hp, hc]))
    ref = hae_loss(model, hp, hc)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        terms = hae_loss(model, hp, hc)
    for name, value in terms.items():
        assert value.dtype == torch.float32 and torch.isfinite(value), name
        assert float(value.detach()) == pytest.approx(float(ref[name].detach()), rel=0.05, abs=1e-3), name
    terms["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@torch.no_grad()
def test_bf16_weights_still_give_float32_points():
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32).eval().to(torch.bfloat16)
    z = model.encode(torch.randn(8, 16))
    assert z.dtype == torch.float32 and float(_manifold_residual(z, 1.0).max()) < 1e-6
    assert model.decode(z).dtype == torch.float32


@torch.no_grad()
def test_hae_loss_terms_match_their_definitions():
    torch.manual_seed(5)
    model = HyperbolicAutoencoder(16, latent_dim=8, hidden_dim=32).eval()
    hp, hc = torch.randn(20, 16), torch.randn(20, 16)
    cfg = HAEConfig(lambda_dist=0.3, gamma_entail=2.0, norm_weight=0.5, norm_min_radius=0.3, norm_radius=1.0)
    terms = hae_loss(model, hp, hc, cfg)
    zp, zc = model.encode(hp), model.encode(hc)
    recon = torch.cat([model.normalize(model.decode(zp)) - model.normalize(hp),
                       model.normalize(model.decode(zc)) - model.normalize(hc)]).pow(2).mean()  # fmt: skip
    assert float(terms["recon"]) == pytest.approx(float(recon), rel=1e-4)
    assert float(terms["dist"]) == pytest.approx(float(geometry.dist(zp, zc).mean()), rel=1e-4)
    assert float(terms["entail"]) == pytest.approx(
        float(geometry.entailment_loss(zp, zc)), rel=1e-4, abs=1e-6
    )
    r = geometry.dist0(torch.cat([zp, zc]))
    assert float(terms["norm"]) == pytest.approx(float(latent_norm_loss(r, 0.3, 1.0)), rel=1e-4)
    total = terms["recon"] + 0.3 * terms["dist"] + 2.0 * terms["entail"] + 0.5 * terms["norm"]
    assert float(terms["total"]) == pytest.approx(float(total), rel=1e-6)
    assert float(terms["norm"]) > 0  # initial radii are below norm_min_radius=0.3


@torch.no_grad()
def test_latent_norm_loss_is_a_band_hinge():
    r = torch.tensor([0.1, 0.5, 1.0, 3.0])
    assert float(latent_norm_loss(r, 0.0, 2.0)) == pytest.approx(1.0 / 4)
    assert float(latent_norm_loss(r, 0.5, 2.0)) == pytest.approx((0.16 + 1.0) / 4)
    assert float(latent_norm_loss(torch.tensor([0.5, 1.5]), 0.2, 2.0)) == 0.0


def test_nonfinite_encoder_output_gives_nan_terms_not_an_exception():
    model = HyperbolicAutoencoder(8, latent_dim=4, hidden_dim=16)
    with torch.no_grad():
        model.encoder[3].bias.fill_(float("nan"))
    terms = hae_loss(model, torch.randn(4, 8), torch.randn(4, 8))
    assert set(terms) == {"recon", "dist", "entail", "norm", "contrast", "total"}
    assert not torch.isfinite(terms["total"])


def test_contrastive_term_ranks_a_parents_own_children_first():
    """The contrastive parent-child term (HAEConfig.contrast_weight): low when every parent is nearest its
    own children, high when the children sit nearer another parent; siblings are positives, not negatives."""
    from echo_vla import geometry as G
    from echo_vla.hae.losses import parent_child_contrastive_loss

    g = torch.Generator().manual_seed(0)
    centres = torch.randn(4, 16, generator=g) * 2
    parents = G.expmap0(centres.repeat_interleave(3, dim=0))  # 4 parents, 3 children each
    children = G.expmap0(centres.repeat_interleave(3, dim=0) + 0.05 * torch.randn(12, 16, generator=g))
    same = torch.arange(12)[:, None] // 3 == torch.arange(12)[None, :] // 3
    good = parent_child_contrastive_loss(parents, children, same, temperature=0.1)
    shuffled = children[torch.roll(torch.arange(12), 3)]  # every child moved under the next parent
    bad = parent_child_contrastive_loss(parents, shuffled, same, temperature=0.1)
    assert float(good) < 0.05 and float(bad) > 5.0
    # counting siblings as negatives would charge the well-placed batch ~log(3)
    diag = torch.eye(12, dtype=torch.bool)
    assert float(parent_child_contrastive_loss(parents, children, diag, temperature=0.1)) > 0.9
