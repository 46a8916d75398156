"""The step's unchecked hot-path math (echo_vla.fusion._fast) agrees with echo_vla.geometry and
nn.MultiheadAttention, and EchoMemory.fuse agrees with the pathway assembled from the checked public parts."""

from __future__ import annotations

import pytest
import torch

from echo_vla import geometry
from echo_vla.fusion import EchoConfig, EchoMemory, MemoryAlignment, ShortTermBuffer, _fast, synthesis_weight
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable, synthesize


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
    assert torch.allclose(_fast.logmap0(x, c), geometry.logmap0(x, c=c), rtol=1e-6, atol=1e-6)
    assert torch.allclose(_fast.expmap0(v, c), geometry.expmap0(v, c=c), rtol=1e-6, atol=1e-6)
    assert torch.allclose(_fast.dist(x, y, c), geometry.dist(x, y, c=c), rtol=1e-5, atol=1e-6)
    assert torch.allclose(_fast.similarity(x, y, c), geometry.similarity(x, y, c=c), rtol=1e-5, atol=1e-6)
    # broadcasting one query against several memories, as the step does
    d = _fast.dist(x[:8].unsqueeze(1), y[:24].view(8, 3, 513), c)
    assert torch.allclose(d, geometry.dist(x[:8].unsqueeze(1).expand(8, 3, 513), y[:24].view(8, 3, 513), c=c),
                          rtol=1e-5, atol=1e-6)
    assert float(_fast.dist(x, x, c).abs().max()) == 0.0


@pytest.mark.parametrize("c", [1.0, 0.5])
@pytest.mark.parametrize("scale", [1e-6, 0.05, 0.5, 3.0])
def test_geodesic_closed_form_agrees_with_exp_log(c, scale):
    """The closed form is the point Exp_x(rho Log_x(y)) of Eq. (6): checked against geometry.geodesic in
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
    got = _fast.geodesic(x, y, rho, c)
    truth = geometry.geodesic(x.double(), y.double(), rho.double(), c=c)
    err = geometry.dist(got.double(), truth, c=c)
    mid = radius <= 6.0
    assert float(err[mid].max()) < 1e-3 and float(err.max()) < 0.5  # float32 points at radius 9: ~1e-4 coords
    assert torch.allclose(_fast.logmap0(got[mid].double(), c), geometry.logmap0(truth[mid], c=c), rtol=1e-4,
                          atol=1e-4)
    near = radius <= 3.0  # where float32 Exp/Log is still accurate
    ref32 = geometry.geodesic(x[near], y[near], rho[near], c=c)
    assert torch.allclose(_fast.logmap0(got[near], c), geometry.logmap0(ref32, c=c), rtol=1e-4, atol=1e-4)
    assert torch.allclose(_fast.geodesic(x, y, rho, c, d=geometry.dist(x, y, c=c)), got, rtol=1e-6, atol=1e-6)
    # on the manifold (time coordinate from the space part), and rho = 0 / 1 give the end points
    assert torch.equal(got, geometry.project(got, c=c))
    assert float(geometry.dist(got[0], x[0], c=c)) < 1e-3 and float(geometry.dist(got[1], y[1], c=c)) < 1e-3
    if c == 1.0:  # memory.synthesize (at its default curvature 1) is the same Eq. (6)
        s_i, s_j = torch.rand(32), torch.rand(32)
        mem = synthesize(x[near], x[near], y[near], s_i[near], s_j[near])
        syn = _fast.geodesic(x[near], y[near], synthesis_weight(s_i, s_j)[near], c)
        assert float(geometry.dist(syn, mem).max()) < 1e-3


def test_geodesic_is_finite_for_far_apart_points():
    x = at_radius(512, 4, 10.0)
    y = geometry.project(-x)  # opposite directions: d_L = 20
    g = _fast.geodesic(x, y, torch.full((4,), 0.25), 1.0, d=torch.full((4,), 100.0))  # sinh(100) overflows
    assert bool(torch.isfinite(g).all())
    g = _fast.geodesic(x, y, torch.full((4,), 0.25), 1.0)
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
    out, w = _fast.attend(att.attn, q, mem, valid)
    assert torch.allclose(out, ref_out, rtol=1e-4, atol=1e-5)
    assert torch.allclose(w, ref_w, rtol=1e-5, atol=1e-6)
    assert float(w[-1, 0]) == 0.0
    out_all, w_all = _fast.attend(att.attn, q, mem, None)
    assert torch.allclose(out_all, att(q, mem)[0], rtol=1e-4, atol=1e-5)
    # differentiable: training through the pathway reaches the attention's parameters
    _fast.attend(att.attn, q, mem, valid)[0].sum().backward()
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
    """The pathway of Sec. 3.3-3.4 from the checked public parts (geometry, memory.synthesize, the modules)."""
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
    assert float(residual.abs().max()) > 0
    assert torch.allclose(out.residual, residual, rtol=1e-4, atol=1e-6)
    for a, b in ((out.alpha_t, alpha), (out.beta, beta), (out.s_t, s_t), (out.attention, attn)):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    # memory_slots (public) gives the reference layout
    slots, _ = echo.memory_slots(z, found.z, found.valid)
    assert torch.equal(slots[2, -1], echo.null_slot.detach())
