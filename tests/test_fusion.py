"""Fusion modules (Sec. 3.3-3.4, App. C.2, D.2): slot layout, Eq. 7-9, gate and alpha ranges."""

from __future__ import annotations

import pytest
import torch

from echo_vla import geometry
from echo_vla.fusion import (
    EchoConfig,
    FusionGate,
    MemoryAlignment,
    ResidualInjector,
    ShortTermBuffer,
    gate_mix,
    injection_strength,
    synthesis_weight,
    tangent_mean,
)


def lorentz(n: int, *shape: int, scale: float = 0.5) -> torch.Tensor:
    return geometry.expmap0(torch.randn(*shape, n) * scale)


def test_alignment_shapes_heads_and_masking():
    torch.manual_seed(0)
    att = MemoryAlignment(512, 8)
    assert att.head_dim == 64
    q, mem = torch.randn(2, 512), torch.randn(2, 5, 512)  # K_ret = 4 plus one synthesised/null slot
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[1, 2:4] = False
    z_mem, w = att(q, mem, valid)
    assert z_mem.shape == (2, 512) and w.shape == (2, 5)
    assert torch.allclose(w.sum(1), torch.ones(2), atol=1e-5)
    assert float(w[1, 2:4].detach().abs().max()) == 0.0
    # identity value/output projections: each head averages its 64 coordinates of the slots, so identical
    # slots give back exactly that slot, and one valid slot is returned as is
    same = torch.randn(2, 1, 512).expand(2, 5, 512)
    assert torch.allclose(att(q, same)[0], same[:, 0], atol=1e-5)
    only = torch.zeros(2, 5, dtype=torch.bool)
    only[:, 3] = True
    assert torch.allclose(att(q, mem, only)[0], mem[:, 3], atol=1e-5)
    with pytest.raises(ValueError, match="at least one valid"):
        att(q, mem, torch.zeros(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError):
        att(torch.randn(2, 256), mem)


def test_short_term_buffer_is_the_tangent_mean_and_bounded():
    z = lorentz(16, 6, 1)
    buf = ShortTermBuffer(max_len=4)
    with pytest.raises(ValueError, match="empty"):
        buf.mean()
    for i in range(6):
        buf.push(z[i])
    assert len(buf) == 4  # oldest two dropped
    expected = geometry.logmap0(z[2:, 0]).mean(0, keepdim=True)
    assert torch.allclose(buf.mean(), expected, atol=1e-6)
    buf.reset()
    assert len(buf) == 0
    masked = tangent_mean(z.transpose(0, 1), mask=torch.tensor([[True, False, False, False, False, True]]))
    assert torch.allclose(masked, (geometry.logmap0(z[0]) + geometry.logmap0(z[5])) / 2, atol=1e-6)


def test_gate_is_in_unit_interval_and_mixes():
    gate = FusionGate(512, 64)
    with torch.no_grad():
        gate.net[2].weight.normal_(0, 5.0)  # push the logits far out on both sides
    zs, zm = torch.randn(64, 512) * 10, torch.randn(64, 512) * 10
    beta = gate(zs, zm).detach()
    assert beta.shape == (64, 1)
    assert float(beta.min()) >= 0.0 and float(beta.max()) <= 1.0
    assert torch.allclose(gate_mix(torch.ones(64, 1), zs, zm), zs)
    assert torch.allclose(gate_mix(torch.zeros(64, 1), zs, zm), zm)
    assert torch.allclose(gate_mix(torch.full((64, 1), 0.25), zs, zm), 0.25 * zs + 0.75 * zm)
    assert torch.allclose(FusionGate(512)(zs, zm), torch.full((64, 1), 0.5), atol=0.05)  # starts balanced


def test_alpha_range_and_zero_initialised_injection():
    s = torch.tensor([-0.5, 0.0, 0.3, 1.0, 2.0])
    a = injection_strength(s, 0.03)
    assert float(a.min()) == 0.0 and abs(float(a.max()) - 0.03) < 1e-7
    assert torch.allclose(a[2], torch.tensor(0.009))
    inj = ResidualInjector(32, 16, alpha_0=0.03)
    v, h = torch.randn(5, 32), torch.randn(5, 32)
    res, alpha = (t.detach() for t in inj(v, h, torch.rand(5)))
    assert res.shape == (5, 1, 16) and float(res.abs().max()) == 0.0  # proj zero-initialised
    assert float(alpha.max()) <= 0.03
    with torch.no_grad():
        inj.proj.weight.normal_()
    res, alpha = (t.detach() for t in inj(v, h, torch.tensor([0.0, 0.5, 1.0, 1.0, 1.0])))
    assert float(res[0].abs().max()) == 0.0  # alpha_t = 0: no injection at all (no bias)
    assert torch.allclose(res[2, 0], inj.proj.weight @ (0.03 * (v[2] - h[2])), atol=1e-5)
    with pytest.raises(ValueError):
        ResidualInjector(4, 4, alpha_0=1.5)


def test_synthesis_weight():
    assert torch.allclose(synthesis_weight(torch.tensor(0.5), torch.tensor(0.5)), torch.tensor(0.5))
    assert float(synthesis_weight(torch.tensor(1.0), torch.tensor(0.0))) == 0.0
    r = synthesis_weight(torch.rand(100), torch.rand(100))
    assert float(r.min()) >= 0.0 and float(r.max()) <= 1.0


def test_config_variants_and_validation():
    assert EchoConfig().alpha_0 == 0.03 and EchoConfig().beam_width == 3 and EchoConfig().heads == 8
    assert EchoConfig(variant="echo").consolidates and not EchoConfig(variant="cone_tree").consolidates
    assert not EchoConfig(variant="short_term").uses_retrieval and EchoConfig(variant="flat_knn").uses_retrieval
    assert EchoConfig(variant="flat_knn").retriever_kind == "euclidean"
    with pytest.raises(ValueError, match="unknown ECHO variant"):
        EchoConfig(variant="nope")
    with pytest.raises(ValueError, match="alpha_0"):
        EchoConfig(alpha_0=2.0)
    assert EchoConfig.from_dict(EchoConfig(k_ret=2).to_dict()).k_ret == 2
    assert EchoConfig().max_leaves is None and EchoConfig.from_dict(EchoConfig(max_leaves=6).to_dict()).max_leaves == 6
    with pytest.raises(ValueError, match="max_leaves"):
        EchoConfig(max_leaves=0)
