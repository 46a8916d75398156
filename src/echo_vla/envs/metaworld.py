"""Meta-World (v3, ``metaworld==3.1.1``) behind the project's ``Env`` interface.

``metaworld`` and ``mujoco`` are imported only when an environment is built. The observation ``state`` is
Meta-World's 39-d vector (hand xyz, gripper opening, object poses, goal); actions are 4-d (hand xyz
delta, gripper effort; +1 closes). Sub-goal signals are the step ``info`` flags ``near_object``,
``grasp_success`` and ``success``.

Partial observability (the memory-matters benchmark, ``docs/eval.md``): ``hide_goal=True`` zeroes the goal
coordinates (``state[36:39]``) in what the policy sees, so a policy cannot know where the goal is from its
observation; ``initial_obs=True`` appends the episode's first frame (hand, gripper, objects: the first 18
coordinates as seen at reset) to every observation, the scene as it was when the task was given, the way a
multi-frame VLA prefix keeps its first image. ``obs["privileged_state"]`` always holds the full 39-d vector for
scripted experts and judges. ``variant_seed`` picks another set of 50 goal/object variations (Meta-World's
``MT1(task, seed=variant_seed)``), so protocols can draw many distinct configurations.

``fast_contacts=True`` (the default) replaces Meta-World's per-contact Python loop in ``touching_object`` (the
grasp test every pick / push reward runs each step) by array masks with the same sums in the same order: the
same answer bit for bit (``tests/test_envs_metaworld.py``), a step ~1.2x faster on the demo's tasks.
``fast_obs=True`` (the default) builds the observation without scipy's ``Rotation`` object per step (the object
quaternion by :func:`quat_from_matrix`, scipy's own arithmetic on a plain 3x3) and without ``np.split`` /
``np.hstack`` chains: the same observation bit for bit.
"""

from __future__ import annotations

import functools
import math
import os
import types
from typing import Any

import numpy as np

from .base import Obs, rotate_180

# Task lists of the standard benchmarks (checked against metaworld.env_dict by tests/test_envs_metaworld.py).
MT10 = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
]
ML10_TRAIN = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3", "button-press-topdown-v3",
    "peg-insert-side-v3", "window-open-v3", "sweep-v3", "basketball-v3",
]
ML10_TEST = ["drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3"]
SUITES = {"mt10": MT10, "ml10_train": ML10_TRAIN, "ml10_test": ML10_TEST}

# Meta-World has no language; these are the task descriptions used as instructions.
INSTRUCTIONS = {
    "reach-v3": "reach the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button from the top",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "sweep-v3": "sweep the puck off the table",
    "sweep-into-v3": "sweep the puck into the hole",
    "basketball-v3": "dunk the basketball into the basket",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "lever-pull-v3": "pull the lever up",
}
SUBGOAL_FLAGS = ("near_object", "grasp_success", "success")
NUM_VARIANTS = 50  # goal/object variations per task in MT1
GOAL_SLICE = slice(36, 39)  # the goal position in the 39-d observation
FRAME_DIMS = 18  # hand xyz, gripper, object 1 pose (7), object 2 pose (7): one frame without the goal


def _touching_object(env: Any, object_geom_id: int) -> bool:
    """Meta-World's ``SawyerXYZEnv.touching_object`` (both finger pads press on the object) without building a
    Python object per contact: the pad/object contacts are selected on the contact arrays, and their normal
    forces are summed in contact order exactly as Meta-World sums them, so the result is bit-identical. The
    per-contact loop was a quarter of a push / pick-place step (the reward calls it every step)."""
    model_id = id(env.model)
    ids = env.__dict__.get("_echo_pad_ids")
    if ids is None or ids[0] != model_id:
        ids = (model_id, env.data.geom("leftpad_geom").id, env.data.geom("rightpad_geom").id)
        env.__dict__["_echo_pad_ids"] = ids
    contact = env.data.contact
    g1, g2 = np.asarray(contact.geom1), np.asarray(contact.geom2)
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    force, address = env.data.efc_force, np.asarray(contact.efc_address)
    for pad in ids[1:]:
        rows = np.flatnonzero(on_object & ((g1 == pad) | (g2 == pad)))
        if not 0 < sum(force[address[i]] for i in rows):
            return False
    return True


