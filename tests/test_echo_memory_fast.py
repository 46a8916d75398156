"""EchoMemory's one-query numpy backend (``backends.NumpyStep``) gives the torch pathway's numbers, runs exactly
where it applies, and follows parameter changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla import geometry
from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.fusion.backends import NumpyStep
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable, MemoryEntry

D, DE = 32, 16


@pytest.fixture(scope="module")
def world():
    torch.manual_seed(0)
    hae = HyperbolicAutoencoder(D, latent_dim=64, hidden_dim=48, dropout=0.1).eval()
    with torch.no_grad():
        hae.log_alpha.fill_(0.0)  # alpha = 1: memories spread well away from the origin
    states = torch.randn(600, D) * 2.0 + 3.0  # a mean far from 0 exercises the normaliser
    hae.fit_normalizer(states)
    with torch.no_grad():
        z = hae.encode(states)
    entries = [MemoryEntry(z=z[i], instruction="t", subgoal=f"g{i % 7}", actions=torch.zeros(2, 3),
                           episode_id=f"ep{i % 5}") for i in range(len(z))]
    return hae, ConeTree.build(EntryTable.from_entries(entries)), states


def pair(world, variant="echo", **kw):
    """Two pathways with the same (randomised, 'trained') weights: numpy path on, and off."""
    hae, tree, _ = world
    memory = None if variant in ("short_term", "vanilla") else tree
    fast = EchoMemory(hae, DE, memory=memory, config=EchoConfig(variant=variant, latent_dim=64, **kw)).eval()
    with torch.no_grad():
        for p in fast.pathway_parameters():
            p.add_(0.05 * torch.randn_like(p))
        fast.injector.proj.weight.normal_(0, 0.5)
    ref = EchoMemory(hae, DE, memory=memory, config=fast.config).eval()
    ref.load_state_dict(fast.state_dict())
    ref.fast_inference = False
    return fast, ref


def queries(world, n=12, seed=1):
    _, _, states = world
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        h = torch.randn(1, 6, D, generator=g)
        h[0, -1] = states[(37 * i) % len(states)] + 0.3 * torch.randn(D, generator=g)
        out.append(h)
    return out, torch.ones(1, 6, dtype=torch.bool), torch.randn(1, 4, DE, generator=g)


def assert_same(fast, ref, world, n=12):
    hs, mask, suffix = queries(world, n)
    fast.reset("t", episode_id="ep1")
    ref.reset("t", episode_id="ep1")
    with torch.no_grad():
        for h in hs:
            a, b = fast.residual(h, mask, suffix), ref.residual(h, mask, suffix)
            assert a.shape == b.shape == (1, 1, DE) and a.dtype == b.dtype
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), float((a - b).abs().max())
            assert float(b.abs().max()) > 1e-4  # the comparison is about a residual that is not zero
            ta, tb = fast.last_trace, ref.last_trace
            assert set(ta) == set(tb)
            assert ta.get("ids") == tb.get("ids") and ta["buffer"] == tb["buffer"]
            for k in ("s_t", "alpha_t", "beta"):
                assert ta[k] == pytest.approx(tb[k], rel=1e-4, abs=1e-6), k  # all three lie in [0, 1]
            if "attention" in tb:
                assert np.allclose(ta["attention"], tb["attention"], atol=1e-6)
                assert np.allclose(ta["scores"], tb["scores"], atol=1e-6)
    assert torch.allclose(fast.buffer.mean(), ref.buffer.mean(), atol=1e-6)


@pytest.mark.parametrize("variant,kw", [("echo", {}), ("cone_tree", {"synthesis": False}), ("hyperbolic_knn", {}),
                                        ("flat_knn", {}), ("short_term", {}), ("echo", {"k_ret": 1}),
                                        ("hyperbolic_knn", {"exclude_same_episode": True, "k_ret": 3})])
def test_numpy_path_matches_torch_pathway(world, variant, kw, monkeypatch):
    fast, ref = pair(world, variant, **kw)
    calls = []
    orig = NumpyStep.encode
    monkeypatch.setattr(NumpyStep, "encode", lambda self, *a: calls.append(self.w) or orig(self, *a))
    assert_same(fast, ref, world)
    # the fast one took the numpy path, the reference never
    assert calls and all(c is fast._np_cache[1].w for c in calls) and ref._np_cache is None


def test_torch_pathway_where_numpy_path_does_not_apply(world, monkeypatch):
    fast, _ = pair(world)
    hs, mask, suffix = queries(world, 2)
    calls = []
    orig = NumpyStep.encode
    monkeypatch.setattr(NumpyStep, "encode", lambda self, *a: calls.append(1) or orig(self, *a))
    fast.reset("t")
    fast.residual(hs[0], mask, suffix)  # autograd on
    with torch.no_grad():
        fast.train()  # dropout
        fast.residual(hs[0], mask, suffix)
        fast.eval()
        fast.residual(torch.cat(hs), mask.expand(2, -1), suffix.expand(2, -1, -1))  # a batch
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fast.residual(hs[0], mask, suffix)
    assert not calls
    with torch.no_grad():
        fast.residual(hs[0], mask, suffix)
    assert calls == [1]
    hae = fast.hae
    assert hae.train().inference_arrays() is None
    assert hae.eval().inference_arrays() is not None


def test_numpy_path_follows_parameter_changes(world):
    hae, tree, states = world
    own = HyperbolicAutoencoder(D, latent_dim=64, hidden_dim=48).eval()
    own.load_state_dict(hae.state_dict())
    fast, ref = pair((own, tree, states))
    assert_same(fast, ref, (own, tree, states), n=3)
    first = own.inference_arrays()
    with torch.no_grad():  # in place, as an optimiser or load_state_dict does: the folded weights follow
        own.encoder[0].weight.mul_(1.5)
        own.input_scale.mul_(0.7)
        own.decoder[3].bias.add_(0.2)
        fast.alignment.attn.in_proj_weight.add_(0.01 * torch.randn_like(fast.alignment.attn.in_proj_weight))
        fast.gate.net[0].weight.mul_(2.0)
    ref.load_state_dict(fast.state_dict())
    assert own.inference_arrays() is not first
    assert_same(fast, ref, (own, tree, states), n=3)
    # a replaced module (the serving layer shares a prototype's modules this way)
    other, _ = pair((own, tree, states))
    fast.gate = other.gate
    ref.load_state_dict(fast.state_dict())
    assert_same(fast, ref, (own, tree, states), n=3)


def test_numpy_encoder_and_decoder_match_the_modules(world):
    hae, _, states = world
    arrays = hae.inference_arrays()
    h = states[:5] + 0.5 * torch.randn(5, D)
    with torch.no_grad():
        z, v = hae.encode(h), geometry.logmap0(hae.encode(h))
        ref_h = hae.decode_tangent(v)
    for i in range(5):  # one row, as the step uses it
        zi = hae.encode_np(h[i].numpy(), arrays)
        assert np.allclose(zi, z[i].numpy(), rtol=2e-5, atol=1e-5)
        assert float(geometry.inner(torch.from_numpy(zi), torch.from_numpy(zi))) == pytest.approx(-1.0, rel=1e-3)
        assert np.allclose(hae.decode_tangent_np(v[i].numpy(), arrays), ref_h[i].numpy(), rtol=1e-5, atol=1e-5)
    assert np.allclose(hae.encode_np(h.numpy(), arrays), z.numpy(), rtol=2e-5, atol=1e-5)  # and a batch


def test_non_finite_state_is_rejected_on_both_paths(world):
    fast, ref = pair(world)
    hs, mask, suffix = queries(world, 1)
    bad = hs[0].clone()
    bad[0, -1, 3] = float("nan")
    for e in (fast, ref):
        e.reset("t")
        with torch.no_grad(), pytest.raises(ValueError, match="NaN or Inf"):
            e.residual(bad, mask, suffix)
        assert len(e.buffer) == 0
