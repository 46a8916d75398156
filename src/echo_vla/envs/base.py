"""The environment interface every simulator wrapper implements, and the observation conventions.

An observation is a plain dict:

- ``state``: float32 ``[S]`` proprioception (LIBERO: 8-d end-effector position, axis-angle, gripper;
  Meta-World: the 39-d observation vector),
- ``image`` / ``wrist_image``: optional uint8 ``[H, W, 3]`` camera frames,
- ``subgoals``: ``dict[str, bool]`` of the simulator's sub-goal signals (BDDL goal predicates, info flags),
- ``success``: bool, the simulator's own task-success check,
- ``instruction``: the task's language instruction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

Obs = dict[str, Any]


@runtime_checkable
class Env(Protocol):
    """One simulator task behind the project's observation convention."""

    instruction: str
    max_steps: int
    action_dim: int
    name: str  # e.g. "metaworld:pick-place-v3" or "libero:libero_10:0"
    suite: str
    task: str

    def reset(self, seed: int | None = None, init_state: int | None = None) -> Obs: ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]: ...

    def subgoal_names(self) -> list[str]: ...

    def close(self) -> None: ...


@dataclass
class PolicyOutput:
    """What a policy may return instead of a bare action: the action and its hidden state ``[D]``."""

    action: np.ndarray
    hidden: np.ndarray | None = None


# A policy maps an observation to an action ([A] float array) or to a PolicyOutput. It may also define
# `reset(instruction: str) -> np.ndarray | None`, called at episode start; a returned vector is stored as the
# episode's instruction hidden state (the ECHO parent node).
Policy = Callable[[Obs], "np.ndarray | PolicyOutput"]


def rotate_180(image: np.ndarray) -> np.ndarray:
    """Rotate an ``[H, W, C]`` frame by 180 degrees (LIBERO's cameras render upside down; openpi/LeRobot
    flip both axes before feeding a policy)."""
    return np.ascontiguousarray(image[::-1, ::-1])


def resize_bilinear(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of an ``[H, W, C]`` uint8 frame with half-pixel centres (as PIL/cv2 do)."""
    if image.ndim != 3:
        raise ValueError(f"expected an [H, W, C] image, got shape {image.shape}")
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image.copy()
    src = image.astype(np.float32)
    ys = np.clip((np.arange(height, dtype=np.float32) + 0.5) * (h / height) - 0.5, 0, h - 1)
    xs = np.clip((np.arange(width, dtype=np.float32) + 0.5) * (w / width) - 0.5, 0, w - 1)
    y0 = np.floor(ys).astype(np.int64)
    x0 = np.floor(xs).astype(np.int64)
    y1 = np.minimum(y0 + 1, h - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    wy = (ys - y0)[:, None, None]
    wx = (xs - x0)[None, :, None]
    top = src[y0][:, x0] * (1 - wx) + src[y0][:, x1] * wx
    bottom = src[y1][:, x0] * (1 - wx) + src[y1][:, x1] * wx
    out = top * (1 - wy) + bottom * wy
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def resize_with_pad(image: np.ndarray, size: int = 224) -> np.ndarray:
    """Resize keeping the aspect ratio so the longer side is ``size``, then zero-pad to ``size x size``
    centred (openpi's ``resize_with_pad``)."""
    h, w = image.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = resize_bilinear(image, nh, nw)
    out = np.zeros((size, size, image.shape[2]), dtype=np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w; robosuite's order) to a 3-d axis-angle vector ``2 acos(w) * xyz / sqrt(1 - w^2)``,
    exactly robosuite's ``quat2axisangle`` (no sign canonicalisation, so the state matches the LIBERO
    datasets openpi and LeRobot train on)."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q)
    if norm == 0:
        return np.zeros(3, dtype=np.float32)
    q = q / norm
    w = float(np.clip(q[3], -1.0, 1.0))
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-8:
        return np.zeros(3, dtype=np.float32)
    return (q[:3] * (2.0 * np.arccos(w)) / s).astype(np.float32)
