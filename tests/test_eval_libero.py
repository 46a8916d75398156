"""The LIBERO demo pipeline (`echo-vla demo --env libero`): held-out init states, privileged object state,
and the whole pipeline at a tiny size."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echo_vla.eval.demo import ENV_PROFILES, LIBERO_OBJECT_SLOTS, DemoConfig, run_demo
from echo_vla.eval.protocols import ProtocolConfig
from echo_vla.fusion import VARIANTS


def test_libero_demo_states_are_disjoint_and_evaluation_uses_held_out_init_states():
    prof = ENV_PROFILES["libero"]
    demo, mem, ev = set(prof.demo_states), set(prof.memory_states), set(prof.eval_states)
    assert demo.isdisjoint(mem) and demo.isdisjoint(ev) and mem.isdisjoint(ev)
    assert demo | mem | ev == set(range(50))  # LIBERO's 50 official init states per task
    p = prof.protocol(["libero:libero_object:0"], (0, 1), 4, 200, 5)
    assert p.env_seeds("libero:libero_object:0", 0) == [35, 36, 37, 38]
    assert p.env_seeds("libero:libero_object:0", 1) == [35, 36, 37, 38]  # trial i -> init state 35 + i
    assert p.env_kwargs == {"object_state": True, "object_slots": LIBERO_OBJECT_SLOTS}
    # the official protocol is unchanged: trial i -> init state i
    assert ProtocolConfig(tasks=["libero:libero_10:0"], episodes=3).env_seeds("libero:libero_10:0", 2) == [0, 1, 2]
    with pytest.raises(ValueError, match="init_offset"):
        ProtocolConfig(tasks=["libero:libero_10:0"], init_offset=-1)


def test_libero_demo_config_has_its_own_defaults_and_rejects_overlap():
    cfg = DemoConfig(env="libero")
    assert cfg.source_tasks and all(t.startswith("libero_object:") for t in cfg.source_tasks)
    assert set(cfg.target_tasks).isdisjoint(cfg.source_tasks)
    assert cfg.cross_max_steps > cfg.max_steps and cfg.memory_source == "rollouts+demos"
    # switching env through overrides starts from that env's defaults, then applies the rest
    switched = DemoConfig().override(["env=libero", "bc_steps=7"])
    assert switched.source_tasks == cfg.source_tasks and switched.bc_steps == 7
    assert DemoConfig().source_tasks[0] == "reach-v3" and DemoConfig().cross_max_steps is None
    with pytest.raises(ValueError, match="held-out init states 35-49"):
        DemoConfig(env="libero", eval_episodes=16)
    with pytest.raises(ValueError, match="disjoint"):
        DemoConfig(env="libero", rollouts_per_task=11)
    with pytest.raises(ValueError, match="unknown env"):
        DemoConfig(env="robosuite")
    with pytest.raises(ValueError, match="memory_source"):
        DemoConfig(memory_source="everything")


@pytest.mark.sim
def test_object_state_appends_goal_object_positions_and_keeps_default_observation():
    pytest.importorskip("libero.libero")
    from echo_vla.envs import make_env

    env = make_env("libero:libero_10:0", object_state=True, object_slots=4)
    try:
        obs = env.reset(seed=3)
        assert env.objects == ["alphabet_soup_1", "basket_1_contain_region", "tomato_sauce_1"]
        assert obs["state"].shape == (8 + 3 * 4,) and env.state_dim == 20
        raw = env.raw
        soup = raw.sim.data.body_xpos[raw.obj_body_id["alphabet_soup_1"]]
        np.testing.assert_allclose(obs["state"][8:11], soup, atol=1e-6)
        np.testing.assert_array_equal(obs["state"][17:], 0.0)  # the padded slot
        basket = raw.sim.data.site_xpos[raw.sim.model.site_name2id("basket_1_contain_region")]
        np.testing.assert_allclose(obs["state"][11:14], basket, atol=1e-6)
        assert env.init_state == 3
    finally:
        env.close()
    with pytest.raises(ValueError, match="cannot hold them"):
        make_env("libero:libero_10:0", object_state=True, object_slots=2)
    with pytest.raises(ValueError, match="needs object_state"):
        make_env("libero:libero_10:0", object_slots=3)


class _Still:
    """A batch policy that holds still with the gripper open (for recording tests)."""

    chunk_size = 4

    def reset(self, instruction, batch):
        self.batch = batch

    def act(self, states):
        a = np.zeros((len(states), 4, 7), np.float32)
        a[..., 6] = -1.0
        return a

    def hidden(self, states):
        return np.ones((len(states), 5), np.float32)

    def instruction_hidden(self):
        return np.zeros(5, np.float32)


@pytest.mark.sim
def test_recorded_libero_batch_rollouts_keep_init_states_and_per_step_signals():
    """LIBERO's oracle check reads the last frame of every goal predicate's signal: batched rollouts must
    record them (as echo_vla.rollout does), or no policy rollout could ever be verified."""
    pytest.importorskip("libero.libero")
    from echo_vla.eval.rollouts import run_batch

    res = run_batch("libero:libero_object:0", [40, 41], _Still(), max_steps=6, record=True, init_states=[40, 41],
                    env_kwargs={"object_state": True, "object_slots": 3})
    for ep, init in zip(res.episodes, [40, 41], strict=True):
        assert ep.init_state == init and ep.state.shape == (6, 17) and ep.hidden.shape == (6, 5)
        assert set(ep.signals) == {"in(alphabet_soup_1, basket_1_contain_region)"}
        assert ep.signals["in(alphabet_soup_1, basket_1_contain_region)"].shape == (6,)
        assert not ep.success and ep.verified is False
    with pytest.raises(ValueError, match="init states"):
        run_batch("libero:libero_object:0", [40, 41], _Still(), init_states=[40])



@pytest.mark.slow
@pytest.mark.sim
def test_libero_demo_pipeline_end_to_end_at_tiny_size(tmp_path):
    """`echo-vla demo --env libero --small`: every stage runs on LIBERO with object-state observations, the
    memory comes from verified episodes only, evaluation uses held-out init states, and a re-run is cached."""
    pytest.importorskip("libero.libero")
    from echo_vla.envs import read_episodes

    cfg = DemoConfig.small("libero")
    run = tmp_path / "run"
    summary = run_demo(cfg, run, progress=False, log=lambda s: None)
    assert set(summary["variants"]) == set(VARIANTS)
    n_eval = len(cfg.source_tasks) * len(cfg.eval_seeds) * cfg.eval_episodes
    for r in summary["variants"].values():
        assert r["episodes"] == n_eval and 0.0 <= r["success_rate"] <= 1.0
        assert set(r["per_task"]) == {f"libero:{t}" for t in cfg.source_tasks}
        assert 0 < r["mean_steps"] <= cfg.max_steps
    assert set(summary["cross_task"]) == {"vanilla", "echo"}
    for r in summary["cross_task"].values():
        assert r["episodes"] == len(cfg.target_tasks) * len(cfg.eval_seeds) * cfg.cross_episodes
        assert 0 < r["mean_steps"] <= cfg.cross_max_steps
    width = ENV_PROFILES["libero"].state_dim
    demos = list(read_episodes(run / "demos" / "episodes"))
    assert [e.init_state for e in demos] == list(range(cfg.demos_per_task))
    assert all(e.state.shape[1] == width and e.action.shape[1] == 7 for e in demos)
    assert any(e.success and e.verified for e in demos)  # the privileged controller solves Object task 0
    rolls = list(read_episodes(run / "rollouts" / "episodes"))
    assert sorted(e.init_state for e in rolls) == [25, 26]
    assert all(e.hidden is not None and e.hidden.shape[0] == e.state.shape[0] for e in rolls)
    # memories: one per sub-goal event of the verified successful episodes (rollouts + re-encoded demos)
    verified = [e for e in [*demos, *rolls] if e.success and e.verified and e.events]
    entries = summary["memory"]["inserted"]["entries"]
    assert entries == sum(len(e.events) for e in verified) == summary["hae"]["pairs"]
    assert (run / "figures" / "icicle.png").stat().st_size > 1000
    outcomes = json.loads((run / "ablation" / "results.json").read_text())[0]["outcomes"]
    assert {o["trial"] for o in outcomes} == set(range(cfg.eval_episodes))
    again = run_demo(cfg, run, progress=False, log=lambda s: None)
    assert all(s["cached"] for s in again["stages"].values())
    assert again["variants"] == summary["variants"]


def _rot(axis_angle):
    """Rodrigues' formula (test helper)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    th = np.linalg.norm(v)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def test_rotation_log_inverts_rodrigues():
    from echo_vla.eval.demo import rotation_log

    for v in ([0.3, -0.2, 0.1], [0.0, 0.0, 1.2], [-0.01, 0.02, 0.0]):
        np.testing.assert_allclose(rotation_log(_rot(v)), v, atol=1e-9)
    np.testing.assert_array_equal(rotation_log(np.eye(3)), 0.0)


