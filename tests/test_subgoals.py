"""Sub-goal tracker, oracle judge and gripper-event judge on synthetic rollouts (no simulator)."""

from __future__ import annotations

import numpy as np

from echo_vla.envs.episodes import Episode, SubgoalEvent
from echo_vla.subgoals import (
    GripperConfig,
    GripperEventJudge,
    OracleJudge,
    SubgoalTracker,
    gate_episode,
    speed_minima,
)
from echo_vla.subgoals.gripper import plan_repeats


def _frames(flags: list[dict[str, bool]]) -> list[dict]:
    return [{"state": np.zeros(3, np.float32), "subgoals": f} for f in flags]


def test_tracker_fires_once_per_subgoal_and_skips_predicates_true_from_the_start():
    judge = OracleJudge(["a", "b", "closed"])
    tr = SubgoalTracker(judge, judge.plan("x"), ordered=False)
    seq = [
        {"a": False, "b": False, "closed": True},  # initial observation: closed already holds
        {"a": True, "b": False, "closed": True},
        {"a": False, "b": True, "closed": True},  # a flickers off: no second event
        {"a": True, "b": True, "closed": False},  # drawer opened...
        {"a": True, "b": True, "closed": True},  # ...and closed again: now it counts
    ]
    frames = _frames(seq)
    tr.arm(frames[0])
    for t, f in enumerate(frames[1:]):
        tr.update(t, f)
    assert [(e.step, e.name) for e in tr.events] == [(0, "a"), (1, "b"), (3, "closed")]
    assert tr.pending == []


def test_ordered_tracker_checks_only_the_next_subgoal_and_strides():
    judge = OracleJudge(["a", "b"])
    tr = SubgoalTracker(judge, ["b", "a"], ordered=True, every=2)
    flags = [{"a": True, "b": False}, {"a": True, "b": False}, {"a": True, "b": True}, {"a": True, "b": True},
             {"a": True, "b": True}]
    for t, f in enumerate(_frames(flags)):
        tr.update(t, f)
    tr.finish(4)
    # "b" first becomes true at t=2 (checked, since 2 % 2 == 0); "a" may only fire after it, at t=4
    assert [(e.step, e.name) for e in tr.events] == [(2, "b"), (4, "a")]


class _Exploding:
    name = "boom"

    def plan(self, instruction, image=None):
        return ["x"]

    def transition(self, frames, subgoal):
        raise RuntimeError("judge crashed")

    def verify(self, episode):
        raise RuntimeError("judge crashed")


def _ep(events, success=True, signals=None, t=10, state=None, instruction="pick the puck"):
    return Episode(instruction=instruction, task="metaworld:pick-place-v3", suite="metaworld",
                   state=np.zeros((t, 39)) if state is None else state, action=np.zeros((t, 4)), success=success,
                   events=[SubgoalEvent(s, n) for s, n in events], signals=signals or {})


def test_a_judge_that_raises_means_no_transition_and_not_verified():
    tr = SubgoalTracker(_Exploding(), ["x"])
    assert tr.update(0, {"state": np.zeros(3)}) == [] and tr.events == []
    ep = _ep([])
    assert gate_episode(_Exploding(), ep) is False and ep.verified is False


def test_oracle_verify_checks_success_and_the_metaworld_flag_chain():
    judge = OracleJudge(["near_object", "grasp_success", "success"],
                        ordered_chain=["near_object", "grasp_success", "success"])
    good = [(2, "near_object"), (5, "grasp_success"), (9, "success")]
    assert judge.verify(_ep(good))
    assert not judge.verify(_ep(good, success=False))
    assert not judge.verify(_ep([(5, "near_object"), (2, "grasp_success"), (9, "success")]))  # grasp before near
    assert not judge.verify(_ep([(2, "near_object"), (5, "grasp_success")]))  # no success event
    assert judge.verify(_ep([(2, "near_object"), (9, "success")]))  # only success is required by default
    strict = OracleJudge(judge.subgoals, ordered_chain=judge.ordered_chain, required=judge.ordered_chain)
    assert not strict.verify(_ep([(2, "near_object"), (9, "success")]))  # a pick without a grasp


