"""Episodes on disk: one safetensors file of arrays and one JSON of metadata per episode, plus an index.

Layout of an episode directory (see docs/episodes.md)::

    <dir>/index.json                      {"format": "echo-vla-episodes", "version": 1, "episodes": [...]}
    <dir>/episodes/<episode_id>.safetensors   arrays (state, action, reward, images, hidden states, signals)
    <dir>/episodes/<episode_id>.json          metadata (instruction, task, suite, seed, success, events, ...)

Every file is written to a temporary name and renamed into place, arrays first, metadata second, the
index last; an episode exists for readers only once the index lists it, so a crash never exposes a
half-written episode. One writer per directory at a time.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "echo-vla-episodes"
VERSION = 1
_ID_RE = re.compile(r"^[A-Za-z0-9._-]{1,128}$")


@dataclass
class SubgoalEvent:
    """A sub-goal transition: ``step`` is the index t of the action whose result first satisfied it (the
    transition frame: ``state[t]``, ``hidden[t]``, ``images[t]`` are the observation that action was taken in)."""

    step: int
    name: str
    description: str = ""
    source: str = ""  # which judge reported it: "oracle", "gripper", "vlm", ...

    def to_json(self) -> dict[str, Any]:
        return {"step": int(self.step), "name": self.name, "description": self.description, "source": self.source}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SubgoalEvent:
        return cls(step=int(d["step"]), name=str(d["name"]), description=str(d.get("description", "")),
                   source=str(d.get("source", "")))


@dataclass
class Episode:
    """One rollout. ``state[t]`` is the observation in which ``action[t]`` was taken (T steps)."""

    instruction: str
    task: str  # e.g. "metaworld:pick-place-v3", "libero:libero_10:0"
    suite: str  # e.g. "metaworld", "libero_10"
    state: np.ndarray  # [T, S] float32
    action: np.ndarray  # [T, A] float32
    success: bool
    seed: int | None = None
    init_state: int | None = None
    reward: np.ndarray | None = None  # [T] float32
    images: dict[str, np.ndarray] = field(default_factory=dict)  # name -> [T, H, W, 3] uint8
    hidden: np.ndarray | None = None  # [T, D] float32 policy hidden state per step
    instruction_hidden: np.ndarray | None = None  # [D] float32
    signals: dict[str, np.ndarray] = field(default_factory=dict)  # name -> [T] bool, after action t
    events: list[SubgoalEvent] = field(default_factory=list)
    plan: list[str] = field(default_factory=list)
    verified: bool | None = None  # the judge's global consistency check; None = not checked
    policy: str = "expert"
    episode_id: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=np.float32)
        self.action = np.asarray(self.action, dtype=np.float32)
        if self.state.ndim != 2 or self.action.ndim != 2:
            raise ValueError(f"state and action must be [T, S] and [T, A], got {self.state.shape} and {self.action.shape}")
        t = self.state.shape[0]
        if self.action.shape[0] != t:
            raise ValueError(f"state has {t} steps but action has {self.action.shape[0]}")
        if self.reward is not None:
            self.reward = np.asarray(self.reward, dtype=np.float32).reshape(-1)
            if self.reward.shape[0] != t:
                raise ValueError(f"reward has {self.reward.shape[0]} steps, expected {t}")
        for name, img in list(self.images.items()):
            img = np.asarray(img)
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != t or img.shape[-1] != 3:
                raise ValueError(f"image {name!r} must be uint8 [T={t}, H, W, 3], got {img.dtype} {img.shape}")
            self.images[name] = img
        if self.hidden is not None:
            self.hidden = np.asarray(self.hidden, dtype=np.float32)
            if self.hidden.ndim != 2 or self.hidden.shape[0] != t:
                raise ValueError(f"hidden must be [T={t}, D], got {self.hidden.shape}")
        if self.instruction_hidden is not None:
            self.instruction_hidden = np.asarray(self.instruction_hidden, dtype=np.float32).reshape(-1)
        for name, sig in list(self.signals.items()):
            sig = np.asarray(sig, dtype=bool).reshape(-1)
            if sig.shape[0] != t:
                raise ValueError(f"signal {name!r} has {sig.shape[0]} steps, expected {t}")
            self.signals[name] = sig
        for ev in self.events:
            if not 0 <= ev.step < max(t, 1):
                raise ValueError(f"sub-goal event {ev.name!r} at step {ev.step} outside [0, {t})")
        if self.episode_id and not _ID_RE.match(self.episode_id):
            raise ValueError(f"episode_id {self.episode_id!r} may only hold letters, digits, '.', '_', '-'")

    @property
    def num_steps(self) -> int:
        return int(self.state.shape[0])

    def segments(self) -> list[tuple[SubgoalEvent, int, int]]:
        """``(event, start, end)`` per event: the half-open step range ``[start, end)`` that ends with the
        event's transition frame, starting after the previous event."""
        out, start = [], 0
        for ev in sorted(self.events, key=lambda e: e.step):
            out.append((ev, start, ev.step + 1))
            start = ev.step + 1
        return out


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), 0o644)  # mkstemp creates 0600; episodes are shared data
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def _arrays_of(ep: Episode) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {"state": ep.state, "action": ep.action}
    if ep.reward is not None:
        arrays["reward"] = ep.reward
    if ep.hidden is not None:
        arrays["hidden"] = ep.hidden
    if ep.instruction_hidden is not None:
        arrays["instruction_hidden"] = ep.instruction_hidden
    for name, img in ep.images.items():
        arrays[f"images.{name}"] = img
    for name, sig in ep.signals.items():
        arrays[f"signals.{name}"] = sig.astype(np.uint8)  # safetensors has BOOL, but uint8 reads everywhere
    return {k: np.ascontiguousarray(v) for k, v in arrays.items()}


