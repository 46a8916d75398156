"""TinyPi0: pi0's structure and method names, flow matching, BC, checkpoints, the adapter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla.policies import (
    PolicyTrainConfig,
    TinyPi0,
    TinyPi0Adapter,
    TinyPi0Config,
    TinyPi0Controller,
    train_policy,
)
from echo_vla.policies.base import BackboneAdapter
from echo_vla.policies.text import pad_token_rows
from echo_vla.policies.tiny_pi0 import ChunkDataset, flow_matching_target, sample_flow_time


class LengthText:
    """Deterministic token rows; the row count depends on the instruction so masks get padding."""

    dim = 384

    def encode(self, instructions):
        rows = [torch.randn(2 + len(s) % 5, self.dim, generator=torch.Generator().manual_seed(len(s)))
                for s in instructions]
        return pad_token_rows(rows, self.dim)


def small(**kw) -> TinyPi0:
    torch.manual_seed(0)
    cfg = TinyPi0Config(state_dim=6, action_dim=3, chunk_size=5, width=32, depth=1, heads=4, expert_width=16,
                        expert_depth=1, expert_heads=2, **kw)
    return TinyPi0(cfg, text_encoder=LengthText()).eval()


def inputs(p: TinyPi0, B: int = 3):
    tokens, mask = p.text_encoder.encode(["a", "bbbb", "cc"][:B])
    return torch.randn(B, p.config.state_dim), tokens, mask


def test_prefix_and_suffix_shapes_and_mask():
    p = small()
    state, tokens, mask = inputs(p)
    h, hm = p.embed_prefix(state, tokens, mask)
    assert h.shape == (3, 1 + tokens.shape[1], 32) and hm.shape == h.shape[:2]
    assert hm[:, 0].all() and torch.equal(hm[:, 1:], mask)
    # final norm: every position has zero mean / unit variance before the affine (identity at init)
    assert torch.allclose(h.mean(-1), torch.zeros(3, h.shape[1]), atol=1e-5)
    suffix = p.embed_suffix(state, torch.randn(3, 5, 3), torch.full((3,), 0.5))
    assert suffix.shape == (3, 1 + 5, 16)
    # h_last is the last real instruction token of each row
    last = BackboneAdapter.pick_last(h, hm)
    n_valid = hm.sum(1) - 1
    for b in range(3):
        assert torch.equal(last[b], h[b, int(n_valid[b])])


def test_padding_does_not_change_valid_outputs():
    p = small()
    state, tokens, mask = inputs(p, 1)
    h1, _ = p.embed_prefix(state, tokens, mask)
    padded = torch.cat([tokens, torch.randn(1, 3, 384)], dim=1)
    pmask = torch.cat([mask, torch.zeros(1, 3, dtype=torch.bool)], dim=1)
    h2, m2 = p.embed_prefix(state, padded, pmask)
    assert torch.allclose(h1, h2[:, : h1.shape[1]], atol=1e-5)
    noise = torch.randn(1, 5, 3)
    a1 = p.sample_actions(state, tokens, mask, noise=noise)
    a2 = p.sample_actions(state, padded, pmask, noise=noise)
    assert torch.allclose(a1, a2, atol=1e-5)


def test_flow_path_and_time_distribution():
    actions, noise = torch.randn(4, 5, 3), torch.randn(4, 5, 3)
    x1, u = flow_matching_target(actions, noise, torch.ones(4))
    x0, _ = flow_matching_target(actions, noise, torch.zeros(4))
    assert torch.allclose(x1, noise) and torch.allclose(x0, actions) and torch.allclose(u, noise - actions)
    t = sample_flow_time(20000, torch.Generator().manual_seed(0))
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) has mean 0.6; scaled into [0.001, 1]: 0.6 * 0.999 + 0.001
    assert abs(float(t.mean()) - (0.6 * 0.999 + 0.001)) < 0.01


def test_sample_actions_integrates_the_velocity_with_euler_steps():
    p = small()
    state, tokens, mask = inputs(p, 2)
    noise = torch.randn(2, 5, 3)
    h, hm = p.embed_prefix(state, tokens, mask)
    x = noise.clone()
    with torch.no_grad():
        for i in range(10):
            x = x - 0.1 * p.denoise_step(state, h, hm, x, torch.full((2,), 1.0 - 0.1 * i))
    got = p.sample_actions(state, tokens, mask, noise=noise)
    assert torch.allclose(got, p.unnormalize_actions(x), atol=1e-5)
    assert p.config.num_steps == 10


def _toy_episodes(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n):
        # a state-determined constant action per episode, so whole chunks are predictable from the state
        s0 = rng.normal(size=6)
        s = (s0 + rng.normal(0, 0.05, size=(12, 6))).astype(np.float32)
        a = np.repeat(np.tanh(2 * s0[None, :3]), 12, axis=0).astype(np.float32)
        eps.append({"state": s, "action": a, "instruction": ["a", "bbbb"][e % 2]})
    return eps


def test_chunk_dataset_pads_past_the_episode_end():
    data = ChunkDataset.from_episodes(_toy_episodes(2), chunk_size=5)
    assert len(data) == 24 and data.actions.shape == (24, 5, 3)
    last = 11  # final step of episode 0: one real action, four padded copies of it
    assert data.is_pad[last].tolist() == [False, True, True, True, True]
    assert torch.equal(data.actions[last, 1], data.actions[last, 0])
    assert not data.is_pad[:7].any()
    with pytest.raises(ValueError, match="state"):
        ChunkDataset.from_episodes([{"state": np.zeros((3, 6)), "action": np.zeros((4, 3)), "instruction": "x"}], 5)


def test_bc_training_lowers_validation_loss_and_checkpoint_round_trip(tmp_path):
    p = small()
    hist = train_policy(p, _toy_episodes(12), PolicyTrainConfig(steps=150, batch_size=32, lr=2e-3, eval_every=50))
    assert hist["val_episodes"] >= 1 and len(hist["val_loss"]) == 3
    assert hist["val_loss"][-1] < 0.8 * hist["val_loss"][0]
    p.save(tmp_path / "ckpt")
    q = TinyPi0.load(tmp_path / "ckpt", text_encoder=LengthText())
    obs = {"state": _toy_episodes(1)[0]["state"][0]}
    noise = torch.randn(1, 5, 3)
    assert np.array_equal(p.act(obs, "a", noise=noise), q.act(obs, "a", noise=noise))
    assert (tmp_path / "ckpt" / "model.safetensors").is_file() and (tmp_path / "ckpt" / "config.json").is_file()
    with pytest.raises(ValueError, match="not a TinyPi0 checkpoint"):
        TinyPi0.load(tmp_path)


def test_from_config_and_bad_config():
    p = TinyPi0.from_config({"state_dim": 39, "action_dim": 4}, width=64)
    assert p.config.width == 64 and p.config.state_dim == 39
    with pytest.raises(ValueError, match="unknown"):
        TinyPi0.from_config({"nope": 1})
    with pytest.raises(ValueError, match="divisible"):
        TinyPi0Config(width=30, heads=4)


class ConstantResidual:
    def __init__(self, value: float) -> None:
        self.value, self.calls = value, 0

    def residual(self, h, h_mask, suffix):
        self.calls += 1
        # a direction, not a constant: LayerNorm would remove a constant shift of every feature
        d = torch.linspace(-1.0, 1.0, suffix.shape[-1])
        return (self.value * d).expand(suffix.shape[0], 1, -1)


def test_adapter_one_lookup_per_chunk_and_exact_detach():
    p = small()
    state, tokens, mask = inputs(p, 2)
    noise = torch.randn(2, 5, 3)
    before = p.sample_actions(state, tokens, mask, noise=noise)
    src = ConstantResidual(0.5)
    adapter = TinyPi0Adapter().attach(p, src)
    changed = p.sample_actions(state, tokens, mask, noise=noise)
    assert src.calls == 1  # ten denoising steps, one lookup
    assert not torch.allclose(changed, before)
    assert adapter.last_hidden.shape[:2] == adapter.last_mask.shape
    with pytest.raises(RuntimeError, match="already"):
        TinyPi0Adapter().attach(p, src)
    adapter.detach()
    assert "embed_prefix" not in p.__dict__ and "embed_suffix" not in p.__dict__
    assert torch.equal(p.sample_actions(state, tokens, mask, noise=noise), before)
    zero = TinyPi0Adapter().attach(p, ConstantResidual(0.0))
    assert torch.equal(p.sample_actions(state, tokens, mask, noise=noise), before)
    zero.detach()
    with pytest.raises(TypeError):
        TinyPi0Adapter().attach(p, object())


def test_controller_returns_actions_and_hidden_states():
    p = small()
    ctrl = TinyPi0Controller(p, replan_every=2)
    parent = ctrl.reset("bbbb")
    assert parent.shape == (32,)
    outs = [ctrl({"state": np.zeros(6, np.float32)}) for _ in range(3)]
    assert all(o.action.shape == (3,) and o.hidden.shape == (32,) for o in outs)
    assert np.array_equal(outs[0].hidden, outs[1].hidden)  # same observation, same h_last


def test_state_last_layout_ends_the_prefix_with_the_state_token():
    """pi0.5's order (state_last): h_last is the state token (it moves with the state, the pi0 layout's last
    instruction token barely does), and the instruction pool still covers exactly the instruction tokens."""
    for state_last in (False, True):
        p = small(state_last=state_last)
        tokens, mask = p.encode_instructions(["pick", "pick up the red block"])
        s1, s2 = torch.zeros(2, 6), torch.zeros(2, 6)
        s2[:, 0] = 5.0
        with torch.no_grad():
            h1, m1 = TinyPi0.embed_prefix(p, s1, tokens, mask)
            h2, m2 = TinyPi0.embed_prefix(p, s2, tokens, mask)
        assert h1.shape[1] == 1 + tokens.shape[1] and bool(m1[:, -1].all()) == state_last
        # the state token sits where the layout says: first for pi0, last for pi0.5
        pos = -1 if state_last else 0
        assert float((h1[:, pos] - h2[:, pos]).abs().mean()) > 0.1
        pooled = BackboneAdapter.language_pool(h1, m1, mask, int(state_last))
        offset = 0 if state_last else 1
        n_valid = mask.sum(1, keepdim=True)
        manual = (h1[:, offset: offset + tokens.shape[1]] * mask[..., None]).sum(1) / n_valid
        torch.testing.assert_close(pooled, manual)
    last = small(state_last=True)
    state, tokens, mask = inputs(last)
    loss = last.compute_loss(state, tokens, mask, torch.zeros(state.shape[0], 5, 3))
    assert loss.shape == (state.shape[0],) and bool(torch.isfinite(loss).all())