def test_oracle_for_metaworld_tasks_uses_the_grasp_chain_only_where_it_means_grasping():
    class _Env:
        def __init__(self, task):
            self.task, self.name = task, f"metaworld:{task}"

        def subgoal_names(self):
            return ["near_object", "grasp_success", "success"]

    pick = OracleJudge.for_env(_Env("pick-place-v3"))
    lever = OracleJudge.for_env(_Env("lever-pull-v3"))
    # lever-pull's expert fires grasp_success before near_object in genuine successes
    lever_success = [(33, "grasp_success"), (68, "near_object"), (80, "success")]
    assert lever.verify(_ep(lever_success, t=81))
    assert not pick.verify(_ep(lever_success, t=81))
    assert not pick.verify(_ep([(3, "near_object"), (9, "success")]))


def test_oracle_verify_for_predicates_needs_all_of_them_at_the_end():
    judge = OracleJudge(["in(a, basket)", "in(b, basket)"])
    end_true = np.r_[np.zeros(8, bool), np.ones(2, bool)]
    ep = _ep([(7, "in(a, basket)")], signals={"in(a, basket)": end_true, "in(b, basket)": end_true})
    assert judge.verify(ep)
    ep.signals["in(b, basket)"] = np.r_[np.zeros(9, bool), [False]]
    assert not judge.verify(ep)
    assert judge.plan("anything") == ["in(a, basket)", "in(b, basket)"]


def _gripper_states(cycles: int, held: float = 0.05) -> np.ndarray:
    """LIBERO-like 8-d states: move, close on an object (width -> held), carry, open, repeated."""
    widths, pos = [], []
    x = 0.0
    for _ in range(cycles):
        widths += [0.078] * 10 + list(np.linspace(0.078, held, 8)) + [held] * 15 + list(np.linspace(held, 0.078, 6)) + [0.078] * 8
    for t in range(len(widths)):
        x += 0.01 if (t // 12) % 2 == 0 else 0.0  # alternating moving / still stretches
        pos.append([x, 0.0, 0.5])
    w = np.asarray(widths)
    s = np.zeros((len(w), 8), np.float32)
    s[:, :3] = pos
    s[:, 6], s[:, 7] = w / 2, -w / 2
    return s


def test_gripper_judge_finds_grasp_and_release_from_proprioception():
    judge = GripperEventJudge(GripperConfig.libero())
    states = _gripper_states(2)
    ep = _ep([], state=states, t=len(states), instruction="put both the soup and the sauce in the basket")
    events = [e for e in judge.segment(ep, with_pauses=False)]
    assert [e.name for e in events] == ["grasp_1", "release_1", "grasp_2", "release_2"]
    cycle = 10 + 8 + 15 + 6 + 8
    # grasp once the fingers have stopped on the object (closing ends at index 17, settled 3 steps later);
    # release once fully open again (opening ends at index 38); events are on the action index (state t-1)
    assert events[0].step == 17 + 3 - 1 and events[1].step == 38 + 3 - 1
    assert events[2].step == events[0].step + cycle
    assert judge.verify(ep)
    ep.success = False
    assert not judge.verify(ep)


def test_gripper_judge_does_not_call_an_empty_close_a_grasp():
    judge = GripperEventJudge(GripperConfig.libero())
    states = _gripper_states(1, held=0.0005)  # closed on nothing
    ep = _ep([], state=states, t=len(states))
    assert [e.name for e in judge.segment(ep, with_pauses=False)] == []
    assert not judge.verify(ep)


def test_speed_minima_and_plan_repeats():
    cfg = GripperConfig.libero()
    states = _gripper_states(1)
    mins = speed_minima(states, cfg)
    # the hand moves for t in [0, 12), is still in [12, 24), moves in [24, 36), still in [36, 48):
    # speed[i] = |p[i+1] - p[i]| first drops to 0 at i = 11 and i = 35
    assert mins == [11, 35]
    assert plan_repeats("put both the alphabet soup and the tomato sauce in the basket") == 2
    assert plan_repeats("put the white mug on the plate and put the pudding to the right") == 2
    assert plan_repeats("pick up the ketchup and place it in the basket") == 1
    assert plan_repeats("put both moka pots on the stove") == 2
    assert plan_repeats("turn on the stove and put the moka pot on it") == 1
