"""Per-episode JSONL results (resume after an interruption) and the paired comparison tables."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli_text import words
from echo_vla.eval.episode_log import EpisodeLog, paired_markdown, paired_tables, protocol_fingerprint
from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate_all
from echo_vla.eval.results import EpisodeOutcome, aggregate


class _CoinPolicy:
    """A stand-in batch policy (the env decides success); counts the rows it is asked to run."""

    chunk_size = 2
    calls: list[int] = []

    def reset(self, instruction, batch, source="", row_seeds=None):
        self.rows = list(row_seeds)
        _CoinPolicy.calls.append(batch)

    def act(self, states):
        return np.zeros((len(states), 2, 4), np.float32)


class _Env:
    """Succeeds at step 1 when its env seed is a multiple of 3."""

    name, suite, task, instruction, max_steps, action_dim = "fake:coin", "fake", "coin", "flip", 3, 4
    init_state = None

    def subgoal_names(self):
        return []

    def reset(self, seed=None, init_state=None):
        self.seed, self.t = seed, 0
        return {"state": np.zeros(2, np.float32), "subgoals": {}, "success": False}

    def step(self, a):
        self.t += 1
        ok = self.seed % 3 == 0
        return {"state": np.zeros(2, np.float32), "subgoals": {}, "success": ok}, 0.0, self.t >= 3, {}

    def close(self):
        pass


def test_interrupted_protocol_resumes_from_the_jsonl(tmp_path, monkeypatch):
    import echo_vla.envs as envs

    monkeypatch.setattr(envs, "make_env", lambda spec, **kw: _Env())
    protocol = ProtocolConfig(tasks=["metaworld:reach-v3"], seeds=[0, 1], episodes=3, batch=2, replan_every=2)
    specs = [VariantSpec("a", lambda s: _CoinPolicy()), VariantSpec("b", lambda s: _CoinPolicy())]
    log = tmp_path / "episodes.jsonl"
    full = evaluate_all(specs, protocol, progress=False, log=None, episode_log=log)
    lines = log.read_text().splitlines()
    assert len(lines) == 12 and {json.loads(x)["variant"] for x in lines} == {"a", "b"}
    # interrupt: keep the first 5 episodes and half of the 6th line
    log.write_text("\n".join(lines[:5]) + "\n" + lines[5][:10])
    _CoinPolicy.calls = []
    again = evaluate_all(specs, protocol, progress=False, log=None, episode_log=log)
    assert sum(_CoinPolicy.calls) == 12 - 5  # only the missing episodes ran
    key = lambda r: sorted((o.task, o.seed, o.trial, o.success, o.steps) for o in r.outcomes)  # noqa: E731
    assert [key(r) for r in again] == [key(r) for r in full]
    # a finished run builds nothing and runs nothing
    _CoinPolicy.calls = []
    evaluate_all(specs, protocol, progress=False, log=None, episode_log=log)
    assert _CoinPolicy.calls == []
    # another protocol must not mix into the file
    with pytest.raises(ValueError, match="other protocol settings"):
        EpisodeLog(log, protocol_fingerprint(ProtocolConfig(tasks=["x"], max_steps=7)))


def test_paired_tables_give_wilson_intervals_and_mcnemar_against_the_baseline():
    base = [EpisodeOutcome("vanilla", "t", 0, i, i < 4, 10) for i in range(20)]
    echo = [EpisodeOutcome("echo", "t", 0, i, i < 4 or 4 <= i < 14, 10) for i in range(20)]
    tables = paired_tables([aggregate("vanilla", base), aggregate("echo", echo)])
    v, e = tables["variants"]
    assert v["success_rate"] == 0.2 and e["success_rate"] == 0.7
    assert v["ci95"] == pytest.approx([0.0807, 0.4160], abs=1e-3)  # Wilson, 4/20
    assert (e["vs_baseline"]["wins"], e["vs_baseline"]["losses"]) == (10, 0)
    assert e["vs_baseline"]["p_value"] == pytest.approx(2 * 0.5 ** 10)
    md = paired_markdown(tables, title="t")
    assert "| echo | 70.0% | [48.1, 85.5] | 20 | 10/0 | 0.00195 | +50.0" in md


def test_compare_cli_pairs_runs_on_their_episodes(tmp_path):
    from typer.testing import CliRunner

    from echo_vla.cli import app

    for variant, wins in (("vanilla", range(2)), ("echo", range(6))):
        log = EpisodeLog(tmp_path / variant / "episodes.jsonl", "fp")
        log.append(EpisodeOutcome(variant, "t", 0, i, i in wins, 5) for i in range(10))
    res = CliRunner().invoke(app, ["compare", str(tmp_path / "vanilla"), str(tmp_path / "echo"),
                                   "--out", str(tmp_path / "cmp")])
    assert res.exit_code == 0, res.output
    table = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    echo = table["variants"][1]
    assert table["baseline"] == "vanilla" and echo["vs_baseline"]["wins"] == 4 and echo["vs_baseline"]["losses"] == 0
    assert echo["vs_baseline"]["p_value"] == pytest.approx(0.125)
    res = CliRunner().invoke(app, ["compare", str(tmp_path)])
    assert res.exit_code == 2 and "no episodes.jsonl" in words(res.output)
