"""Meta-World through the project interface: the real simulator, physics only (a few short episodes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from cli_text import words
from echo_vla.envs import expert_for, make_env, read_episodes  # noqa: E402
from echo_vla.envs.metaworld import ML10_TEST, ML10_TRAIN, MT10  # noqa: E402
from echo_vla.rollout import rollout  # noqa: E402
from echo_vla.subgoals import GripperEventJudge, OracleJudge  # noqa: E402

pytestmark = pytest.mark.sim


def test_task_lists_match_metaworld():
    import metaworld.env_dict as d

    assert MT10 == list(d.MT10_V3)
    assert ML10_TRAIN == list(d.ML10_V3["train"]) and ML10_TEST == list(d.ML10_V3["test"])


def test_env_contract_and_variants():
    env = make_env("metaworld:pick-place-v3")
    try:
        assert (env.action_dim, env.max_steps) == (4, 500)
        obs = env.reset(seed=0)
        assert obs["state"].shape == (39,) and obs["state"].dtype == np.float32
        assert set(obs["subgoals"]) == {"near_object", "grasp_success", "success"} and obs["success"] is False
        obs2, reward, done, info = env.step(np.zeros(4))
        assert isinstance(reward, float) and not done and "grasp_success" in info
        other = env.reset(seed=0, init_state=7)
        assert not np.allclose(other["state"][4:7], obs["state"][4:7])  # another object placement
        with pytest.raises(ValueError, match="init_state"):
            env.reset(init_state=50)
    finally:
        env.close()
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        make_env("metaworld:no-such-task-v3")


def test_hidden_goal_and_initial_frame_options():
    """The memory-matters observation: the goal is zeroed for the policy, the first frame rides along, the
    expert still sees everything, and another variant_seed draws other configurations."""
    plain = make_env("metaworld:reach-v3")
    env = make_env("metaworld:reach-v3", hide_goal=True, initial_obs=True)
    other = make_env("metaworld:reach-v3", hide_goal=True, initial_obs=True, variant_seed=7)
    try:
        full = plain.reset(seed=0, init_state=3)["state"]
        obs = env.reset(seed=0, init_state=3)
        assert env.state_dim == 57 and obs["state"].shape == (57,)
        assert np.all(obs["state"][36:39] == 0.0) and np.abs(full[36:39]).sum() > 0.1
        np.testing.assert_allclose(obs["privileged_state"], full)
        np.testing.assert_allclose(env.goal, full[36:39])
        np.testing.assert_allclose(obs["state"][39:], full[:18])  # the first frame
        expert = expert_for(env)
        for _ in range(15):
            obs, _, done, _ = env.step(expert(obs))
        assert not np.allclose(obs["state"][:3], full[:3])  # the hand moved ...
        np.testing.assert_allclose(obs["state"][39:], full[:18])  # ... the first frame did not
        ep = rollout(env, expert_for(env), seed=0, init_state=3, max_steps=150)
        assert ep.success and ep.state.shape[1] == 57 and np.all(ep.state[:, 36:39] == 0.0)
        moved = other.reset(seed=0, init_state=3)
        assert not np.allclose(moved["privileged_state"][36:39], full[36:39])  # another draw of goals
    finally:
        for e in (plain, env, other):
            e.close()
    with pytest.raises(ValueError, match="variant_seed"):
        make_env("metaworld:reach-v3", variant_seed=-1)


@pytest.mark.parametrize("task", ["pick-place-v3", "drawer-open-v3"])
def test_expert_succeeds_with_subgoal_events_in_order(task):
    env = make_env(f"metaworld:{task}")
    expert = expert_for(env)
    judge = OracleJudge.for_env(env)
    try:
        for seed in range(3):
            ep = rollout(env, expert, seed=seed, judge=judge)
            assert ep.success and ep.verified, (task, seed)
            steps = {e.name: e.step for e in ep.events}
            assert "near_object" in steps and "success" in steps
            assert steps["near_object"] <= steps.get("grasp_success", steps["success"]) <= steps["success"]
            assert steps["success"] == ep.num_steps - 1  # the episode ends on success
            assert ep.signals["success"][-1] and not ep.signals["success"][0]
            if task == "pick-place-v3":
                assert steps["near_object"] < steps["grasp_success"] < steps["success"]
                # proprioception alone also sees the grasp, after the hand reached the puck
                gripper = GripperEventJudge.for_env(env).segment(ep, with_pauses=False)
                grasp = [e.step for e in gripper if e.name.startswith("grasp")]
                assert grasp and steps["near_object"] <= grasp[0] <= steps["success"]
    finally:
        env.close()


def test_collect_cli_writes_readable_episodes(tmp_path):
    from typer.testing import CliRunner

    from echo_vla.cli import app

    out = tmp_path / "collect"
    res = CliRunner().invoke(app, ["collect", "--env", "metaworld:reach-v3", "--episodes", "2", "--out", str(out),
                                   "--seed", "5"])
    assert res.exit_code == 0, res.output
    eps = list(read_episodes(out))
    assert [e.seed for e in eps] == [5, 6] and all(e.success for e in eps)
    assert [e.episode_id for e in eps] == ["metaworld-reach-v3-seed5", "metaworld-reach-v3-seed6"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tasks"]["metaworld:reach-v3"]["success"] == 2
    bad = CliRunner().invoke(app, ["collect", "--env", "nope", "--out", str(out)])
    assert bad.exit_code != 0 and "bad environment spec" in words(bad.output)


@pytest.mark.parametrize("task", ["pick-place-v3", "push-v3"])
def test_fast_contact_test_is_bit_identical_to_metaworlds(task):
    """The vectorised ``touching_object`` (the reward's grasp test) gives Meta-World's own answer at every
    step, so trajectories, rewards and sub-goal flags are unchanged bit for bit; the expert's noisy
    actions make the pads touch and leave the object."""
    from echo_vla.envs.metaworld import MetaWorldEnv

    runs, touching = {}, 0
    for fast in (False, True):
        env = MetaWorldEnv(task, max_steps=100, fast_contacts=fast)
        expert, rng, rows = expert_for(env), np.random.default_rng(0), []
        try:
            for v in range(2):
                obs = env.reset(seed=v, init_state=v)
                for _ in range(100):
                    obs, reward, _, info = env.step(expert(obs) + rng.normal(0.0, 0.3, 4))
                    if fast:
                        ours = env.raw.touching_main_object
                        theirs = type(env.raw).touching_object(env.raw, env.raw._get_id_main_object())
                        assert ours == theirs
                        touching += bool(ours)
                    rows.append((obs["privileged_state"], reward, info["grasp_success"], info["success"]))
        finally:
            env.close()
        runs[fast] = rows
    assert touching > 0  # the test saw the pads on the object, not only the trivial "no contact" case
    for slow, fast in zip(runs[False], runs[True], strict=True):
        assert np.array_equal(slow[0], fast[0]) and slow[1:] == fast[1:]


def test_quat_from_matrix_is_scipys_bit_for_bit():
    """The observation's object quaternion without scipy's Rotation object: equal to
    ``Rotation.from_matrix(m).as_quat()`` on random rotations, every branch of Shepperd's method (the trace and
    each diagonal entry largest, ties at the identity and at 180-degree turns), and the inputs scipy
    orthogonalises or rejects, which go to scipy itself."""
    from scipy.spatial.transform import Rotation

    from echo_vla.envs.metaworld import quat_from_matrix

    mats = list(Rotation.random(20000, random_state=3).as_matrix())
    mats += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    mats += [Rotation.from_euler(ax, a).as_matrix() for ax in "xyz" for a in np.linspace(-np.pi, np.pi, 181)]
    cases = {int(np.argmax([m[0, 0], m[1, 1], m[2, 2], np.trace(m)])) for m in mats}
    assert cases == {0, 1, 2, 3}
    for m in mats:
        assert np.array_equal(quat_from_matrix(m), Rotation.from_matrix(m).as_quat())
    skewed = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix() * 1.01  # not orthogonal: scipy's SVD path
    assert np.array_equal(quat_from_matrix(skewed), Rotation.from_matrix(skewed).as_quat())
    with pytest.raises(ValueError, match="determinant"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))  # a reflection: scipy's own error


@pytest.mark.parametrize("task", ["reach-v3", "push-v3", "pick-place-v3", "door-open-v3"])
def test_fast_observation_is_bit_identical_to_metaworlds(task):
    """``fast_obs`` (the quaternion without scipy's object, no split / hstack chain) leaves the float64
    observation, the reward and the flags of every step of noisy expert rollouts exactly as Meta-World
    computes them."""
    from echo_vla.envs.metaworld import MetaWorldEnv

    runs = {}
    for fast in (False, True):
        env = MetaWorldEnv(task, max_steps=80, fast_obs=fast)
        expert, rng, rows = expert_for(env), np.random.default_rng(1), []
        try:
            assert (env.raw.__dict__.get("_get_curr_obs_combined_no_goal") is not None) == fast
            for v in range(2):
                obs = env.reset(seed=v, init_state=v)
                rows.append((env._last_raw.copy(), 0.0, None, None))
                for _ in range(80):
                    obs, reward, _, info = env.step(expert(obs) + rng.normal(0.0, 0.3, 4))
                    rows.append((env._last_raw.copy(), reward, info["grasp_success"], info["success"]))
        finally:
            env.close()
        runs[fast] = rows
    for slow, fast in zip(runs[False], runs[True], strict=True):
        assert slow[0].dtype == fast[0].dtype == np.float64
        assert np.array_equal(slow[0], fast[0]) and slow[1:] == fast[1:]
