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

from cli_text import words
from echo_vla.eval.lerobot import CollectConfig, LeRobotBatchPolicy, collect_memory  # noqa: E402
from echo_vla.fusion import VARIANTS, EchoMemory  # noqa: E402
from echo_vla.memory.store import MemoryBank  # noqa: E402
from echo_vla.policies.lerobot_tiny import build_tiny_policy  # noqa: E402
from echo_vla.training import (  # noqa: E402
    LeRobotPathwayConfig,
    open_lerobot_dataset,
    train_lerobot_pathway,
)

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


def _loading(kind, tiny):
    import contextlib

    from echo_vla.policies.lerobot_tiny import tiny_backbones

    # a tiny pi0/pi0.5 checkpoint names the full-size Gemma variants: reload it with the narrow backbones
    return tiny_backbones(kind, tiny.folder, tiny.spec) if kind != "smolvla" else contextlib.nullcontext()


def _save_all(world, kind, tmp_path):
    """The tiny checkpoint, the HAE and one trained pathway per ECHO variant, saved as a user would."""
    from echo_vla.hae import save_hae

    w = world["kinds"][kind]
    tiny = w["tiny"]
    ckpt = tmp_path / "ckpt"
    for part in (tiny.policy, tiny.preprocessor, tiny.postprocessor):
        part.save_pretrained(ckpt)
    hae_dir = save_hae(w["hae"], tmp_path / "hae")
    pathways = {}
    for v in VARIANTS[1:]:
        echo, bank, hist = _trained(world, kind, v, steps=8)
        if bank is not None:
            bank.close()
        assert hist["moved"], v
        pathways[v] = echo.save(tmp_path / "pathway" / v)
    return ckpt, hae_dir, pathways


class _Recording(LeRobotBatchPolicy):
    """Keeps every chunk it plans (the actions the env executes come from these)."""

    chunks: list[np.ndarray]

    def act(self, observations):
        out = super().act(observations)
        self.chunks.append(out)
        return out


@pytest.mark.sim
@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_every_variant_runs_through_eval_on_libero(world, kind, tmp_path):
    from echo_vla.eval.lerobot import load_lerobot_stack
    from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate_all
    from echo_vla.policies.lerobot import load_lerobot_policy

    pytest.importorskip("libero")
    ckpt, hae_dir, pathways = _save_all(world, kind, tmp_path)
    bank = world["kinds"][kind]["bank"]
    with _loading(kind, world["kinds"][kind]["tiny"]):
        lp = load_lerobot_policy(f"lerobot:{ckpt}", device="cpu")
    stacks, chunks, specs = {}, {}, []
    shared = MemoryBank.open(bank)  # one opener per bank: the retrieval variants share it
    try:
        for v in VARIANTS:
            stacks[v] = load_lerobot_stack(lp, variant=v, **({} if v == "vanilla" else {
                "hae": hae_dir, "pathway": pathways[v], "memory": None if v == "short_term" else shared}))
            chunks[v] = []

            def make(seed, st=stacks[v], sink=chunks[v]):
                p = _Recording(st.lerobot_policy, st.echo, seed=seed, cameras=st.cameras)
                p.chunks = sink
                return p

            specs.append(VariantSpec(v, make))
        protocol = ProtocolConfig(tasks=["libero:libero_spatial:0"], seeds=[0], episodes=2, max_steps=4,
                                  replan_every=2, env_kwargs={"render": True})
        results = evaluate_all(specs, protocol, progress=False, log=None)
    finally:
        for st in stacks.values():
            st.close()
        shared.close()
    assert [r.variant for r in results] == list(VARIANTS)
    assert all(r.episodes == 2 and r.mean_steps == 4 for r in results)
    for v in VARIANTS:
        assert len(chunks[v]) == 2 and chunks[v][0].shape == (2, 4, 7)  # 4 steps, replanned every 2, 2 rows
    for v in VARIANTS[1:]:
        # the trained pathway steers the chunk from the first lookup on
        diff = np.abs(chunks[v][0] - chunks["vanilla"][0]).max()
        assert diff > 1e-5, (v, diff)
    # the two trials have different seeded noise (and init states): their chunks differ
    assert np.abs(chunks["vanilla"][0][0] - chunks["vanilla"][0][1]).max() > 1e-3


@pytest.mark.sim
def test_ablate_cli_runs_table3_for_a_lerobot_checkpoint(world, tmp_path):
    import json

    from typer.testing import CliRunner

    from echo_vla.cli import app

    pytest.importorskip("libero")
    ckpt, hae_dir, pathways = _save_all(world, "smolvla", tmp_path)  # SmolVLA reloads without patching
    out = tmp_path / "ablate"
    args = ["ablate", "--policy", f"lerobot:{ckpt}", "--hae", str(hae_dir), "--memory",
            str(world["kinds"]["smolvla"]["bank"]), "--pathways", str(tmp_path / "pathway"),
            "--tasks", "libero:libero_spatial:0", "--episodes", "1", "--seeds", "0", "--max-steps", "2",
            "--replan-every", "2", "--device", "cpu", "--out", str(out), "--quiet"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    results = json.loads((out / "results.json").read_text())
    assert [r["variant"] for r in results] == list(VARIANTS) and all(r["episodes"] == 1 for r in results)
    table = json.loads((out / "table.json").read_text())
    assert table["baseline"] == "vanilla"
    assert all(row["vs_baseline"]["pairs"] == 1 for row in table["variants"][1:])
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 6
    # a missing pathway is named before anything runs
    res = CliRunner().invoke(app, [*args[:7], "--pathways", str(tmp_path), *args[9:]])
    assert res.exit_code == 2 and "has no trained pathway for" in words(res.output)
