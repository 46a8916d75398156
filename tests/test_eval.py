"""Evaluation protocols, result pooling, stage caching, and the whole demo pipeline at reduced size."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from echo_vla.eval.demo import DemoConfig, run_demo
from echo_vla.eval.protocols import MW_DEMO_VARIANTS, MW_MEMORY_VARIANTS, ProtocolConfig
from echo_vla.eval.results import EpisodeOutcome, aggregate, markdown_table
from echo_vla.eval.stages import StageRunner
from echo_vla.fusion import VARIANTS


def test_aggregate_is_mean_and_std_over_seeds():
    outs = [EpisodeOutcome("v", "t1", 0, i, i < 3, 10) for i in range(4)]  # seed 0: 3/4
    outs += [EpisodeOutcome("v", "t2", 1, i, i < 1, 20) for i in range(4)]  # seed 1: 1/4
    r = aggregate("v", outs)
    assert r.success_rate == pytest.approx(0.5)
    assert r.std == pytest.approx(0.25)
    assert r.episodes == 8 and r.per_task == {"t1": 0.75, "t2": 0.25}
    assert r.mean_steps == pytest.approx(15.0)
    table = markdown_table([r])
    assert "| v | 50.0 | 25.0 | 8 |" in table
    with pytest.raises(ValueError, match="no evaluated episodes"):
        aggregate("empty", [])


def test_metaworld_evaluation_goals_are_disjoint_from_memory_and_demo_goals():
    p = ProtocolConfig(tasks=["metaworld:reach-v3"], seeds=(0, 1), episodes=15)
    used = {s % 50 for seed in (0, 1) for s in p.env_seeds("metaworld:reach-v3", seed)}
    assert used == set(range(35, 50))
    assert used.isdisjoint(MW_DEMO_VARIANTS) and used.isdisjoint(MW_MEMORY_VARIANTS)
    assert p.env_seeds("metaworld:reach-v3", 0) != p.env_seeds("metaworld:reach-v3", 1)
    lib = ProtocolConfig(tasks=["libero:libero_10:0"], episodes=50)
    assert lib.env_seeds("libero:libero_10:0", 2) == list(range(50))  # trial i -> init state i
    with pytest.raises(ValueError, match="at least one task"):
        ProtocolConfig(tasks=[])


def test_stage_runner_caches_and_invalidates_downstream(tmp_path):
    calls = []

    def stage(name):
        def fn(d):
            calls.append(name)
            (d / "out.txt").write_text(name)
            return {"n": len(calls)}
        return fn

    r = StageRunner(tmp_path, log=lambda s: None)
    r.run("a", {"x": 1}, stage("a"))
    r.run("b", {}, stage("b"), after=("a",))
    assert calls == ["a", "b"]
    r2 = StageRunner(tmp_path, log=lambda s: None)
    r2.run("a", {"x": 1}, stage("a"))
    r2.run("b", {}, stage("b"), after=("a",))
    assert calls == ["a", "b"] and r2.records["b"].cached
    r3 = StageRunner(tmp_path, log=lambda s: None)
    r3.run("a", {"x": 2}, stage("a"))  # a changed: b must re-run although its own config did not
    r3.run("b", {}, stage("b"), after=("a",))
    assert calls == ["a", "b", "a", "b"] and not r3.records["b"].cached


def test_submitted_stages_run_beside_the_caller_and_cache_like_run(tmp_path):
    import threading
    from concurrent.futures import ThreadPoolExecutor

    release = threading.Event()
    calls: list[str] = []

    def slow(d):
        release.wait(10)  # holds until the caller has gone on with another stage
        calls.append("side")
        (d / "out.txt").write_text("x")
        return {"v": 1}

    def fail(d):
        raise RuntimeError("worker died")

    with ThreadPoolExecutor(1) as pool:
        r = StageRunner(tmp_path, log=lambda s: None)
        r.run("a", {}, lambda d: calls.append("a") or {})
        r.submit("side", {"k": 1}, slow, after=("a",), executor=pool)
        r.run("main", {}, lambda d: calls.append("main") or release.set() or {}, after=("a",))
        assert "side" not in r.records  # recorded once waited for
        r.run("after_side", {}, lambda d: {}, after=("side",))  # waits for it through ``after``
        assert calls == ["a", "main", "side"] and r.records["side"].summary == {"v": 1}
        assert (tmp_path / "side" / "out.txt").read_text() == "x"
        r.submit("broken", {}, fail, executor=pool)
        with pytest.raises(RuntimeError, match="worker died"):
            r.wait("broken")
    assert not (tmp_path / "broken" / "stage.json").exists()  # a failed stage runs again next time
    r2 = StageRunner(tmp_path, log=lambda s: None)
    r2.run("a", {}, lambda d: calls.append("a2") or {})
    r2.submit("side", {"k": 1}, slow, after=("a",), executor=None)  # cached: nothing runs
    assert r2.wait("side").cached and calls == ["a", "main", "side"]


def test_demo_config_overrides_and_rejects_bad_input():
    cfg = DemoConfig().override(["bc_steps=10", "source_tasks=reach-v3,push-v3", "eval_seeds=4,5", "figures=false"])
    assert cfg.bc_steps == 10 and cfg.source_tasks == ("reach-v3", "push-v3")
    assert cfg.eval_seeds == (4, 5) and cfg.figures is False
    with pytest.raises(ValueError, match="bad override"):
        DemoConfig().override(["nonsense=1"])
    with pytest.raises(ValueError, match="unknown variants"):
        DemoConfig(variants=("vanilla", "magic"))
    with pytest.raises(ValueError, match="disjoint"):
        DemoConfig(demos_per_task=40)


def test_insertion_only_bank_skips_consolidation_but_keeps_every_entry(tmp_path):
    from echo_vla import geometry as G
    from echo_vla.eval.pipeline import build_bank
    from echo_vla.memory import MemoryEntry

    gen = torch.Generator().manual_seed(0)
    centers = torch.randn(4, 8, generator=gen) * 1.5
    entries = []
    for e in range(20):
        v = centers[e % 4] + 0.05 * torch.randn(8, generator=gen)
        for s in range(3):
            z = G.expmap0(v + 0.01 * s)
            entries.append(MemoryEntry(z=z, instruction=f"task {e % 4}", subgoal=f"step {s}",
                                       actions=torch.zeros(2, 2), episode_id=f"ep{e}"))
    a = build_bank(tmp_path / "a", entries, consolidate=False)
    b = build_bank(tmp_path / "b", entries, consolidate=True)
    try:
        assert len(a.tree) == len(entries)  # no de-duplication without consolidation
        assert a.config.tau_split == 1.0 and b.config.tau_split == 0.3
        assert sum(int(x) for x in b.tree.table.count) == len(entries)  # merged duplicates keep their count
    finally:
        a.close()
        b.close()


@pytest.mark.slow
@pytest.mark.sim
def test_demo_pipeline_end_to_end_at_reduced_size(tmp_path):
    """The whole `make demo` pipeline on a few episodes: every stage runs, results are measured and
    written, and a second run reuses every stage."""
    pytest.importorskip("metaworld")
    cfg = DemoConfig.small().override(["bc_steps=80", "pathway_steps=10", "figures=true"])
    lines: list[str] = []
    summary = run_demo(cfg, tmp_path / "run", progress=False, log=lines.append)
    assert set(summary["variants"]) == set(VARIANTS)
    n_eval = len(cfg.source_tasks) * len(cfg.eval_seeds) * cfg.eval_episodes
    for r in summary["variants"].values():
        assert r["episodes"] == n_eval
        assert 0.0 <= r["success_rate"] <= 1.0 and 0.0 <= r["std"] <= 0.5
        assert set(r["per_task"]) == {f"metaworld:{t}" for t in cfg.source_tasks}
    assert set(summary["cross_task"]) == {"vanilla", "echo"}
    stages = summary["stages"]
    assert {"demos", "policy", "rollouts", "hae", "memory", "pathway", "ablation", "cross_task"} <= set(stages)
    assert all(not s["cached"] for s in stages.values())
    run = tmp_path / "run"
    saved = json.loads((run / "summary.json").read_text())
    assert saved["variants"] == summary["variants"]
    assert (run / "summary.md").read_text().count("|") > 20
    assert (run / "figures" / "icicle.png").stat().st_size > 1000
    # the memory-matters benchmark ran first (in its own process) and its tables lead the printed summary
    assert set(saved["memory_matters"]["arms"]) >= {"vanilla", "short_term", "echo", "wrong_memory"}
    assert saved["lifelong"]["arms"]["echo"]["success_by_trial"] and "alpha_sweep" in saved
    assert (run / "summary.md").read_text().startswith("Memory that matters")
    assert (run / "report.html").stat().st_size > 10_000
    # the retrieval traces of the echo variant are in the format the figures read
    first = json.loads((run / "ablation" / "traces.jsonl").read_text().splitlines()[0])
    assert first["topk"] and all(math.isfinite(h["score"]) for h in first["topk"])
    # memories were built from verified successful rollouts only
    entries = summary["memory"]["inserted"]["entries"]
    assert entries >= 1 and summary["hae"]["pairs"] == entries
    again = run_demo(cfg, run, progress=False, log=lines.append)
    assert all(s["cached"] for s in again["stages"].values())
    assert again["variants"] == summary["variants"]
    assert np.isfinite(summary["wall_s"])


def test_alpha_sweep_refuses_to_sweep_without_retraining():
    """Changing alpha_0 under a proj trained for another value measures a mis-scaled residual: the sweep
    retrains the pathway at every value and needs the episodes to do it on."""
    from echo_vla.eval.stack import run_alpha_sweep

    with pytest.raises(ValueError, match="retrains the pathway"):
        run_alpha_sweep([0.03, 0.3], tasks=["metaworld:reach-v3"], policy="nowhere")
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        run_alpha_sweep([2.0], tasks=["metaworld:reach-v3"], policy="nowhere", train_episodes="x")
