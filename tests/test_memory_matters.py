"""The memory-matters protocol (goal hidden from the policy) end to end at reduced size, and its pieces."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echo_vla.eval.memory_matters import (
    ARMS,
    ROLE_SEEDS,
    MemoryMattersConfig,
    config_id,
    config_of_episode,
    run_memory_matters,
    summary_markdown,
    swap_outcomes,
)


def test_config_names_and_roles_are_disjoint():
    assert len(set(ROLE_SEEDS.values())) == len(ROLE_SEEDS)  # one MT1 draw per role
    cid = config_id("eval", "reach-v3", 7)
    assert config_of_episode(f"{cid}__d1") == cid and config_of_episode(f"{cid}__trial0") == cid
    cfg = MemoryMattersConfig().override(["eval_configs=20", "tasks=reach-v3,push-v3", "alphas=0.1,1"])
    assert cfg.eval_configs == 20 and cfg.tasks == ("reach-v3", "push-v3") and cfg.alphas == (0.1, 1.0)
    with pytest.raises(ValueError, match="bad memory-matters override"):
        MemoryMattersConfig().override(["nonsense=1"])
    with pytest.raises(ValueError, match="is not a int"):
        MemoryMattersConfig().override(["eval_configs=many"])
    with pytest.raises(ValueError, match=r"\[1, 50\]"):
        MemoryMattersConfig(eval_configs=60)
    with pytest.raises(ValueError, match="alphas"):
        MemoryMattersConfig(alphas=(0.0,))


def test_swapped_bank_keeps_each_scene_and_reads_another_configurations_goal():
    import torch

    from echo_vla import geometry as G
    from echo_vla.memory import (
        ConeTree,
        ConeTreeConfig,
        EntryTable,
        HyperbolicKNN,
        MemoryEntry,
        OutcomeRetriever,
    )

    eps = [config_id("eval", t, v) + "__d0" for t, v in (("reach-v3", 0), ("reach-v3", 1), ("reach-v3", 2),
                                                         ("push-v3", 0))]
    g = torch.Generator().manual_seed(0)
    entries = []
    for ep in eps:
        for step, sub in ((0, "reach: start"), (12, "near_object"), (40, "success")):
            entries.append(MemoryEntry(z=G.expmap0(torch.randn(8, generator=g)), instruction="x", subgoal=sub,
                                       episode_id=ep, step=step, actions=torch.zeros(1, 1)))
    swapped = swap_outcomes(entries)
    assert sorted(e.id for e in swapped) == sorted(e.id for e in entries)  # every memory once
    by_id = {e.id: e for e in entries}
    for e in swapped:
        orig = by_id[e.id]
        if e.step == 0:
            assert e.episode_id == orig.episode_id  # the scene is found where it was
        elif "push-v3" in e.episode_id:
            assert e.episode_id == orig.episode_id  # a task with one episode keeps it
        else:  # reach: episode i reads episode i+1's sub-goals (cyclic)
            i = eps.index(e.episode_id)
            assert orig.episode_id == eps[(i + 1) % 3]
    tree = ConeTree.build(EntryTable.from_entries(swapped), ConeTreeConfig(leaf_capacity=4, min_split_size=2,
                                                                            dedup_dist=0.0))
    retr = OutcomeRetriever(HyperbolicKNN(tree))
    start0 = next(e for e in entries if e.episode_id == eps[0] and e.step == 0)
    hit = retr.search(start0.z, 1).entries[0][0]
    goal1 = next(e for e in entries if e.episode_id == eps[1] and e.subgoal == "success")
    assert hit.id == goal1.id and hit.episode_id == eps[0]


@pytest.mark.slow
@pytest.mark.sim
def test_memory_matters_end_to_end_at_reduced_size(tmp_path):
    pytest.importorskip("metaworld")
    cfg = MemoryMattersConfig.small()
    lines: list[str] = []
    out = run_memory_matters(cfg, tmp_path / "mm", progress=False, log=lines.append)
    mm = out["memory_matters"]
    n = len(cfg.tasks) * cfg.eval_configs * cfg.eval_draws
    assert set(mm["arms"]) == set(ARMS)
    for r in mm["arms"].values():
        assert r["episodes"] == n and 0.0 <= r["success_rate"] <= 1.0
        assert r["ci95"][0] <= r["success_rate"] <= r["ci95"][1]
    assert set(mm["paired"]) == {f"echo_vs_{a}" for a in ARMS if a != "echo"}
    for p in mm["paired"].values():
        assert p["wins"] + p["losses"] <= n and 0.0 <= p["p_value"] <= 1.0
    # every arm ran the same episodes (paired): the saved outcomes share one list of configurations
    saved = json.loads((tmp_path / "mm" / "eval" / "outcomes.json").read_text())
    assert len(saved["configs"]) == n and all(len(v) == n for v in saved["arms"].values())
    assert all(c.startswith("eval__") for c in saved["configs"])
    # per task: the arms' successes add up to the pooled ones
    assert set(mm["per_task"]) == set(cfg.tasks)
    for arm, r in mm["arms"].items():
        assert sum(mm["per_task"][t][arm]["successes"] for t in cfg.tasks) == r["successes"]
    # the information gap was measured (goal-blind vs goal-seeing cloning on the same demos)
    gap = mm["information_gap"]
    assert np.isfinite(gap["hidden_val_loss"]) and np.isfinite(gap["visible_val_loss"])
    assert gap["hidden_success"]["episodes"] == len(cfg.tasks) * cfg.eval_configs
    # retrieval precision before/after, with per-stage rows
    prec = out["retrieval_precision"]
    assert prec["before"]["parent"] == "instruction" and prec["after"]["parent"] == "first_frame"
    for side in prec.values():
        assert 0.0 <= side["top1_same_config"] <= side["topk_same_config"] <= 1.0 and side["lookups"] > 0
        assert 0.0 <= side["top1_goal_memory"] <= side["topk_goal_memory"] <= side["topk_same_config"]
        assert sum(s["n"] for s in side["by_stage"].values()) == side["lookups"]
    # "after" reads the outcome of each match: a same-configuration hit is always that configuration's goal memory
    after, plain = prec["after"], prec["first_frame_hae_distance"]
    assert after["lookahead"] == "outcome" and plain["lookahead"] == "none"
    assert after["topk_goal_memory"] == after["topk_same_config"]
    echo_json = json.loads((tmp_path / "mm" / "pathway" / "echo_alpha1" / "echo.json").read_text())
    assert echo_json["config"]["lookahead"] == "outcome"
    # alpha_0 chosen by the retrained sweep, the paper's value reported beside it
    sweep = out["alpha_sweep"]
    assert sweep["alphas"] == list(cfg.alphas) and sweep["chosen"] in cfg.alphas and sweep["paper"] == 0.03
    rates = sweep["arms"]["echo"]["success_rate"]
    best = max(range(len(rates)), key=lambda i: (rates[i], -sweep["val_loss"][i]))
    assert sweep["chosen"] == sweep["alphas"][best]
    # lifelong: the bank grows by exactly the verified successes committed between rounds
    life = out["lifelong"]
    assert set(life["arms"]) == {"vanilla", "short_term", "echo", "echo_corrections"}
    for r in life["arms"].values():
        assert len(r["success_by_trial"]) == cfg.lifelong_trials
        assert r["episodes"] == cfg.lifelong_trials * cfg.lifelong_configs * len(cfg.tasks)
    assert len(life["committed_per_trial"]) == cfg.lifelong_trials
    assert life["final_entries"] >= life["start_entries"]
    assert (life["final_entries"] > life["start_entries"]) == (sum(life["committed_per_trial"]) > 0)
    # the corrections arm: an expert demo after every failed attempt, committed when verified; on trial 1 both
    # ECHO arms start from an empty bank and run exactly the vanilla episodes
    runs = json.loads((tmp_path / "mm" / "lifelong" / "outcomes.json").read_text())["arms"]
    vanilla = json.loads((tmp_path / "mm" / "lifelong_vanilla" / "outcomes.json").read_text())["arms"]["vanilla"]
    flat = json.loads((tmp_path / "mm" / "lifelong_short_term" / "outcomes.json").read_text())["arms"]
    # vanilla and short_term (after the paired evaluation, in this process) ran in stages of their own
    assert set(runs) == {"echo", "echo_corrections"} and set(flat) == {"short_term"}
    assert runs["echo_corrections"][0] == runs["echo"][0] == vanilla[0]
    corr = life["corrections"]
    per_trial = len(cfg.tasks) * cfg.lifelong_configs
    for t, fixed in enumerate(corr["verified_demos_per_trial"]):
        assert fixed <= per_trial - sum(runs["echo_corrections"][t])
    assert sum(corr["verified_demos_per_trial"]) > 0 and corr["final_entries"] > 0
    assert sum(corr["committed_per_trial"]) >= sum(corr["verified_demos_per_trial"])
    assert "echo_corrections_last_minus_first" in life
    # the pathway trained on every draw of pathway configurations, and its bank holds memories of each
    from echo_vla.memory.store import MemoryBank

    hist = json.loads((tmp_path / "mm" / "pathway" / "short_term" / "history.json").read_text())
    demos = json.loads((tmp_path / "mm" / "role_demos" / "stage.json").read_text())["summary"]
    assert set(demos) >= {"pathway", "pathway2"} and "pathway3" not in demos
    usable = sum(demos[r][t]["verified_successes"] for r in ("pathway", "pathway2") for t in demos[r])
    assert hist["train_episodes"] == usable
    bank = MemoryBank.open(tmp_path / "mm" / "memory" / "first_frame_train")
    try:
        roles = {e.split("__")[0] for e in bank.tree.table.episode_id.to_list()}
    finally:
        bank.close()
    assert roles == {"pathway", "pathway2", "val"}
    table = summary_markdown(out)
    assert "| echo |" in table and "Lifelong" in table and f"| {cfg.tasks[0]} |" in table
    # the evaluation banks were read-only: evaluating committed nothing
    for name in ("first_frame_eval", "first_frame_wrong"):
        bank = MemoryBank.open(tmp_path / "mm" / "memory" / name)
        try:
            assert bank.pending() == 0 and len(bank.tree) == out_entries(tmp_path, name)
            assert not any(config_of_episode(e).startswith("lifelong") for e in bank.tree.table.episode_id.to_list())
        finally:
            bank.close()
    again = run_memory_matters(cfg, tmp_path / "mm", progress=False, log=lines.append)
    assert all(s["cached"] for s in again["stages"].values())
    assert again["memory_matters"]["arms"] == mm["arms"]
    # the goal-blind policy's success is the vanilla arm's first noise draw (the same episodes)
    first = [o for o, d in zip(saved["arms"]["vanilla"], saved["draws"], strict=True) if d == 0]
    assert gap["hidden_success"]["successes"] == sum(first)
    # the gap, lifelong and half of the alpha_0 sweep in a side process give the same results as in this one
    import shutil

    redo = ("role_demos", "gap", "pathway", "eval", "lifelong", "lifelong_vanilla", "lifelong_short_term")
    for stage in redo:  # a stage's key is its settings: remove them all
        shutil.rmtree(tmp_path / "mm" / stage)
    side = run_memory_matters(cfg, tmp_path / "mm", progress=False, log=lines.append, side_process=True)
    assert not any(side["stages"][s]["cached"] for s in redo)
    assert side["memory_matters"]["arms"] == mm["arms"]
    for a, b in zip(side["alpha_sweep"]["val_loss"], sweep["val_loss"], strict=True):
        assert a == pytest.approx(b, rel=1e-4)
    assert side["alpha_sweep"]["arms"] == sweep["arms"]
    assert not list((tmp_path / "mm" / "pathway").glob("_bank_alpha*"))  # the side's bank copies are gone
    assert side["lifelong"]["arms"] == life["arms"] and side["lifelong"]["final_entries"] == life["final_entries"]
    got = side["memory_matters"]["information_gap"]
    assert got["visible_success"] == gap["visible_success"] and got["hidden_success"] == gap["hidden_success"]
    assert got["visible_val_loss"] == pytest.approx(gap["visible_val_loss"], rel=1e-3)


def out_entries(tmp_path, name: str) -> int:
    stage = json.loads((tmp_path / "mm" / "memory" / "stage.json").read_text())
    return int(stage["summary"][name]["entries"])
