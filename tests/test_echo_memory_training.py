"""Memory-pathway training (Sec. 3.4) on a task whose demonstrations depend on information that only the
memory holds: the frozen base cannot know each task's goal, retrieved memories can."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable, MemoryEntry
from echo_vla.policies import PolicyTrainConfig, TinyPi0, TinyPi0Config, train_policy
from echo_vla.policies.text import pad_token_rows
from echo_vla.training import PathwayTrainConfig, train_memory_pathway


class ConstantText:
    """One fixed token per instruction: the synthetic tasks are told apart by their state alone."""

    dim = 384

    def encode(self, instructions):
        return pad_token_rows([torch.ones(1, self.dim) for _ in instructions], self.dim)


def _task_world(n_tasks: int, seed: int):
    """State = [task code (4), goal slot (2), noise (2)]; the goal slot is 0 while acting and filled only in
    the memory's recorded states; every action of task k equals its goal g_k."""
    rng = np.random.default_rng(seed)
    codes = rng.normal(0, 2.0, size=(n_tasks, 4)).astype(np.float32)
    goals = rng.uniform(-1, 1, size=(n_tasks, 2)).astype(np.float32)

    def episode(k: int, T: int = 8):
        state = np.zeros((T, 8), np.float32)
        state[:, :4] = codes[k]
        state[:, 6:] = rng.normal(0, 0.1, size=(T, 2))
        action = goals[k] + rng.normal(0, 0.05, size=(T, 2)).astype(np.float32)
        return {"state": state, "action": action, "instruction": "reach the goal", "episode_id": f"task{k}"}

    def memory_state(k: int):
        s = np.zeros(8, np.float32)
        s[:4], s[4:6], s[6:] = codes[k], goals[k], rng.normal(0, 0.1, size=2)
        return s

    return episode, memory_state


def _small_setup():
    """A small policy, a random HAE and a 24-memory tree of random latents (the pathway's plumbing, no task)."""
    cfg = TinyPi0Config(state_dim=8, action_dim=2, chunk_size=4, width=32, depth=1, heads=4, expert_width=16,
                        expert_depth=1, expert_heads=2)
    policy = TinyPi0(cfg, text_encoder=ConstantText())
    hae = HyperbolicAutoencoder(cfg.width, latent_dim=64, hidden_dim=32, dropout=0.0).eval()
    with torch.no_grad():
        z = hae.encode(torch.randn(24, cfg.width))
    tree = ConeTree.build(EntryTable.from_entries(
        [MemoryEntry(z=z[i], instruction="reach the goal", subgoal="g", episode_id=f"m{i}") for i in range(24)]))
    return cfg, policy, hae, tree


@pytest.mark.slow
def test_memory_pathway_lowers_validation_loss_below_frozen_base():
    torch.manual_seed(0)
    episode, memory_state = _task_world(48, seed=0)
    cfg = TinyPi0Config(state_dim=8, action_dim=2, chunk_size=4, width=64, depth=1, heads=4, expert_width=32,
                        expert_depth=1, expert_heads=4)
    policy = TinyPi0(cfg, text_encoder=ConstantText())
    # base: behaviour cloning on tasks 0..11 (it can only learn the goal distribution, not each goal)
    train_policy(policy, [episode(k) for k in range(12) for _ in range(2)],
                 PolicyTrainConfig(steps=250, batch_size=64, lr=1e-3, val_fraction=0.0, eval_every=250))

    # memory: three recorded states per task (goal slot filled) for every task
    hae = HyperbolicAutoencoder(cfg.width, latent_dim=512, hidden_dim=256, dropout=0.0)
    tokens, mask = policy.encode_instructions(["reach the goal"])
    rec_states = torch.from_numpy(np.stack([memory_state(k) for k in range(48) for _ in range(3)]))
    with torch.no_grad():
        h, hm = TinyPi0.embed_prefix(policy, rec_states, tokens.expand(len(rec_states), -1, -1),
                                     mask.expand(len(rec_states), -1))
        h_last = h[:, -1]
        hae.fit_normalizer(h_last)
        hae.eval()
        z = hae.encode(h_last)
    entries = [MemoryEntry(z=z[i], instruction="reach the goal", subgoal=f"task{i // 3}", episode_id=f"mem{i // 3}")
               for i in range(len(z))]
    tree = ConeTree.build(EntryTable.from_entries(entries))
    echo = EchoMemory(hae, cfg.expert_width, memory=tree, config=EchoConfig(variant="hyperbolic_knn", k_ret=3))

    # one episode per task for tasks 12..47: validation episodes are tasks the pathway never trained on
    eps = [episode(k) for k in range(12, 48)]
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    hist = train_memory_pathway(echo, policy, eps, PathwayTrainConfig(steps=300, batch_size=64, lr=3e-3,
                                                                     val_fraction=0.25, eval_every=100))
    print(hist)
    base, final = hist["base_val_loss"], hist["val_loss"][-1]
    assert hist["val_episodes"] == 9
    assert final < 0.8 * base, hist
    # the base policy stayed frozen and is left detached
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    assert "embed_suffix" not in policy.__dict__


