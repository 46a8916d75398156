"""Per-connection episode bookkeeping: when an episode starts and ends, and what one message does.

A new episode starts on the first observation of a connection, when the prompt changes, when the message
carries ``"reset": true``, or when its ``"episode_id"`` differs from the current one. A client that never
sends any of the episode keys (openpi's ``WebsocketClientPolicy``: its ``reset()`` sends nothing, and its
LIBERO example runs trial after trial on one connection) also gets a new episode when its state jumps back
to the episode's start pose, or when it sends again after an idle gap (:class:`BoundaryConfig`). The reply
that opens an episode says why, in ``"episode_start"``.

An episode that ends implicitly (new episode, disconnect, shutdown) ends as unsuccessful, so its pending
memories are discarded -- unless the policy has a server-side commit judge, which then decides. Nothing
reaches the long-term memory without a passed check. ``"episode_end": {"success": bool}`` ends an episode
explicitly; that message is a control message and is answered with the episode summary instead of actions.
``"subgoal": name`` on an observation marks it as a sub-goal transition (a client-side judge).
"""

from __future__ import annotations

import itertools
import logging
import time
import uuid
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from echo_vla.serve import codec
from echo_vla.serve.codec import ProtocolError
from echo_vla.serve.protocol import ServedPolicy
from echo_vla.serve.spec import CONTROL_KEYS, ObservationSpec

__all__ = ["Session", "BoundaryConfig"]

log = logging.getLogger("echo_vla.serve")
_MAX_EPISODE_ID_CHARS = 200


@dataclass(frozen=True)
class BoundaryConfig:
    """Episode boundaries found without the client's help; used only while a connection has never sent
    ``reset``, ``episode_id`` or ``episode_end`` (a client that manages its episodes is never second-guessed).

    *Start pose*: after at least ``min_steps`` requests, a state whose ``state_slice`` (LIBERO and Meta-World:
    the hand position, metres) jumped at least ``min_jump`` from the previous request and lies within
    ``start_tol`` of the episode's first state is a reset of the scene (a new trial). *Idle gap*: a request
    arriving ``idle_gap_s`` or more after the previous reply opens a new episode. A prompt change always does.
    """

    start_pose: bool = True
    state_key: str = "observation/state"
    state_slice: tuple[int, int] = (0, 3)
    min_jump: float = 0.05
    start_tol: float = 0.03
    min_steps: int = 3
    idle_gap_s: float | None = 30.0

    def __post_init__(self) -> None:
        a, b = self.state_slice
        if not 0 <= a < b:
            raise ValueError(f"state_slice must be (start, stop) with 0 <= start < stop, got {self.state_slice}")
        if self.min_jump <= 0 or self.start_tol < 0 or self.min_steps < 1:
            raise ValueError("min_jump must be > 0, start_tol >= 0 and min_steps >= 1")
        if self.idle_gap_s is not None and self.idle_gap_s <= 0:
            raise ValueError(f"idle_gap_s must be > 0 or None, got {self.idle_gap_s}")

    def describe(self) -> dict[str, Any]:
        """For the handshake metadata (msgpack-able)."""
        out = asdict(self)
        out["state_slice"] = list(self.state_slice)
        return out


