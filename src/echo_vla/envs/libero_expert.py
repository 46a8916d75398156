"""A privileged scripted pick-and-place controller for LIBERO.

It reads object and region poses from the simulator state (not from images) and, for every goal
predicate of the form ``in(obj, region)`` / ``on(obj, target)``, runs the phases
approach -> descend -> grasp -> lift -> carry -> lower -> release -> retreat with a proportional
controller on the OSC_POSE position deltas (orientation held; grasps from above). Predicates it cannot
act on (``open``, ``close``, ``turnon``, ...) are skipped, so on such tasks it fails by design. Its success
rate per task is measured, not assumed (``docs/envs.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Obs


@dataclass
class PickPlaceConfig:
    """Gains and heights of the scripted controller (metres, OSC action units)."""

    gain: float = 12.0  # action per metre of position error (OSC scales a unit action to 5 cm)
    tolerance: float = 0.012  # a waypoint counts as reached within this distance
    hover: float = 0.12  # approach height above the object's centre
    grasp_offset: float = -0.005  # grasp height relative to the object's centre
    carry_height: float = 0.22  # above the table while carrying
    place_clearance: float = 0.10  # release height above the target's centre for "in" regions
    on_clearance: float = 0.06  # release height above the target's centre for "on" targets
    grip_steps: int = 12  # steps holding the gripper command before moving on
    max_phase_steps: int = 90  # a phase that has not converged by then is abandoned (moves on)


class LiberoPickPlaceExpert:
    """Scripted controller; call ``reset(instruction)`` after ``env.reset`` and then ``expert(obs)``."""

    name = "libero-pickplace-expert"

    def __init__(self, env, config: PickPlaceConfig | None = None) -> None:  # env: LiberoEnv
        self.env = env
        self.cfg = config or PickPlaceConfig()
        self._queue: list[tuple[str, str, str]] = []
        self._phase = 0
        self._phase_t = 0

    # -- privileged geometry -------------------------------------------------------------------------
    def _pos(self, name: str) -> np.ndarray:
        raw = self.env.raw
        if name in raw.obj_body_id:
            return np.array(raw.sim.data.body_xpos[raw.obj_body_id[name]], dtype=np.float64)
        model = raw.sim.model
        try:
            return np.array(raw.sim.data.site_xpos[model.site_name2id(name)], dtype=np.float64)
        except Exception as exc:  # noqa: BLE001 - robosuite raises a bare ValueError for unknown names
            raise ValueError(f"no body or site named {name!r} in this LIBERO scene") from exc

    def _eef(self) -> np.ndarray:
        raw = self.env.raw
        return np.array(raw.sim.data.site_xpos[raw.robots[0].eef_site_id], dtype=np.float64)

    def reset(self, instruction: str = "") -> None:
        self._queue = [(p[0].lower(), p[1], p[2]) for p in self.env.goal
                       if len(p) == 3 and p[0].lower() in ("in", "on")]
        self._phase = 0
        self._phase_t = 0

    def _pending(self, sub: dict[str, bool]) -> tuple[str, str, str] | None:
        from .libero import predicate_name

        while self._queue:
            pred = self._queue[0]
            if sub.get(predicate_name(list(pred)), False) and self._phase == 0:
                self._queue.pop(0)  # already satisfied before we started it
                continue
            return pred
        return None

    def _move(self, target: np.ndarray, grip: float) -> tuple[np.ndarray, bool]:
        err = target - self._eef()
        act = np.zeros(7, dtype=np.float32)
        act[:3] = np.clip(err * self.cfg.gain, -1.0, 1.0)
        act[6] = grip
        return act, bool(np.linalg.norm(err) < self.cfg.tolerance)

    def __call__(self, obs: Obs) -> np.ndarray:
        sub = obs.get("subgoals")
        pred = self._pending(sub if sub is not None else self.env.eval_subgoals())
        if pred is None:
            return np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
        kind, obj, target = pred
        c = self.cfg
        obj_p, tgt_p = self._pos(obj), self._pos(target)
        table_z = min(obj_p[2], tgt_p[2])
        carry_z = table_z + c.carry_height
        place_z = tgt_p[2] + (c.place_clearance if kind == "in" else c.on_clearance)
        open_, close = -1.0, 1.0
        phases = [
            ("approach", np.r_[obj_p[:2], obj_p[2] + c.hover], open_),
            ("descend", np.r_[obj_p[:2], obj_p[2] + c.grasp_offset], open_),
            ("grasp", None, close),
            ("lift", np.r_[obj_p[:2], carry_z], close),
            ("carry", np.r_[tgt_p[:2], carry_z], close),
            ("lower", np.r_[tgt_p[:2], place_z], close),
            ("release", None, open_),
            ("retreat", np.r_[tgt_p[:2], carry_z], open_),
        ]
        name, waypoint, grip = phases[self._phase]
        if waypoint is None:  # hold still with the gripper command until it has acted
            act = np.zeros(7, dtype=np.float32)
            act[6] = grip
            reached = self._phase_t >= c.grip_steps
        else:
            if name in ("lift",):  # keep the held object's xy from the grasp, not the (moving) object
                waypoint = np.r_[self._eef()[:2], carry_z]
            act, reached = self._move(waypoint, grip)
        self._phase_t += 1
        if reached or self._phase_t >= c.max_phase_steps:
            self._phase += 1
            self._phase_t = 0
            if self._phase == len(phases):
                self._phase = 0
                self._queue.pop(0)
        return act