def _meta_of(ep: Episode) -> dict[str, Any]:
    return {
        "episode_id": ep.episode_id,
        "instruction": ep.instruction,
        "task": ep.task,
        "suite": ep.suite,
        "seed": ep.seed,
        "init_state": ep.init_state,
        "success": bool(ep.success),
        "verified": ep.verified,
        "policy": ep.policy,
        "num_steps": ep.num_steps,
        "state_dim": int(ep.state.shape[1]),
        "action_dim": int(ep.action.shape[1]),
        "hidden_dim": None if ep.hidden is None else int(ep.hidden.shape[1]),
        "images": {k: list(v.shape[1:]) for k, v in ep.images.items()},
        "signals": list(ep.signals),
        "plan": list(ep.plan),
        "events": [e.to_json() for e in ep.events],
        "meta": ep.meta,
    }


class EpisodeWriter:
    """Appends episodes to a directory (created if needed); existing episodes are kept."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        (self.root / "episodes").mkdir(parents=True, exist_ok=True)
        self._index_path = self.root / "index.json"
        if self._index_path.exists():
            self._index = _load_index(self.root)
        else:
            self._index = {"format": FORMAT, "version": VERSION, "episodes": []}
            _atomic_write_json(self._index_path, self._index)

    def __len__(self) -> int:
        return len(self._index["episodes"])

    def write(self, ep: Episode) -> str:
        """Write one episode atomically and list it in the index; returns its id."""
        if not ep.episode_id:
            ep.episode_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}"
        if not _ID_RE.match(ep.episode_id):
            raise ValueError(f"episode_id {ep.episode_id!r} may only hold letters, digits, '.', '_', '-'")
        if any(e["episode_id"] == ep.episode_id for e in self._index["episodes"]):
            raise ValueError(f"episode {ep.episode_id!r} already exists in {self.root}")
        from safetensors.numpy import save

        base = self.root / "episodes" / ep.episode_id
        meta = _meta_of(ep)
        _atomic_write_bytes(base.with_suffix(".safetensors"), save(_arrays_of(ep), metadata={"format": FORMAT}))
        _atomic_write_json(base.with_suffix(".json"), meta)
        entry = {k: meta[k] for k in ("episode_id", "task", "suite", "instruction", "success", "verified",
                                      "num_steps", "seed", "policy")}
        entry["num_events"] = len(ep.events)
        index = {**self._index, "episodes": [*self._index["episodes"], entry]}
        _atomic_write_json(self._index_path, index)
        self._index = index  # only once the new index is on disk
        return ep.episode_id

    def has(self, episode_id: str) -> bool:
        return any(e["episode_id"] == episode_id for e in self._index["episodes"])


def _load_index(root: Path) -> dict[str, Any]:
    path = root / "index.json"
    if not path.is_file():
        raise ValueError(f"{root} is not an episode directory: no index.json")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    if index.get("format") != FORMAT or not isinstance(index.get("episodes"), list):
        raise ValueError(f"{path} is not an {FORMAT} index")
    if int(index.get("version", 0)) > VERSION:
        raise ValueError(f"{path} has format version {index['version']}, this reader knows <= {VERSION}")
    return index


def load_episode(root: str | os.PathLike[str], episode_id: str) -> Episode:
    """Read one episode by id."""
    from safetensors.numpy import load_file

    if not _ID_RE.match(episode_id):
        raise ValueError(f"bad episode id {episode_id!r}")
    base = Path(root) / "episodes" / episode_id
    meta = json.loads(base.with_suffix(".json").read_text())
    arrays = load_file(str(base.with_suffix(".safetensors")))
    images = {k[len("images."):]: v for k, v in arrays.items() if k.startswith("images.")}
    signals = {k[len("signals."):]: v.astype(bool) for k, v in arrays.items() if k.startswith("signals.")}
    return Episode(
        instruction=meta["instruction"], task=meta["task"], suite=meta["suite"],
        state=arrays["state"], action=arrays["action"], success=bool(meta["success"]),
        seed=meta.get("seed"), init_state=meta.get("init_state"), reward=arrays.get("reward"),
        images=images, hidden=arrays.get("hidden"), instruction_hidden=arrays.get("instruction_hidden"),
        signals=signals, events=[SubgoalEvent.from_json(e) for e in meta.get("events", [])],
        plan=list(meta.get("plan", [])), verified=meta.get("verified"), policy=meta.get("policy", ""),
        episode_id=meta["episode_id"], meta=meta.get("meta", {}),
    )


def list_episodes(root: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The index entries (cheap: no arrays are read)."""
    return list(_load_index(Path(root))["episodes"])


def read_episodes(
    root: str | os.PathLike[str], *, verified_only: bool = False, successful_only: bool = False
) -> Iterator[Episode]:
    """Iterate the episodes the index lists, in write order. ``verified_only`` keeps those that passed the
    judge's global consistency check (what memory building must use); ``successful_only`` those the
    simulator marked successful."""
    root = Path(root)
    for entry in _load_index(root)["episodes"]:
        if verified_only and entry.get("verified") is not True:
            continue
        if successful_only and not entry.get("success"):
            continue
        yield load_episode(root, entry["episode_id"])