def quat_from_matrix(matrix: Any) -> np.ndarray:
    """``scipy.spatial.transform.Rotation.from_matrix(matrix).as_quat()`` (scalar last) for one 3x3 rotation,
    bit for bit, in ~2 us instead of ~95 us: Shepperd's method as scipy computes it (the largest of the
    diagonal and the trace picks the case, first maximum on ties), then the quaternion divided by its norm.

    Only a matrix that scipy would take as it is (orthogonal to far inside scipy's ``atol=1e-12`` test,
    positive determinant) takes this path; any other input goes to scipy itself, which orthogonalises it by SVD
    or raises, so the answer is always scipy's (``tests/test_envs_metaworld.py`` compares them on 200,000 random
    rotations and the degenerate cases)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape == (3, 3):
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.ravel().tolist()
        r0, r1, r2 = (m00, m01, m02), (m10, m11, m12), (m20, m21, m22)

        def dot(a: tuple[float, ...], b: tuple[float, ...]) -> float:
            return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

        off = max(abs(dot(r0, r1)), abs(dot(r0, r2)), abs(dot(r1, r2)))
        diag = max(abs(dot(r0, r0) - 1.0), abs(dot(r1, r1) - 1.0), abs(dot(r2, r2) - 1.0))
        det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
        if off <= 1e-13 and diag <= 1e-9 and det > 0.5 and all(map(math.isfinite, (off, diag, det))):
            tr = m00 + m11 + m22
            decision = (m00, m11, m22, tr)
            case = max(range(4), key=decision.__getitem__)
            if case == 0:
                q = (1 - tr + 2 * m00, m10 + m01, m20 + m02, m21 - m12)
            elif case == 1:
                q = (m10 + m01, 1 - tr + 2 * m11, m21 + m12, m02 - m20)
            elif case == 2:
                q = (m20 + m02, m21 + m12, 1 - tr + 2 * m22, m10 - m01)
            else:
                q = (m21 - m12, m02 - m20, m10 - m01, 1 + tr)
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(matrix).as_quat()


class _QuatOnly:
    """What Meta-World's ``_get_quat_objects`` reads of ``Rotation.from_matrix(m)``: ``as_quat()``."""

    __slots__ = ("_matrix",)

    def __init__(self, matrix: Any) -> None:
        self._matrix = matrix

    def as_quat(self) -> np.ndarray:
        return quat_from_matrix(self._matrix)


class _FastRotation:
    """Stands in for scipy's ``Rotation`` inside one environment's ``_get_quat_objects``: ``from_matrix`` of
    one 3x3 defers to :func:`quat_from_matrix`; every other use is scipy's."""

    @staticmethod
    def from_matrix(matrix: Any, **kwargs: Any) -> Any:
        from scipy.spatial.transform import Rotation

        if kwargs or np.shape(matrix) != (3, 3):
            return Rotation.from_matrix(matrix, **kwargs)
        return _QuatOnly(matrix)

    def __getattr__(self, name: str) -> Any:  # pragma: no cover - Meta-World v3 uses from_matrix only
        from scipy.spatial.transform import Rotation

        return getattr(Rotation, name)


def _fast_quat_method(env: Any) -> Any:
    """The environment class's own ``_get_quat_objects``, its global ``Rotation`` bound to
    :class:`_FastRotation` (a copy of the function: Meta-World's module is not touched)."""
    orig = type(env)._get_quat_objects
    fn = getattr(orig, "__func__", orig)
    if "Rotation" not in fn.__code__.co_names:
        return None  # this task reads its quaternion another way: leave it alone
    patched = types.FunctionType(fn.__code__, {**fn.__globals__, "Rotation": _FastRotation()}, fn.__name__,
                                 fn.__defaults__, fn.__closure__)
    return types.MethodType(patched, env)


