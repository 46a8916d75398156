"""Every ECHO variant on tiny LeRobot pi0 / pi0.5 / SmolVLA: memory from the policy's own rollouts, pathway
training on a LeRobotDataset with the base frozen, and evaluation through the batched protocol."""

from __future__ import annotations

import pytest

pytest.importorskip("lerobot")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot_helpers import (  # noqa: E402
    ScriptedEnv,
    libero_spec,
    tiny_echo_config,
    tiny_hae,
    widths,
    write_dataset,
)

from echo_vla.eval.lerobot import CollectConfig, LeRobotBatchPolicy, collect_memory  # noqa: E402
from echo_vla.fusion import VARIANTS, EchoMemory  # noqa: E402
from echo_vla.fusion.lerobot_training import (  # noqa: E402
    LeRobotPathwayConfig,
    open_lerobot_dataset,
    train_lerobot_pathway,
)
from echo_vla.memory.store import MemoryBank  # noqa: E402
from echo_vla.policies.lerobot_tiny import build_tiny_policy  # noqa: E402

pytestmark = pytest.mark.lerobot


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Per policy type: a LIBERO-shaped tiny policy, an HAE, a bank collected from the policy's own
    rollouts (two verified successes, one failure) and a small LeRobotDataset."""
    root = tmp_path_factory.mktemp("lerobot-variants")
    data = write_dataset(root / "dataset")
    out = {}
    for kind in ("pi0", "pi05", "smolvla"):
        tiny = build_tiny_policy(kind, root / kind, spec=libero_spec(), seed=0)
        hae = tiny_hae(widths(tiny.policy)[0])
        envs = {"scripted:pick": [ScriptedEnv(True), ScriptedEnv(False), ScriptedEnv(True)]}
        policy = LeRobotBatchPolicy(tiny)
        try:
            report = collect_memory(policy, hae, root / kind / "bank",
                                    CollectConfig(tasks=["scripted:pick"], episodes=3, replan_every=2),
                                    episode_dir=root / kind / "episodes", envs=envs, log=None)
        finally:
            policy.close()
        out[kind] = {"tiny": tiny, "hae": hae, "bank": root / kind / "bank", "report": report, "root": root / kind}
    return {"data": data, "kinds": out}


@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_memory_from_the_policys_own_rollouts_lands_in_a_bank(world, kind):
    from echo_vla.envs import read_episodes

    w = world["kinds"][kind]
    rep = w["report"]
    # 3 episodes, the failed one is not committed; each success has its 2 sub-goal transitions
    assert (rep.episodes, rep.successes, rep.verified, rep.entries) == (3, 2, 2, 4)
    episodes = {e.episode_id: e for e in read_episodes(w["root"] / "episodes")}
    with MemoryBank.open(w["bank"]) as bank:
        assert len(bank) == 4
        entries = [bank.get(i) for i in bank.tree.table.ids]
    assert sorted(e.step for e in entries) == [1, 1, 3, 3]  # the frames where grasp / place first held
    for e in entries:
        ep = episodes[e.episode_id]
        assert ep.success and ep.verified
        # z is E(h) of the policy's own prefix state at the transition frame; a is the policy's own chunk
        z = w["hae"].encode(torch.from_numpy(ep.hidden[e.step][None]))[0]
        assert torch.allclose(torch.as_tensor(e.z), z, atol=1e-5)
        np.testing.assert_allclose(np.asarray(e.actions)[: len(ep.action) - e.step], ep.action[e.step:], atol=1e-6)
    # h recorded through the adapter has the policy's prefix width and differs between frames
    ep = next(iter(episodes.values()))
    assert ep.hidden.shape == (ep.num_steps, widths(w["tiny"].policy)[0])
    assert np.abs(ep.hidden[0] - ep.hidden[-1]).max() > 1e-4


def _trained(world, kind, variant, steps=40):
    w = world["kinds"][kind]
    tiny = w["tiny"]
    bank = MemoryBank.open(w["bank"]) if variant not in ("short_term",) else None
    echo = EchoMemory(w["hae"], widths(tiny.policy)[1], memory=bank, config=tiny_echo_config(variant, alpha_0=0.5))
    dataset = open_lerobot_dataset(world["data"], tiny.policy.config)
    hist = train_lerobot_pathway(echo, tiny, dataset, LeRobotPathwayConfig(steps=steps, batch_size=8, lr=3e-3,
                                                                           eval_every=steps, stride=2),
                                 val_episodes=[4, 5])
    return echo, bank, hist


@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_pathway_training_moves_only_echo_and_lowers_held_out_loss(world, kind):
    tiny = world["kinds"][kind]["tiny"]
    before = {k: v.clone() for k, v in tiny.policy.state_dict().items()}
    flags = {n: p.requires_grad for n, p in tiny.policy.named_parameters()}
    echo, bank, hist = _trained(world, kind, "echo")
    try:
        assert hist["train_episodes"] == 4 and hist["val_episodes"] == 2 and hist["samples"] == 48
        assert hist["retrieved_per_sample"] == 2.0  # k_ret memories from the collected bank for every frame
        # the policy and the HAE are untouched (weights and requires_grad flags), the pathway moved
        assert all(torch.equal(before[k], v) for k, v in tiny.policy.state_dict().items())
        assert flags == {n: p.requires_grad for n, p in tiny.policy.named_parameters()}
        assert hist["moved"] and not any(n.startswith("hae.") for n in hist["moved"])
        assert "injector.proj.weight" in hist["moved"]
        # same held-out frames, noise and flow times: ECHO's loss is below the frozen policy's
        assert hist["val_loss"][-1] < 0.97 * hist["base_val_loss"], hist
    finally:
        if bank is not None:
            bank.close()
