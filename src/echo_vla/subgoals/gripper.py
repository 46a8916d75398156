"""Sub-goal boundaries from proprioception alone: grasp and release events of the gripper and minima of
the end-effector speed. Works for any robot whose state exposes a gripper opening and a hand position."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from echo_vla.envs.episodes import Episode, SubgoalEvent

from .base import Frame, SubgoalTracker


@dataclass
class GripperConfig:
    """Where the gripper opening and the hand position live in ``state``, and the event thresholds.

    ``width = sum(state[i] * sign_i for i in width_index)``; ``open_width`` and ``closed_width`` are the
    opening of the fully open and of the empty, fully closed gripper."""

    width_index: tuple[int, ...] = (6, 7)
    width_sign: tuple[float, ...] = (1.0, -1.0)
    pos_slice: tuple[int, int] = (0, 3)
    open_width: float = 0.078
    closed_width: float = 0.0
    settle_eps: float = 0.0015  # |d width| per step under which the fingers count as stopped
    settle_steps: int = 3
    close_margin: float = 0.1  # grasp: at least this fraction of the stroke closed
    open_margin: float = 0.1  # release: within this fraction of the stroke from fully open
    held_margin: float = 0.05  # grasp: at least this fraction of the stroke from fully closed (object held)
    pause_speed: float = 0.002  # m/step under which a local speed minimum counts as a pause
    pause_min_gap: int = 10

    @classmethod
    def libero(cls) -> GripperConfig:
        """LIBERO's 8-d state: finger joints at 6 and 7 (+0.04 / -0.04 open)."""
        return cls()

    @classmethod
    def metaworld(cls) -> GripperConfig:
        """Meta-World's 39-d state: normalised gripper distance at index 3 (1 open, 0 closed)."""
        return cls(width_index=(3,), width_sign=(1.0,), open_width=1.0, closed_width=0.0, settle_eps=0.02)


def gripper_width(states: np.ndarray, cfg: GripperConfig) -> np.ndarray:
    """Opening ``[T]`` from states ``[T, S]``."""
    states = np.asarray(states, dtype=np.float64)
    return sum(states[:, i] * s for i, s in zip(cfg.width_index, cfg.width_sign, strict=True))


def speed_minima(states: np.ndarray, cfg: GripperConfig) -> list[int]:
    """Steps where the hand speed ``|p[t+1] - p[t]|`` has a local minimum below ``pause_speed``, at least
    ``pause_min_gap`` apart (the first of a flat stretch)."""
    a, b = cfg.pos_slice
    pos = np.asarray(states, dtype=np.float64)[:, a:b]
    if len(pos) < 3:
        return []
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    out: list[int] = []
    for t in range(1, len(speed) - 1):
        if speed[t] < cfg.pause_speed and speed[t] <= speed[t - 1] and speed[t] <= speed[t + 1]:
            if speed[t - 1] >= cfg.pause_speed and (not out or t - out[-1] >= cfg.pause_min_gap):
                out.append(t)
    return out


def plan_repeats(instruction: str) -> int:
    """How many pick-and-place cycles an instruction asks for (a heuristic: one per "put", at least one,
    and two for "both")."""
    text = instruction.lower()
    n = max(1, len(re.findall(r"\bput\b", text)))
    return max(n, 2) if re.search(r"\bboth\b", text) else n


class GripperEventJudge:
    """Proprioceptive judge: ``plan`` is ``["grasp", "release"]`` per pick-and-place cycle; ``transition``
    detects a settled, closed-on-something gripper (grasp) or a re-opened one (release) in the latest
    frames; ``verify`` requires simulator success and at least one grasp, with grasps and releases
    alternating."""

    name = "gripper"
    ordered = True  # grasp_1, release_1, grasp_2, ... in order

    def __init__(self, config: GripperConfig | None = None) -> None:
        self.cfg = config or GripperConfig()

    @classmethod
    def for_env(cls, env: Any) -> GripperEventJudge:
        return cls(GripperConfig.metaworld() if env.name.startswith("metaworld:") else GripperConfig.libero())

    def plan(self, instruction: str, image: Any = None) -> list[str]:
        n = plan_repeats(instruction)
        return [f"{kind}_{i + 1}" for i in range(n) for kind in ("grasp", "release")]

    def _widths(self, frames: Sequence[Frame]) -> np.ndarray:
        return gripper_width(np.stack([np.asarray(f["state"]) for f in frames]), self.cfg)

    def transition(self, frames: Sequence[Frame], subgoal: str) -> bool:
        c = self.cfg
        try:
            if len(frames) < c.settle_steps + 1:
                return False
            w = self._widths(frames[-(c.settle_steps + 1):])
        except Exception:  # noqa: BLE001 - malformed frames are "no transition"
            return False
        stroke = c.open_width - c.closed_width
        settled = bool(np.all(np.abs(np.diff(w)) < c.settle_eps))
        last = float(w[-1])
        if subgoal.startswith("grasp"):
            return (settled and last < c.open_width - c.close_margin * stroke
                    and last > c.closed_width + c.held_margin * stroke)
        if subgoal.startswith("release"):
            return settled and last > c.open_width - c.open_margin * stroke
        return False

    def segment(self, episode: Episode, *, with_pauses: bool = True) -> list[SubgoalEvent]:
        """Offline segmentation of a recorded episode: grasp/release events (and speed-minimum pauses)."""
        tracker = SubgoalTracker(self, self.plan(episode.instruction), ordered=True,
                                 window=self.cfg.settle_steps + 1)
        if episode.num_steps:
            tracker.arm({"state": episode.state[0]})
        # state[t] is the result of action t-1, so a transition seen in state[t] belongs to step t-1.
        for t in range(1, episode.num_steps):
            tracker.update(t - 1, {"state": episode.state[t]})
        events = list(tracker.events)
        if with_pauses:
            events += [SubgoalEvent(step=t, name="pause", source=self.name) for t in speed_minima(episode.state, self.cfg)]
        return sorted(events, key=lambda e: e.step)

    def verify(self, episode: Episode) -> bool:
        if not episode.success:
            return False
        try:
            names = [e.name.split("_")[0] for e in self.segment(episode, with_pauses=False)]
        except Exception:  # noqa: BLE001
            return False
        # grasp, release, grasp, ... strictly alternating from a grasp; the last grasp may be held at the
        # end (Meta-World pick-place succeeds with the puck still in hand)
        return len(names) >= 1 and all(n == ("grasp" if i % 2 == 0 else "release") for i, n in enumerate(names))
