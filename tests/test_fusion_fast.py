"""The step's unchecked kernels (echo_vla.geometry.kernels, the backends' attention) agree with the checked
echo_vla.geometry and nn.MultiheadAttention, and EchoMemory.fuse agrees with the pathway assembled from the
checked public parts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla import geometry
from echo_vla.fusion import EchoConfig, EchoMemory, MemoryAlignment, ShortTermBuffer, synthesis_weight
from echo_vla.fusion.backends import attend
from echo_vla.fusion.modules import synthesis_weight_np
from echo_vla.geometry import kernels
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable


def points(n: int, *shape: int, scale: float, c: float = 1.0) -> torch.Tensor:
    return geometry.expmap0(torch.randn(*shape, n) * scale, c=c)


def at_radius(n: int, count: int, radius: torch.Tensor | float, c: float = 1.0) -> torch.Tensor:
    """Points at tangent norm ``radius`` from the origin (the HAE keeps sqrt(c) |v| below 10)."""
    v = torch.nn.functional.normalize(torch.randn(count, n), dim=-1) * torch.as_tensor(radius).reshape(-1, 1)
    return geometry.expmap0(v / c**0.5, c=c)


@pytest.mark.parametrize("c", [1.0, 0.5, 2.0])
@pytest.mark.parametrize("scale", [0.01, 0.3, 3.0])
def test_maps_and_distances_agree_with_geometry(c, scale):
    torch.manual_seed(0)
    x, y = points(512, 64, scale=scale, c=c), points(512, 64, scale=scale, c=c)
    v = torch.randn(64, 512) * scale
    assert torch.allclose(kernels.logmap0(x, c), geometry.logmap0(x, c=c), rtol=1e-6, atol=1e-6)
    assert torch.allclose(kernels.expmap0(v, c), geometry.expmap0(v, c=c), rtol=1e-6, atol=1e-6)
    assert torch.allclose(kernels.dist(x, y, c), geometry.dist(x, y, c=c), rtol=1e-5, atol=1e-6)
    assert np.allclose(kernels.np_dist(x.numpy(), y.numpy(), c), geometry.dist(x, y, c=c).numpy(), rtol=1e-5,
                       atol=1e-5)
    assert torch.allclose(torch.from_numpy(kernels.np_logmap0(x.numpy(), c)), geometry.logmap0(x, c=c), rtol=1e-5,
                          atol=1e-6)
    # broadcasting one query against several memories, as the step does
    d = kernels.dist(x[:8].unsqueeze(1), y[:24].view(8, 3, 513), c)
    assert torch.allclose(d, geometry.dist(x[:8].unsqueeze(1).expand(8, 3, 513), y[:24].view(8, 3, 513), c=c),
                          rtol=1e-5, atol=1e-6)
    assert float(kernels.dist(x, x, c).abs().max()) == 0.0


@pytest.mark.parametrize("c", [1.0, 0.5])
@pytest.mark.parametrize("scale", [1e-6, 0.05, 0.5, 3.0])
def test_geodesic_closed_form_agrees_with_exp_log(c, scale):
    """The closed form is the point Exp_x(rho Log_x(y)) of Eq. (6): checked against the exp/log composition in
    float64 out to the HAE's radius cap, and against its float32 result where that one is accurate.

    (Far from the origin the float32 Log/Exp route loses the point: at tangent radius 6 it lands several
    units away from it, while the closed form stays within 1e-3.)
    """
    torch.manual_seed(1)
    radius = torch.linspace(0.0, 9.0, 32)
    vx = torch.nn.functional.normalize(torch.randn(32, 512), dim=-1) * radius[:, None]
    x = geometry.expmap0(vx / c**0.5, c=c)
    y = geometry.expmap0((vx + torch.randn(32, 512) * scale / 512**0.5) / c**0.5, c=c)
    rho = torch.rand(32)
    rho[:3] = torch.tensor([0.0, 1.0, 0.5])
    got = kernels.geodesic(x, y, rho, c)
    def exp_log(a, b, r):
        return geometry.expmap(a, r.unsqueeze(-1) * geometry.logmap(a, b, c=c), c=c)

    truth = exp_log(x.double(), y.double(), rho.double())
    err = geometry.dist(got.double(), truth, c=c)
    mid = radius <= 6.0
    assert float(err[mid].max()) < 1e-3 and float(err.max()) < 0.5  # float32 points at radius 9: ~1e-4 coords
    assert torch.allclose(kernels.logmap0(got[mid].double(), c), geometry.logmap0(truth[mid], c=c), rtol=1e-4,
                          atol=1e-4)
    near = radius <= 3.0  # where float32 Exp/Log is still accurate
    ref32 = exp_log(x[near], y[near], rho[near])
    assert torch.allclose(kernels.logmap0(got[near], c), geometry.logmap0(ref32, c=c), rtol=1e-4, atol=1e-4)
    assert torch.allclose(kernels.geodesic(x, y, rho, c, d=geometry.dist(x, y, c=c)), got, rtol=1e-6, atol=1e-6)
    # on the manifold (time coordinate from the space part), and rho = 0 / 1 give the end points
    assert torch.equal(got, geometry.project(got, c=c))
    assert float(geometry.dist(got[0], x[0], c=c)) < 1e-3 and float(geometry.dist(got[1], y[1], c=c)) < 1e-3
    # the checked public function is the same closed form, the numpy one agrees with it
    assert torch.allclose(geometry.geodesic(x, y, rho, c=c), got, rtol=1e-6, atol=1e-6)
    for i in (2, 10, 20):
        d = float(geometry.dist(x[i], y[i], c=c))
        g_np = kernels.np_geodesic(x[i].numpy(), y[i].numpy(), float(rho[i]), c, d)
        assert float(geometry.dist(torch.from_numpy(g_np), got[i], c=c)) < 1e-3


@pytest.mark.parametrize("si,sj", [(0.7, 0.3), (0.2, 0.6), (0.5, 0.5), (1.0, 0.0), (0.0, 0.0)])
def test_synthesised_memory_lies_on_the_geodesic_at_rho(si, sj):
    """Eq. (6): z_syn at fraction rho = s_j / (s_i + s_j) of the way from z_i to z_j (both backends' rho)."""
    g = torch.Generator().manual_seed(1)
    zi, zj = (geometry.expmap0(torch.randn(64, generator=g) * 0.2) for _ in range(2))
    rho = synthesis_weight(torch.tensor(si), torch.tensor(sj))
    assert float(rho) == pytest.approx(synthesis_weight_np(si, sj), abs=1e-7)
    assert float(rho) == (0.5 if si + sj == 0 else pytest.approx(sj / (si + sj)))
    z = geometry.geodesic(zi, zj, rho)
    d_ij = float(geometry.dist(zi, zj))
    assert float(geometry.dist(zi, z)) == pytest.approx(float(rho) * d_ij, rel=1e-3, abs=1e-4)
    assert float(geometry.dist(z, zj)) == pytest.approx((1 - float(rho)) * d_ij, rel=1e-3, abs=1e-4)
    assert float(geometry.inner(z, z)) == pytest.approx(-1.0, abs=1e-4)  # on the manifold


def test_geodesic_is_finite_for_far_apart_points():
    x = at_radius(512, 4, 10.0)
    y = geometry.project(-x)  # opposite directions: d_L = 20
    g = kernels.geodesic(x, y, torch.full((4,), 0.25), 1.0, d=torch.full((4,), 100.0))  # sinh(100) overflows
    assert bool(torch.isfinite(g).all())
    g = kernels.geodesic(x, y, torch.full((4,), 0.25), 1.0)
    assert torch.allclose(geometry.dist(x.double(), g.double()), geometry.dist(x.double(), y.double()) / 4, rtol=1e-2)


@pytest.mark.parametrize("B,S", [(1, 5), (3, 5), (2, 2)])
def test_attention_matches_multihead_attention(B, S):
    torch.manual_seed(2)
    att = MemoryAlignment(512, 8)
    with torch.no_grad():  # trained weights, not the identity initialisation
        for p in att.parameters():
            p.normal_(0, 0.05)
    q, mem = torch.randn(B, 512), torch.randn(B, S, 512)
    valid = torch.ones(B, S, dtype=torch.bool)
    valid[-1, 0] = False
    ref_out, ref_w = att(q, mem, valid)
    out, w = attend(att.attn, q, mem, valid)
    assert torch.allclose(out, ref_out, rtol=1e-4, atol=1e-5)
    assert torch.allclose(w, ref_w, rtol=1e-5, atol=1e-6)
    assert float(w[-1, 0].detach()) == 0.0
    out_all, w_all = attend(att.attn, q, mem, None)
    assert torch.allclose(out_all, att(q, mem)[0], rtol=1e-4, atol=1e-5)
    # differentiable: training through the pathway reaches the attention's parameters
    attend(att.attn, q, mem, valid)[0].sum().backward()
    assert att.attn.in_proj_weight.grad is not None and float(att.attn.in_proj_weight.grad.abs().sum()) > 0


def test_buffer_ring_is_the_tangent_mean_and_restores_items():
    z = points(16, 10, 2, scale=0.7)
    buf = ShortTermBuffer(max_len=4)
    for i in range(10):
        buf.push(z[i])
        lo = max(0, i - 3)
        assert torch.allclose(buf.mean(), geometry.logmap0(z[lo : i + 1]).mean(0), atol=1e-6)
    # the serving layer restores a snapshot of the points: the mean follows them
    snap = list(buf._items)
    buf.push(z[0])
    buf._items = snap
    assert len(buf) == 4 and torch.allclose(buf.mean(), geometry.logmap0(z[6:]).mean(0), atol=1e-6)
    with pytest.raises(ValueError, match="NaN"):
        buf.push(torch.full((2, 17), float("nan")))
    with pytest.raises(ValueError, match="buffer holds"):
        buf.push(z[0, :1])


def reference_fuse(echo: EchoMemory, h_last, z, z_short, mem_z, valid):
    """The pathway of Sec. 3.3-3.4 from the checked public parts (geometry, synthesis_weight, the modules)."""
    c = echo.c
    q = geometry.logmap0(z, c=c)
    slots = geometry.logmap0(mem_z, c=c)
    s1, s2 = geometry.similarity(z, mem_z[:, 0], c=c), geometry.similarity(z, mem_z[:, 1], c=c)
    syn = geometry.logmap0(geometry.geodesic(mem_z[:, 0], mem_z[:, 1], synthesis_weight(s1, s2), c=c), c=c)
    extra = torch.where((valid[:, 0] & valid[:, 1]).unsqueeze(-1), syn, echo.null_slot.expand(len(z), -1))
    slots = torch.cat([slots, extra.unsqueeze(1)], 1)
    z_mem, attn = echo.alignment(q, slots, torch.cat([valid, torch.ones(len(z), 1, dtype=torch.bool)], 1))
    beta = echo.gate(z_short, z_mem)
    v_prior = echo.hae.decode_tangent(beta * z_short + (1 - beta) * z_mem)
    s_t = torch.where(valid[:, 0], s1, torch.zeros(len(z)))
    residual, alpha = echo.injector(v_prior, h_last, s_t)
    return residual, alpha, beta.reshape(-1), s_t, attn


@pytest.mark.parametrize("c", [1.0, 0.5])
def test_fuse_agrees_with_the_checked_reference(c):
    torch.manual_seed(3)
    D = 24
    hae = HyperbolicAutoencoder(D, latent_dim=512, hidden_dim=64, dropout=0.0, c=c).eval()
    with torch.no_grad():
        hae.log_alpha.fill_(0.0)
        tree = ConeTree.build(EntryTable.from_arrays(hae.encode(torch.randn(200, D) * 2).numpy()))
    echo = EchoMemory(hae, 8, memory=tree, config=EchoConfig(variant="echo"))
    with torch.no_grad():
        for p in echo.pathway_parameters():
            p.add_(torch.randn_like(p) * 0.05)
    h_last = torch.randn(3, D) * 2
    z = hae.encode(h_last).detach()
    found = echo.retrieve(z)
    found.valid[2, 1:] = False  # a row with a single hit keeps the null slot
    z_short = geometry.logmap0(z, c=c) * 0.5
    out = echo.fuse(h_last, z, z_short, found.z, found.valid)
    residual, alpha, beta, s_t, attn = reference_fuse(echo, h_last, z, z_short, found.z, found.valid)
    assert float(residual.detach().abs().max()) > 0
    assert torch.allclose(out.residual, residual, rtol=1e-4, atol=1e-6)
    for a, b in ((out.alpha_t, alpha), (out.beta, beta), (out.s_t, s_t), (out.attention, attn)):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    # memory_slots (public) gives the reference layout
    slots, _ = echo.memory_slots(z, found.z, found.valid)
    assert torch.equal(slots[2, -1], echo.null_slot.detach())
