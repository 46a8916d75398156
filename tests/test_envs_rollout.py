"""rollout/collect logic against a tiny in-process environment (no simulator)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import echo_vla.envs as envs
from echo_vla.envs import PolicyOutput, read_episodes
from echo_vla.rollout import collect, load_policy_factory, rollout
from echo_vla.subgoals import OracleJudge


class LineEnv:
    """A point on a line; sub-goals: reach 0.5 ("half") and 1.0 ("goal" = success)."""

    suite = "toy"

    def __init__(self, task: str = "line") -> None:
        self.task, self.name, self.instruction = task, f"toy:{task}", "move to one"
        self.max_steps, self.action_dim = 30, 1
        self.x = 0.0
        self.init_state = None

    def subgoal_names(self):
        return ["half", "goal"]

    def _obs(self):
        sub = {"half": self.x >= 0.5 - 1e-9, "goal": self.x >= 1.0 - 1e-9}
        return {"state": np.array([self.x], np.float32), "subgoals": sub, "success": sub["goal"],
                "instruction": self.instruction}

    def reset(self, seed=None, init_state=None):
        self.x = 0.0
        self.init_state = init_state or 0
        return self._obs()

    def step(self, action):
        self.x = round(self.x + float(np.asarray(action).reshape(-1)[0]), 6)
        obs = self._obs()
        return obs, float(obs["success"]), obs["success"], {}

    def close(self):
        pass


class HiddenPolicy:
    name = "hidden-policy"

    def __init__(self):
        self.seen_keys: set[str] = set()

    def reset(self, instruction):
        return np.array([1.0, 2.0, 3.0])

    def __call__(self, obs):
        self.seen_keys |= set(obs)
        x = float(obs["state"][0])
        return PolicyOutput(action=np.array([0.1]), hidden=np.array([x, 2 * x, 3 * x]))


def test_rollout_records_hidden_states_events_and_verdict():
    env, policy = LineEnv(), HiddenPolicy()
    ep = rollout(env, policy, seed=3, judge=OracleJudge.for_env(env), privileged=False)
    assert ep.num_steps == 10 and ep.success and ep.verified
    assert ep.hidden.shape == (10, 3) and np.allclose(ep.hidden[:, 0], np.arange(10) * 0.1, atol=1e-6)
    assert np.allclose(ep.instruction_hidden, [1, 2, 3])
    # x reaches 0.5 after action 4 and 1.0 after action 9
    assert [(e.step, e.name) for e in ep.events] == [(4, "half"), (9, "goal")]
    assert ep.signals["half"].tolist() == [False] * 4 + [True] * 6
    assert "subgoals" not in policy.seen_keys and "success" not in policy.seen_keys  # no privileged signals
    assert ep.seed == 3 and ep.plan == ["half", "goal"]


def test_a_failed_episode_is_not_verified():
    env = LineEnv()
    ep = rollout(env, lambda obs: np.array([0.02]), seed=0, max_steps=5)
    assert ep.num_steps == 5 and not ep.success and ep.verified is False and ep.hidden is None


def test_inconsistent_hidden_states_are_an_error():
    env = LineEnv()
    calls = iter(range(100))

    def flaky(obs):
        return PolicyOutput(np.array([0.1]), np.zeros(2)) if next(calls) % 2 == 0 else np.array([0.1])

    with pytest.raises(ValueError, match="hidden state"):
        rollout(env, flaky, seed=0)


def test_collect_writes_episodes_and_summary_through_a_policy_factory(tmp_path, monkeypatch):
    monkeypatch.setattr(envs, "make_env", lambda spec, render=False: LineEnv(spec.split(":")[1]))
    out = tmp_path / "run"
    summary = collect(["toy:a", "toy:b"], 2, out, seed=7, policy_factory=lambda env: HiddenPolicy(),
                      progress=False)
    assert summary["tasks"]["toy:a"]["success"] == 2 and summary["mean_success_rate"] == 1.0
    eps = list(read_episodes(out, verified_only=True))
    assert [e.episode_id for e in eps] == ["toy-a-seed7", "toy-a-seed8", "toy-b-seed7", "toy-b-seed8"]
    assert all(e.policy == "hidden-policy" and e.hidden.shape == (10, 3) for e in eps)
    assert json.loads((out / "summary.json").read_text())["seed"] == 7
    collect(["toy:a"], 1, out, seed=7, policy_factory=lambda env: HiddenPolicy(), progress=False)  # append
    assert [e.episode_id for e in read_episodes(out)][-1] == "toy-a-seed7-2"


def test_policy_factory_specs():
    assert load_policy_factory("echo_vla.rollout:make_judge").__name__ == "make_judge"
    for bad in ["nomodule", "echo_vla.rollout:", "echo_vla.rollout:FORMAT_NOPE"]:
        with pytest.raises(ValueError):
            load_policy_factory(bad)