def test_module_lr_zero_trains_proj_only_and_val_episodes_are_the_validation_set():
    """``module_lr=0`` keeps alignment, gate and null slot at their initialisation while proj learns; with
    ``val_episodes`` the validation set is exactly those episodes (configurations the pathway never saw)."""
    torch.manual_seed(0)
    episode, memory_state = _task_world(12, seed=1)
    cfg, policy, hae, tree = _small_setup()
    echo = EchoMemory(hae, cfg.expert_width, memory=tree,
                      config=EchoConfig(variant="hyperbolic_knn", k_ret=2, latent_dim=64))
    frozen = {n: p.detach().clone() for n, p in echo.named_parameters() if not n.startswith(("hae.", "injector."))}
    hist = train_memory_pathway(echo, policy, [episode(k) for k in range(8)],
                                PathwayTrainConfig(steps=20, batch_size=16, eval_every=10, module_lr=0.0),
                                val_episodes=[episode(k) for k in range(8, 12)])
    assert hist["train_episodes"] == 8 and hist["val_episodes"] == 4
    assert all(torch.equal(frozen[n], p) for n, p in echo.named_parameters() if n in frozen)
    assert float(echo.injector.proj.weight.detach().abs().sum()) > 0  # proj moved off its zero initialisation
    with pytest.raises(ValueError, match="module_lr"):
        PathwayTrainConfig(module_lr=-1.0)
    with pytest.raises(ValueError, match="val_episodes is empty"):
        train_memory_pathway(echo, policy, [episode(0)], PathwayTrainConfig(steps=1), val_episodes=[])


def test_cached_prefix_trains_bit_for_bit_like_a_prefix_pass_per_step():
    """``cache_prefix`` (the default) reads the frozen policy's prefix from one pass over the data instead of
    running the prefix encoder at every step: the loss history and the trained weights are identical."""
    episode, _ = _task_world(12, seed=2)
    torch.manual_seed(0)
    cfg, policy, hae, tree = _small_setup()
    train, val = [episode(k) for k in range(8)], [episode(k) for k in range(8, 12)]
    runs = {}
    for cache in (False, True):
        torch.manual_seed(1)
        echo = EchoMemory(hae, cfg.expert_width, memory=tree,
                          config=EchoConfig(variant="hyperbolic_knn", k_ret=2, latent_dim=64))
        hist = train_memory_pathway(echo, policy, train, PathwayTrainConfig(steps=30, batch_size=16, eval_every=10,
                                                                           cache_prefix=cache), val_episodes=val)
        runs[cache] = hist, {n: p.detach().clone() for n, p in echo.named_parameters()}
    (ref, ref_w), (got, got_w) = runs[False], runs[True]
    assert got["train_loss"] == ref["train_loss"] and got["val_loss"] == ref["val_loss"]
    assert got["base_val_loss"] == ref["base_val_loss"]
    assert got["val_loss"][-1] != got["val_loss"][0]  # it trained
    assert all(torch.equal(ref_w[n], got_w[n]) for n in ref_w)
    assert "embed_prefix" not in policy.__dict__ and "embed_suffix" not in policy.__dict__


def test_latent_cache_reuses_one_prefix_pass_and_trains_bit_for_bit(monkeypatch):
    """A :class:`LatentCache` shared by two trainings on the same policy, HAE and episodes makes the prefix pass
    once and changes nothing else: each training's history and weights equal an uncached run's; other
    episodes (or another HAE) compute afresh."""
    from echo_vla.training import LatentCache
    from echo_vla.training import pathway as pathway_mod

    episode, _ = _task_world(12, seed=3)
    torch.manual_seed(0)
    cfg, policy, hae, tree = _small_setup()
    train, val = [episode(k) for k in range(8)], [episode(k) for k in range(8, 12)]
    passes = []
    real = pathway_mod._latents
    monkeypatch.setattr(pathway_mod, "_latents", lambda *a, **k: passes.append(1) or real(*a, **k))

    def run(alpha: float, cache: LatentCache | None, eps: list = train) -> tuple[dict, dict]:
        torch.manual_seed(1)
        echo = EchoMemory(hae, cfg.expert_width, memory=tree,
                          config=EchoConfig(variant="hyperbolic_knn", k_ret=2, latent_dim=64, alpha_0=alpha))
        hist = train_memory_pathway(echo, policy, eps, PathwayTrainConfig(steps=20, batch_size=16, eval_every=10),
                                    val_episodes=val, latent_cache=cache)
        return hist, {n: p.detach().clone() for n, p in echo.named_parameters()}

    ref = [run(a, None) for a in (0.1, 1.0)]
    assert len(passes) == 2
    cache = LatentCache()
    got = [run(a, cache) for a in (0.1, 1.0)]
    assert len(passes) == 3  # one pass for both cached trainings
    for (h_ref, w_ref), (h_got, w_got) in zip(ref, got, strict=True):
        assert h_got["train_loss"] == h_ref["train_loss"] and h_got["val_loss"] == h_ref["val_loss"]
        assert all(torch.equal(w_ref[n], w_got[n]) for n in w_ref)
    assert ref[0][0]["val_loss"] != ref[1][0]["val_loss"]  # the two alphas trained differently
    run(1.0, cache, eps=train[:6])  # other episodes: a fresh pass
    assert len(passes) == 4
