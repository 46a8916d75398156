"""EchoMemory: every Table 3 variant, zero-init identity, exact detach, one lookup per chunk, slot layout,
traces, and the episode life cycle against a MemoryBank."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla.fusion import VARIANTS, EchoConfig, EchoMemory
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable, MemoryEntry
from echo_vla.policies import TinyPi0, TinyPi0Adapter, TinyPi0Config
from echo_vla.policies.text import pad_token_rows

D, E = 32, 16


class FixedText:
    dim = 384

    def encode(self, instructions):
        g = torch.Generator().manual_seed(7)
        return pad_token_rows([torch.randn(4, self.dim, generator=g) for _ in instructions], self.dim)


@pytest.fixture(scope="module")
def world():
    torch.manual_seed(0)
    cfg = TinyPi0Config(state_dim=5, action_dim=2, chunk_size=4, width=D, depth=1, heads=4, expert_width=E,
                        expert_depth=1, expert_heads=2)
    policy = TinyPi0(cfg, text_encoder=FixedText()).eval()
    hae = HyperbolicAutoencoder(D, latent_dim=512, hidden_dim=64, dropout=0.0).eval()
    with torch.no_grad():
        z = hae.encode(torch.randn(120, D) * 3)
    entries = [MemoryEntry(z=z[i], instruction="t", subgoal=f"g{i % 4}", episode_id=f"ep{i % 12}",
                           actions=torch.zeros(4, 2)) for i in range(120)]
    tree = ConeTree.build(EntryTable.from_entries(entries))
    return policy, hae, tree


def make(world, variant: str, **kw) -> EchoMemory:
    _, hae, tree = world
    mem = None if variant in ("vanilla", "short_term") else tree
    return EchoMemory(hae, E, memory=mem, config=EchoConfig(variant=variant, **kw))


def obs_batch(policy, B=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    tokens, mask = policy.encode_instructions(["t"] * B)
    return torch.randn(B, 5, generator=g), tokens, mask, torch.randn(B, 4, 2, generator=g)


@pytest.mark.parametrize("variant", VARIANTS)
def test_zero_init_identity_and_exact_detach(world, variant):
    policy = world[0]
    state, tokens, mask, noise = obs_batch(policy)
    before = policy.sample_actions(state, tokens, mask, noise=noise)
    echo = make(world, variant)
    echo.reset("t")
    adapter = TinyPi0Adapter().attach(policy, echo)
    with_echo = policy.sample_actions(state, tokens, mask, noise=noise)
    assert torch.equal(with_echo, before)  # proj is zero: bit-identical actions
    assert len(echo.traces) == 1  # one lookup for the chunk's ten denoising steps
    # trained (non-zero) proj changes the actions of every variant except vanilla
    with torch.no_grad():
        echo.injector.proj.weight.normal_(0, 50.0)
    changed = policy.sample_actions(state, tokens, mask, noise=noise)
    assert torch.equal(changed, before) == (variant == "vanilla")
    adapter.detach()
    assert torch.equal(policy.sample_actions(state, tokens, mask, noise=noise), before)


@pytest.mark.parametrize("variant", ["flat_knn", "hyperbolic_knn", "cone_tree", "echo"])
def test_retrieval_trace_ranges_and_slots(world, variant):
    policy, hae, tree = world
    echo = make(world, variant, k_ret=4)
    echo.reset("t")
    state, tokens, mask, _ = obs_batch(policy, seed=1)
    h, hm = TinyPi0.embed_prefix(policy, state, tokens, mask)
    out = echo.step(h, hm, torch.zeros(1, 5, E))
    assert out.shape == (1, 5, E)
    tr = echo.last_trace
    assert len(tr["ids"]) == 4 and len(tr["attention"]) == 5  # K_ret + 1 slots
    assert 0.0 <= tr["beta"] <= 1.0 and 0.0 <= tr["alpha_t"] <= 0.03 + 1e-9 and 0.0 < tr["s_t"] <= 1.0
    assert abs(tr["alpha_t"] - 0.03 * tr["s_t"]) < 1e-6
    assert set(tr["ms"]) == {"encode", "retrieve", "fuse"}
    # the slot layout: K retrieved tangent vectors, then the synthesised point between the two best
    h_last, z = echo.encode_state(h, hm)
    found = echo.retrieve(z)
    slots, valid = echo.memory_slots(z, found.z, found.valid)
    assert slots.shape == (1, 5, 512) and valid.all()
    from echo_vla import geometry

    assert torch.allclose(slots[:, :4], geometry.logmap0(found.z), atol=1e-5)
    assert not torch.allclose(slots[:, 4], echo.null_slot)
    zi, zj = found.z[:, 0], found.z[:, 1]
    syn = geometry.expmap0(slots[:, 4])
    # the synthesised memory lies on the geodesic between the two best hits
    d = geometry.dist(zi, syn) + geometry.dist(syn, zj) - geometry.dist(zi, zj)
    assert float(d.detach().abs().max()) < 1e-3


def test_null_slot_without_synthesis_and_partial_memory(world):
    _, hae, tree = world
    echo = make(world, "hyperbolic_knn", synthesis=False, k_ret=3)
    z = hae.encode(torch.randn(2, D))
    found = echo.retrieve(z)
    slots, valid = echo.memory_slots(z, found.z, found.valid)
    assert torch.equal(slots[:, 3], echo.null_slot.expand(2, -1))
    # a bank with fewer than K_ret entries: missing slots are masked, never attended
    small = ConeTree.build(EntryTable.from_entries([MemoryEntry(z=z[0].detach())]))
    echo2 = EchoMemory(hae, E, memory=small, config=EchoConfig(variant="cone_tree", k_ret=3))
    f2 = echo2.retrieve(z)
    assert f2.valid.tolist() == [[True, False, False]] * 2
    # a leaf budget reaches the cone-tree search (and one leaf still finds the one memory)
    echo3 = EchoMemory(hae, E, memory=small, config=EchoConfig(variant="cone_tree", k_ret=3, max_leaves=1))
    assert echo3.retrieve(z).valid.tolist() == [[True, False, False]] * 2 and echo3._retriever.max_leaves == 1
    out = echo2.fuse(torch.randn(2, D), z, None, f2.z, f2.valid)
    assert float(out.attention[:, 1:3].detach().abs().max()) == 0.0


def test_short_term_buffer_resets_per_episode(world):
    policy = world[0]
    echo = make(world, "short_term", short_term_len=3)
    echo.reset("t")
    state, tokens, mask, _ = obs_batch(policy)
    h, hm = TinyPi0.embed_prefix(policy, state, tokens, mask)
    for _ in range(5):
        echo.residual(h, hm, torch.zeros(1, 5, E))
    assert len(echo.buffer) == 3 and echo.last_trace["buffer"] == 3 and len(echo.traces) == 5
    echo.reset("u")
    assert len(echo.buffer) == 0 and echo.traces == []


def test_exclude_same_episode(world):
    _, hae, tree = world
    echo = make(world, "hyperbolic_knn", k_ret=4, exclude_same_episode=True)
    q = tree.table.entry(0).z.unsqueeze(0)  # an entry of ep0: its own nearest neighbour
    echo.reset("t", episode_id="ep0")
    found = echo.retrieve(q)
    got = [tree.table.entry(tree.table.index_of(i)).episode_id for i in found.ids[0]]
    assert len(got) == 4 and "ep0" not in got
    echo.reset("t", episode_id="other")
    assert echo.retrieve(q).ids[0][0] == tree.table.entry(0).id


def test_episode_life_cycle_with_a_bank(world, tmp_path):
    from echo_vla.memory.store import MemoryBank

    policy, hae, _ = world
    bank = MemoryBank(tmp_path / "bank", dim=513)
    try:
        echo = EchoMemory(hae, E, memory=bank, config=EchoConfig(variant="echo"))
        state, tokens, mask, _ = obs_batch(policy)
        h, hm = TinyPi0.embed_prefix(policy, state, tokens, mask)
        echo.reset("t", episode_id="good")
        for i in range(3):
            echo.record_transition(h + 0.1 * i, f"sub{i}", np.zeros((4, 2)), h_mask=hm)
        assert bank.counts() == {"pool": 3, "committed": 0, "tree": 0}  # nothing reaches the tree before the check
        summary = echo.end_episode(success=True)
        assert summary["committed"] and summary["consolidated"] and len(bank.tree) == 3
        echo.reset("t", episode_id="bad")
        echo.record_transition(h, "subx", np.zeros((4, 2)), h_mask=hm)
        assert not echo.end_episode(success=False)["committed"]
        assert bank.counts() == {"pool": 0, "committed": 0, "tree": 3}
        # the search now finds the committed memories
        echo.reset("t")
        echo.residual(h, hm, torch.zeros(1, 5, E))
        assert len(echo.last_trace["ids"]) == 3
        # cone_tree commits but does not consolidate
        ct = EchoMemory(hae, E, memory=bank, config=EchoConfig(variant="cone_tree"))
        ct.reset("t", episode_id="later")
        ct.record_transition(h[:, -1], "suby", np.zeros((4, 2)))
        s = ct.end_episode(success=True)
        assert s["committed"] and not s["consolidated"] and bank.counts() == {"pool": 0, "committed": 1, "tree": 3}
    finally:
        bank.close()


def test_save_load_round_trip_and_errors(world, tmp_path):
    _, hae, tree = world
    echo = make(world, "echo")
    with torch.no_grad():
        echo.injector.proj.weight.normal_()
    echo.save(tmp_path / "pathway")
    back = EchoMemory.load(tmp_path / "pathway", hae, memory=tree)
    assert torch.equal(back.injector.proj.weight, echo.injector.proj.weight)
    assert back.config == echo.config
    as_flat = EchoMemory.load(tmp_path / "pathway", hae, memory=tree, variant="flat_knn")
    assert as_flat.variant == "flat_knn"
    with pytest.raises(ValueError, match="not an ECHO"):
        EchoMemory.load(tmp_path, hae)
    with pytest.raises(ValueError, match="retrieves memories"):
        EchoMemory(hae, E, memory=None, config=EchoConfig(variant="cone_tree"))
    with pytest.raises(ValueError, match="latent_dim"):
        EchoMemory(HyperbolicAutoencoder(D, latent_dim=64), E)


def test_equal_capacity_short_term_attends_over_the_buffer(world):
    """short_term_attention: the memory slots are the newest buffered states (newest first), the same
    attention, gate and proj as ECHO run over them, and the offline slots used in training match the online
    buffer exactly."""
    from echo_vla.fusion import short_term_slots

    _, hae, _ = world
    echo = EchoMemory(hae, E, config=EchoConfig(variant="short_term", k_ret=3, short_term_attention=True))
    assert echo.config.attends_buffer and not echo.config.uses_retrieval
    torch.nn.init.normal_(echo.injector.proj.weight, std=0.1)
    echo.reset("t")
    g = torch.Generator().manual_seed(3)
    hs = torch.randn(5, 1, D, generator=g) * 3
    online = []
    with torch.no_grad():
        for t in range(5):
            res = echo.residual(hs[t], None, torch.zeros(1, 2, E))
            slots, valid = echo.buffer_slots(1, 513)
            online.append((slots[0].clone(), valid[0].clone()))
            assert echo.last_trace["attention"] is not None and len(echo.last_trace["attention"]) == 4
            assert float(res.abs().sum()) > 0
        z = hae.encode(hs[:, 0]).float()
    # newest first: slot 0 is the current state, slot 1 the previous one
    torch.testing.assert_close(online[4][0][0], z[4], atol=1e-5, rtol=0)
    torch.testing.assert_close(online[4][0][1], z[3], atol=1e-5, rtol=0)
    assert online[0][1].tolist() == [True, False, False] and online[4][1].tolist() == [True, True, True]
    off, off_valid = short_term_slots(z, torch.zeros(5, dtype=torch.long), torch.arange(5) * 4, 4, 64, 3)
    for t in range(5):
        assert off_valid[t].tolist() == online[t][1].tolist()
        torch.testing.assert_close(off[t][off_valid[t]], online[t][0][online[t][1]], atol=1e-5, rtol=0)
    # the Table 3 short-term variant (no attention) ignores the buffer slots entirely
    plain = EchoMemory(hae, E, config=EchoConfig(variant="short_term", k_ret=3))
    plain.reset("t")
    with torch.no_grad():
        plain.residual(hs[0], None, torch.zeros(1, 2, E))
    assert "attention" not in plain.last_trace