def test_corrective_expert_labels_are_clean_and_rotate_the_hand_back():
    from types import SimpleNamespace

    from echo_vla.eval.demo import CorrectiveExpert

    xmat = np.zeros((1, 9))
    raw = SimpleNamespace(sim=SimpleNamespace(data=SimpleNamespace(site_xmat=xmat)),
                          robots=[SimpleNamespace(eef_site_id=0)])

    class Fake:
        env = SimpleNamespace(raw=raw)

        def reset(self, instruction):
            pass

        def __call__(self, obs):
            return np.array([0.5, -0.5, 0.0, 0, 0, 0, 1.0], dtype=np.float32)

    r0 = _rot([np.pi - 0.1, 0.05, 0.0])  # a hand pointing down, as in LIBERO
    xmat[0] = r0.reshape(-1)
    actor = CorrectiveExpert(Fake(), std=0.1, seed=0, rot_gain=0.5)
    actor.reset("task")
    first = actor({})
    np.testing.assert_allclose(actor.labels[0], [0.5, -0.5, 0.0, 0, 0, 0, 1.0], atol=1e-6)  # no drift: no rotation
    assert np.abs(first[:6] - actor.labels[0][:6]).max() > 0 and first[6] == 1.0  # noise, never on the gripper
    drift = np.array([0.0, 0.0, 0.2])
    xmat[0] = (_rot(drift) @ r0).reshape(-1)  # the hand turned 0.2 rad about world z
    actor({})
    np.testing.assert_allclose(actor.labels[1][3:6], -0.5 * drift / 0.5, atol=1e-6)  # command the turn back
    np.testing.assert_allclose(actor.labels[1][:3], [0.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="demo_noise"):
        CorrectiveExpert(Fake(), std=-1.0, seed=0)
    with pytest.raises(ValueError, match="LIBERO-only"):
        DemoConfig(demo_noise=0.1)