def _curr_obs_no_goal(env: Any) -> np.ndarray:
    """Meta-World's ``SawyerXYZEnv._get_curr_obs_combined_no_goal`` (hand xyz, gripper opening, then each
    object's position and quaternion, zero-padded to 14) with slice assignments in place of its
    ``np.split`` / ``np.hstack`` chain: the same float64 values bit for bit."""
    pos_hand = env.get_endeff_pos()
    finger_right, finger_left = env.data.body("rightclaw"), env.data.body("leftclaw")
    gripper = np.clip(np.linalg.norm(finger_right.xpos - finger_left.xpos) / 0.1, 0.0, 1.0)
    obj_pos, obj_quat = env._get_pos_objects(), env._get_quat_objects()
    if len(obj_pos) % 3 or len(obj_quat) % 4 or len(obj_pos) // 3 != len(obj_quat) // 4:
        return type(env)._get_curr_obs_combined_no_goal(env)  # Meta-World's own code (and its assertions)
    out = np.zeros(4 + env._obs_obj_max_len)
    out[:3] = pos_hand
    out[3] = gripper
    for k in range(len(obj_pos) // 3):
        out[4 + 7 * k: 7 + 7 * k] = obj_pos[3 * k: 3 * k + 3]
        out[7 + 7 * k: 11 + 7 * k] = obj_quat[4 * k: 4 * k + 4]
    return out


def instruction_for(task: str) -> str:
    """The instruction for a Meta-World task name (a generic phrase for tasks without a curated one)."""
    return INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


def all_tasks() -> list[str]:
    """All 50 Meta-World v3 task names (needs metaworld)."""
    import metaworld.env_dict as env_dict

    return list(env_dict.ALL_V3_ENVIRONMENTS)


@functools.cache
def _mt1(task: str, seed: int = 0) -> Any:
    """The task's MT1 benchmark (its 50 goal variations drawn with ``seed``). Building it samples every
    variation, which costs about a second; the read-only result is shared by all environments of the task."""
    import metaworld

    return metaworld.MT1(task, seed=seed)


class MetaWorldEnv:
    """One Meta-World task. ``reset(seed, init_state)``: ``init_state`` picks one of the task's 50 fixed
    goal/object variations (default ``seed % 50``); ``seed`` seeds the simulator."""

    suite = "metaworld"

    def __init__(self, task: str, *, render: bool = False, camera: str = "corner2", image_size: int = 224,
                 max_steps: int | None = None, hide_goal: bool = False, initial_obs: bool = False,
                 variant_seed: int = 0, fast_contacts: bool = True, fast_obs: bool = True) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import metaworld

        if task not in metaworld.MT1.ENV_NAMES:
            raise ValueError(f"unknown Meta-World task {task!r}; e.g. {', '.join(MT10[:4])}, ...")
        if int(variant_seed) < 0:
            raise ValueError(f"variant_seed must be >= 0, got {variant_seed}")
        self.task = task
        self.name = f"metaworld:{task}"
        self.instruction = instruction_for(task)
        self.render = render
        self.hide_goal, self.initial_obs, self.variant_seed = bool(hide_goal), bool(initial_obs), int(variant_seed)
        self._bench = _mt1(task, self.variant_seed)
        kwargs: dict[str, Any] = {}
        if render:
            kwargs = {"render_mode": "rgb_array", "camera_name": camera, "width": image_size, "height": image_size}
        self._env = self._bench.train_classes[task](**kwargs)
        if fast_contacts:
            self._env.touching_object = types.MethodType(_touching_object, self._env)
        if fast_obs:
            quat = _fast_quat_method(self._env)
            if quat is not None:
                self._env._get_quat_objects = quat
            self._env._get_curr_obs_combined_no_goal = types.MethodType(_curr_obs_no_goal, self._env)
        self.max_steps = int(max_steps or self._env.max_path_length)  # 500
        self.action_dim = int(self._env.action_space.shape[0])
        self._last_raw: np.ndarray | None = None
        self._first: np.ndarray | None = None
        self._t = 0
        self.init_state: int | None = None

    @property
    def goal(self) -> np.ndarray:
        """The current configuration's goal position (privileged: hidden from the policy by ``hide_goal``)."""
        if self._last_raw is None:
            raise RuntimeError("call reset() before reading the goal")
        return np.asarray(self._last_raw[GOAL_SLICE], dtype=np.float32).copy()

    @property
    def state_dim(self) -> int:
        """Width of ``obs["state"]``: 39, plus 18 with ``initial_obs``."""
        return 39 + (FRAME_DIMS if self.initial_obs else 0)

    @property
    def raw(self) -> Any:
        """The underlying Meta-World environment (for privileged access by experts and judges)."""
        return self._env

    def subgoal_names(self) -> list[str]:
        return list(SUBGOAL_FLAGS)

    def _obs(self, raw: np.ndarray, info: dict[str, Any]) -> Obs:
        full = np.asarray(raw, dtype=np.float32)
        state = full.copy()
        if self.hide_goal:
            state[GOAL_SLICE] = 0.0
        if self.initial_obs:
            state = np.concatenate([state, self._first])
        obs: Obs = {
            "state": state,
            "privileged_state": full,
            "subgoals": {k: bool(info.get(k, 0.0) > 0.5) for k in SUBGOAL_FLAGS},
            "success": bool(info.get("success", 0.0) > 0.5),
            "instruction": self.instruction,
        }
        if self.render:
            obs["image"] = rotate_180(self._env.render())  # Meta-World's offscreen frames come out rotated
        return obs

    def reset(self, seed: int | None = None, init_state: int | None = None) -> Obs:
        seed = 0 if seed is None else int(seed)
        variant = seed % NUM_VARIANTS if init_state is None else int(init_state)
        if not 0 <= variant < NUM_VARIANTS:
            raise ValueError(f"init_state must be in [0, {NUM_VARIANTS}), got {variant}")
        self._env.set_task(self._bench.train_tasks[variant])
        raw, _ = self._env.reset(seed=seed)
        self._last_raw = raw
        self._first = np.asarray(raw[:FRAME_DIMS], dtype=np.float32).copy()
        self._t = 0
        self.init_state = variant
        try:  # the reset returns no info; evaluate the flags of the initial state (some start true)
            _, info = self._env.evaluate_state(raw, np.zeros(self.action_dim, dtype=np.float32))
        except NotImplementedError:
            info = {}
        return self._obs(raw, info)

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]:
        if self._last_raw is None:
            raise RuntimeError("call reset() before step()")
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(self.action_dim), -1.0, 1.0)
        raw, reward, terminated, truncated, info = self._env.step(action)
        self._last_raw = raw
        self._t += 1
        obs = self._obs(raw, info)
        done = bool(terminated or truncated or obs["success"] or self._t >= self.max_steps)
        return obs, float(reward), done, dict(info)

    def close(self) -> None:
        self._env.close()


class MetaWorldExpert:
    """Meta-World's own scripted policy for the task (``metaworld.policies.ENV_POLICY_MAP``); it reads the
    39-d state."""

    name = "metaworld-expert"

    def __init__(self, task: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"no scripted Meta-World policy for {task!r}")
        self._policy = ENV_POLICY_MAP[task]()

    def reset(self, instruction: str) -> None:
        return None

    def __call__(self, obs: Obs) -> np.ndarray:
        import warnings

        with warnings.catch_warnings():  # the policies warn that their gains exceed the action range
            warnings.simplefilter("ignore", UserWarning)
            # the privileged vector when the environment hides part of the state from the policy
            state = obs.get("privileged_state", obs["state"])
            return np.asarray(self._policy.get_action(np.asarray(state, dtype=np.float64)), dtype=np.float32)
