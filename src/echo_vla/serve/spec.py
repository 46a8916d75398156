"""What an observation message must hold, checked in full before a policy sees it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from echo_vla.serve.codec import ProtocolError

__all__ = ["ArraySpec", "ObservationSpec", "libero_spec", "CONTROL_KEYS", "STATE_MAX_ABS"]

# Keys the server reads itself; they never reach the policy.
CONTROL_KEYS = ("reset", "episode_id", "episode_end", "subgoal")
# Proprioceptive state beyond this magnitude is refused (joint angles, poses and gripper widths are O(1-10)).
STATE_MAX_ABS = 1e4


@dataclass(frozen=True)
class ArraySpec:
    """An array field: exact ``shape`` (None = any size on that axis) and the accepted dtype kinds.

    ``kinds`` uses NumPy's dtype kind letters: "u" unsigned int, "i" int, "f" float, "b" bool. ``cast``
    is the dtype the policy receives (the wire may carry float64 state from a NumPy default, for example).
    """

    shape: tuple[int | None, ...]
    kinds: str = "f"
    cast: str | None = "float32"
    itemsize: int | None = None  # e.g. 1 for uint8 images: a uint16 image is an error, not a silent cast
    # Largest accepted magnitude. A finite value can still overflow later (3e38 float32 state squared, or
    # normalised by a std below 1), so proprioceptive state gets a bound far above any real joint or pose.
    max_abs: float | None = None

    def check(self, key: str, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise ProtocolError(f"{key!r} must be an ndarray of shape {self.shape_text()}, got {type(value).__name__}")
        if value.dtype.kind not in self.kinds or (self.itemsize is not None and value.dtype.itemsize != self.itemsize):
            raise ProtocolError(f"{key!r} has dtype {value.dtype}, expected {self.dtype_text()}")
        if value.ndim != len(self.shape) or any(e is not None and e != s for e, s in zip(self.shape, value.shape, strict=True)):
            raise ProtocolError(f"{key!r} has shape {list(value.shape)}, expected {self.shape_text()}")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise ProtocolError(f"{key!r} holds NaN or infinite values")
        peak = float(np.abs(value, dtype=np.float64).max(initial=0)) if value.dtype.kind in "fi" and self.max_abs is not None else 0.0
        if self.max_abs is not None and peak > self.max_abs:
            raise ProtocolError(f"{key!r} holds a value of magnitude {peak:.3g}, beyond the limit of {self.max_abs:g}")
        if not self.cast:
            return value
        out = value.astype(self.cast, copy=False)
        if out.dtype.kind == "f" and value.dtype.kind == "f" and not np.isfinite(out).all():  # 1e300 -> inf
            raise ProtocolError(f"{key!r} holds values that overflow {self.cast} (largest magnitude "
                                f"{float(np.abs(value).max()):.3g})")
        return out

    def shape_text(self) -> str:
        return "[" + ", ".join("*" if s is None else str(s) for s in self.shape) + "]"

    def dtype_text(self) -> str:
        names = {"u": "uint", "i": "int", "f": "float", "b": "bool"}
        bits = f"{8 * self.itemsize}" if self.itemsize else ""
        return " or ".join(names[k] + (bits if k != "b" else "") for k in self.kinds)

    def describe(self) -> dict:
        return {"shape": [-1 if s is None else s for s in self.shape], "dtype": self.dtype_text()}


@dataclass(frozen=True)
class ObservationSpec:
    """Required array fields and required text fields of one observation message."""

    arrays: dict[str, ArraySpec]
    text: tuple[str, ...] = ("prompt",)
    max_text_chars: int = 2000
    optional: frozenset[str] = field(default_factory=frozenset)
    # What a key means to the policy (e.g. "the checkpoint's camera observation.images.image2"). With notes,
    # a missing key's error also names its meaning and the message's keys under the same prefix that the
    # policy does not read (a camera sent under another name).
    notes: dict[str, str] = field(default_factory=dict)

    def validate(self, msg: dict) -> dict[str, Any]:
        """Return the policy's inputs (arrays cast, text stripped), or raise ProtocolError naming the problem."""
        missing = [k for k in (*self.arrays, *self.text) if k not in msg and k not in self.optional]
        if missing:
            text = f"observation is missing key(s) {missing}"
            meant = [f"{k} is {self.notes[k]}" for k in missing if k in self.notes]
            if meant:
                text += f" ({'; '.join(meant)})"
            text += f"; expected {self.keys()}"
            if self.notes:
                prefixes = {k.rsplit("/", 1)[0] + "/" for k in missing if "/" in k}
                unread = sorted(k for k in msg if isinstance(k, str) and k not in self.arrays and k not in self.text
                                and any(k.startswith(p) for p in prefixes))
                if unread:
                    text += f"; the message has {unread}, which this policy does not read"
            raise ProtocolError(text)
        out: dict[str, Any] = {}
        for key, spec in self.arrays.items():
            if key in msg:
                out[key] = spec.check(key, msg[key])
        for key in self.text:
            if key not in msg:
                continue
            value = msg[key]
            if not isinstance(value, str):
                raise ProtocolError(f"{key!r} must be a string, got {type(value).__name__}")
            if not value.strip():
                raise ProtocolError(f"{key!r} is empty")
            if len(value) > self.max_text_chars:
                raise ProtocolError(f"{key!r} is {len(value)} characters long; the limit is {self.max_text_chars}")
            out[key] = value.strip()
        return out

    def keys(self) -> list[str]:
        return [*self.arrays, *self.text]

    def describe(self) -> dict:
        return {
            "arrays": {k: v.describe() for k, v in self.arrays.items()},
            "text": list(self.text),
            "optional": sorted(self.optional),
            **({"notes": dict(self.notes)} if self.notes else {}),
        }


def libero_spec(image_size: int = 224, state_dim: int = 8) -> ObservationSpec:
    """openpi's LIBERO client: two uint8 RGB cameras, the 8-d proprio state, and the instruction."""
    image = ArraySpec((image_size, image_size, 3), kinds="u", cast=None, itemsize=1)
    return ObservationSpec(
        arrays={
            "observation/image": image,
            "observation/wrist_image": image,
            "observation/state": ArraySpec((state_dim,), kinds="fi", cast="float32", max_abs=STATE_MAX_ABS),
        },
        text=("prompt",),
    )