def _as_bool(key: str, value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ProtocolError(f"{key!r} must be a boolean, got {type(value).__name__}")


def _parse_control(msg: dict) -> tuple[bool, str | None, bool | None, str | None]:
    """``(reset, episode_id, episode_end_success, subgoal)`` from a message's control keys."""
    reset = _as_bool("reset", msg["reset"]) if "reset" in msg else False
    episode_id = None
    if "episode_id" in msg:
        raw = msg["episode_id"]
        if isinstance(raw, np.integer):
            raw = int(raw)
        if isinstance(raw, bool) or not isinstance(raw, (str, int)):
            raise ProtocolError(f"'episode_id' must be a string or an integer, got {type(raw).__name__}")
        episode_id = str(raw)
        if not episode_id or len(episode_id) > _MAX_EPISODE_ID_CHARS:
            raise ProtocolError(f"'episode_id' must have 1 to {_MAX_EPISODE_ID_CHARS} characters")
    end = None
    if "episode_end" in msg:
        raw = msg["episode_end"]
        if not isinstance(raw, dict) or "success" not in raw:
            raise ProtocolError("'episode_end' must be a map {'success': bool}")
        end = _as_bool("episode_end.success", raw["success"])
    subgoal = None
    if "subgoal" in msg:
        subgoal = msg["subgoal"]
        if not isinstance(subgoal, str) or not subgoal.strip() or len(subgoal) > _MAX_EPISODE_ID_CHARS:
            raise ProtocolError(f"'subgoal' must be a non-empty string of at most {_MAX_EPISODE_ID_CHARS} characters")
        subgoal = subgoal.strip()
    return reset, episode_id, end, subgoal


def _check_actions(actions: Any) -> np.ndarray:
    arr = np.asarray(actions)
    if arr.ndim != 2 or arr.dtype.kind not in "fiu" or not np.isfinite(arr).all():
        raise RuntimeError(f"policy returned invalid actions: shape {arr.shape}, dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


class Session:
    """One connection: decodes a message, validates it fully, then drives the policy.

    ``handle`` is called from a worker thread, one message at a time. A message that fails validation
    changes nothing: the episode boundary logic and the policy run only after every check has passed.
    """

    _ids = itertools.count()

    def __init__(self, policy: ServedPolicy, spec: ObservationSpec, label: str | None = None,
                 boundaries: BoundaryConfig | None = None) -> None:
        self.policy = policy
        self.spec = spec
        self.boundaries = boundaries or BoundaryConfig()
        self.client_managed = False  # set once the client sends reset / episode_id / episode_end
        self._start_pos: np.ndarray | None = None  # the current episode's first state (its slice)
        self._prev_pos: np.ndarray | None = None
        self._last_reply_at: float | None = None
        self.uid = uuid.uuid4().hex[:8]
        self.label = label or f"conn{next(self._ids)}"
        self.episode_key: str | None = None
        self.client_episode_id: str | None = None
        self.prompt: str | None = None
        self.step = 0
        self.episodes = 0
        self.requests = 0
        self.errors = 0
        self._prev_total_ms: float | None = None

    # --- episode boundaries -------------------------------------------------------------------------
    def _start(self, prompt: str, client_episode_id: str | None) -> None:
        self.episodes += 1
        # Prefixed with the session id so that two robots sending episode_id 0 never share pending memories.
        key = f"{self.uid}/{client_episode_id if client_episode_id is not None else self.episodes}"
        self.policy.start_episode(key, prompt)
        self.episode_key, self.client_episode_id, self.prompt, self.step = key, client_episode_id, prompt, 0
        log.info("%s: episode %s started: %r", self.label, key, prompt)

    def _begin(self, prompt: str, client_episode_id: str | None) -> tuple:
        """Start a new episode while keeping the running one restorable until the first request succeeds.

        Returns what :meth:`_roll_back` / :meth:`_finish_switch` need. A policy without ``suspend_episode``
        has its running episode ended (as failed) right here, as before.
        """
        fields = (self.episode_key, self.client_episode_id, self.prompt, self.step, self.episodes)
        suspended: Any = None
        ended: dict[str, Any] | None = None
        if self.episode_key is not None:
            if hasattr(self.policy, "suspend_episode"):
                suspended = self.policy.suspend_episode()
            else:
                ended = self.end(self._implicit())
                fields = None
        self._start(prompt, client_episode_id)
        return fields, suspended, ended

    def _roll_back(self, switch: tuple) -> None:
        """The new episode's first request failed: drop it and resume the previous one as it was."""
        fields, suspended, _ = switch
        self.policy.end_episode(False)  # it recorded nothing: its only request failed
        if fields is None:
            self.episode_key = self.client_episode_id = self.prompt = None
            return
        self.episode_key, self.client_episode_id, self.prompt, self.step, self.episodes = fields
        if suspended is not None:
            self.policy.resume_episode(suspended)
        log.info("%s: new episode refused by its first request; episode %s continues", self.label, self.episode_key)

    def _finish_switch(self, switch: tuple) -> dict[str, Any] | None:
        """The new episode is running: end the suspended one (as its commit judge decides, else failed)."""
        fields, suspended, ended = switch
        if fields is None or fields[0] is None:
            return ended
        summary = dict(self.policy.end_suspended(suspended, self._implicit()) or {}) if suspended is not None else {}
        summary.update(episode_id=fields[0], success=bool(summary.get("success", False)), steps=fields[3])
        log.info("%s: episode %s ended: %s", self.label, fields[0], summary)
        return summary

    def end(self, success: bool | None) -> dict[str, Any]:
        """End the current episode (no-op summary when none is running); ``None``: the commit judge decides."""
        if self.episode_key is None:
            return {"episode_id": None, "success": bool(success), "steps": 0}
        key, steps = self.episode_key, self.step
        self.episode_key = self.client_episode_id = self.prompt = None
        summary = dict(self.policy.end_episode(bool(success) if success is not None else None) or {})
        summary.update(episode_id=key, success=bool(summary.get("success", success)), steps=steps)
        log.info("%s: episode %s ended: %s", self.label, key, summary)
        return summary

    # --- boundaries a client does not announce ----------------------------------------------------------
    def _boundary(self, obs: dict[str, Any], reset: bool, client_episode_id: str | None, prompt: str,
                  now: float) -> str | None:
        """Why this observation starts a new episode, or None when it continues the running one."""
        if self.episode_key is None:
            return "first"
        if reset:
            return "reset"
        if client_episode_id is not None and client_episode_id != self.client_episode_id:
            return "episode_id"
        if prompt != self.prompt:
            return "prompt"
        if self.client_managed or client_episode_id is not None:
            return None
        b = self.boundaries
        if b.idle_gap_s is not None and self._last_reply_at is not None and now - self._last_reply_at >= b.idle_gap_s:
            return "idle_gap"
        pos = self._position(obs)
        if (b.start_pose and pos is not None and self._start_pos is not None and self._prev_pos is not None
                and self.step >= b.min_steps and float(np.linalg.norm(pos - self._prev_pos)) >= b.min_jump
                and float(np.linalg.norm(pos - self._start_pos)) <= b.start_tol):
            return "start_pose"
        return None

    def _position(self, obs: dict[str, Any]) -> np.ndarray | None:
        state = obs.get(self.boundaries.state_key)
        a, b = self.boundaries.state_slice
        if not isinstance(state, np.ndarray) or state.ndim != 1 or state.shape[0] < b:
            return None
        return state[a:b].astype(np.float64)

    # --- one message ---------------------------------------------------------------------------------
    def handle(self, raw: bytes | str) -> dict[str, Any]:
        """Reply to one frame; raises ProtocolError/ValueError for bad input (the caller sends the text)."""
        t0 = time.perf_counter()
        now = time.monotonic()
        self.requests += 1
        msg = codec.unpack(raw)
        if not isinstance(msg, dict):
            raise ProtocolError(f"a message must be a msgpack map, got {type(msg).__name__}")
        reset, client_episode_id, end_success, subgoal = _parse_control(msg)
        if end_success is not None:
            if self.episode_key is None:
                raise ProtocolError("'episode_end' received but no episode is running on this connection")
            self.client_managed = True
            reply: dict[str, Any] = {"episode": self.end(end_success)}
        else:
            obs = self.spec.validate({k: v for k, v in msg.items() if k not in CONTROL_KEYS})
            if subgoal is not None:
                obs["subgoal"] = subgoal  # the client's judge marks this observation as a sub-goal transition
            prompt = obs.get("prompt", "")
            reason = self._boundary(obs, reset, client_episode_id, prompt, now)
            switch = self._begin(prompt, client_episode_id) if reason is not None else None
            t_infer = time.perf_counter()
            try:
                actions = _check_actions(self.policy.infer(obs))
            except BaseException:
                if switch is not None:
                    self._roll_back(switch)
                raise
            infer_ms = 1e3 * (time.perf_counter() - t_infer)
            reply = {"actions": actions, "episode_id": self.episode_key, "step": self.step}
            if switch is not None:
                previous = self._finish_switch(switch)
                reply["episode_start"] = {"reason": reason, "previous": previous}
                log.info("%s: episode %s started (%s)", self.label, self.episode_key, reason)
            # only a request that succeeded moves the boundary detector
            pos = self._position(obs)
            if switch is not None:
                self._start_pos = pos
            self._prev_pos = pos
            self.client_managed = self.client_managed or reset or client_episode_id is not None
            reply["server_timing"] = {"infer_ms": infer_ms}
            self.step += 1
        self._last_reply_at = time.monotonic()
        if self._prev_total_ms is not None:
            reply.setdefault("server_timing", {})["prev_total_ms"] = self._prev_total_ms
        self._prev_total_ms = 1e3 * (time.perf_counter() - t0)
        return reply

    def sent(self, received_at: float) -> None:
        """The reply left: the next reply reports this request's receive-to-send time as prev_total_ms."""
        self._prev_total_ms = 1e3 * (time.perf_counter() - received_at)

    def close(self) -> dict[str, Any]:
        """Connection gone: an unfinished episode counts as unsuccessful (or as its commit judge decides)."""
        return self.end(self._implicit())

    def _implicit(self) -> bool | None:
        """The ``success`` of an episode that ended without ``episode_end``: None lets a policy with a
        server-side commit judge decide, False (discard) otherwise."""
        return None if getattr(self.policy, "judges_implicit_ends", False) else False
