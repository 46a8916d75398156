"""Per-connection episode bookkeeping: when an episode starts and ends, and what one message does.

A new episode starts on the first observation of a connection, when the prompt changes, when the message
carries ``"reset": true``, or when its ``"episode_id"`` differs from the current one. An episode that ends
implicitly (new episode, disconnect, shutdown) ends as unsuccessful, so its pending memories are discarded:
nothing reaches the long-term memory without a passed check. ``"episode_end": {"success": bool}`` ends it
explicitly; that message is a control message and is answered with the episode summary instead of actions.
``"subgoal": name`` on an observation marks it as a sub-goal transition (a client-side judge).
"""

from __future__ import annotations

import itertools
import logging
import time
import uuid
from typing import Any

import numpy as np

from echo_vla.serve import codec
from echo_vla.serve.codec import ProtocolError
from echo_vla.serve.protocol import ServedPolicy
from echo_vla.serve.spec import CONTROL_KEYS, ObservationSpec

__all__ = ["Session"]

log = logging.getLogger("echo_vla.serve")
_MAX_EPISODE_ID_CHARS = 200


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

    def __init__(self, policy: ServedPolicy, spec: ObservationSpec, label: str | None = None) -> None:
        self.policy = policy
        self.spec = spec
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
        if self.episode_key is not None:
            if hasattr(self.policy, "suspend_episode"):
                suspended = self.policy.suspend_episode()
            else:
                self.end(False)
                fields = None
        self._start(prompt, client_episode_id)
        return fields, suspended

    def _roll_back(self, switch: tuple) -> None:
        """The new episode's first request failed: drop it and resume the previous one as it was."""
        fields, suspended = switch
        self.policy.end_episode(False)  # it recorded nothing: its only request failed
        if fields is None:
            self.episode_key = self.client_episode_id = self.prompt = None
            return
        self.episode_key, self.client_episode_id, self.prompt, self.step, self.episodes = fields
        if suspended is not None:
            self.policy.resume_episode(suspended)
        log.info("%s: new episode refused by its first request; episode %s continues", self.label, self.episode_key)

    def _finish_switch(self, switch: tuple) -> dict[str, Any] | None:
        """The new episode is running: end the suspended one (implicitly, so as unsuccessful)."""
        fields, suspended = switch
        if fields is None or fields[0] is None:
            return None
        summary = dict(self.policy.end_suspended(suspended, False) or {}) if suspended is not None else {}
        summary.update(episode_id=fields[0], success=False, steps=fields[3])
        log.info("%s: episode %s ended: %s", self.label, fields[0], summary)
        return summary

    def end(self, success: bool) -> dict[str, Any]:
        """End the current episode (no-op summary when none is running)."""
        if self.episode_key is None:
            return {"episode_id": None, "success": bool(success), "steps": 0}
        key, steps = self.episode_key, self.step
        self.episode_key = self.client_episode_id = self.prompt = None
        summary = dict(self.policy.end_episode(bool(success)) or {})
        summary.update(episode_id=key, success=bool(success), steps=steps)
        log.info("%s: episode %s ended: %s", self.label, key, summary)
        return summary

    # --- one message ---------------------------------------------------------------------------------
    def handle(self, raw: bytes | str) -> dict[str, Any]:
        """Reply to one frame; raises ProtocolError/ValueError for bad input (the caller sends the text)."""
        t0 = time.perf_counter()
        self.requests += 1
        msg = codec.unpack(raw)
        if not isinstance(msg, dict):
            raise ProtocolError(f"a message must be a msgpack map, got {type(msg).__name__}")
        reset, client_episode_id, end_success, subgoal = _parse_control(msg)
        if end_success is not None:
            if self.episode_key is None:
                raise ProtocolError("'episode_end' received but no episode is running on this connection")
            reply: dict[str, Any] = {"episode": self.end(end_success)}
        else:
            obs = self.spec.validate({k: v for k, v in msg.items() if k not in CONTROL_KEYS})
            if subgoal is not None:
                obs["subgoal"] = subgoal  # the client's judge marks this observation as a sub-goal transition
            prompt = obs.get("prompt", "")
            new_episode = (
                self.episode_key is None
                or reset
                or (client_episode_id is not None and client_episode_id != self.client_episode_id)
                or prompt != self.prompt
            )
            switch = self._begin(prompt, client_episode_id) if new_episode else None
            t_infer = time.perf_counter()
            try:
                actions = _check_actions(self.policy.infer(obs))
            except BaseException:
                if switch is not None:
                    self._roll_back(switch)
                raise
            infer_ms = 1e3 * (time.perf_counter() - t_infer)
            if switch is not None:
                self._finish_switch(switch)
            reply = {"actions": actions, "episode_id": self.episode_key, "step": self.step}
            reply["server_timing"] = {"infer_ms": infer_ms}
            self.step += 1
        if self._prev_total_ms is not None:
            reply.setdefault("server_timing", {})["prev_total_ms"] = self._prev_total_ms
        self._prev_total_ms = 1e3 * (time.perf_counter() - t0)
        return reply

    def sent(self, received_at: float) -> None:
        """The reply left: the next reply reports this request's receive-to-send time as prev_total_ms."""
        self._prev_total_ms = 1e3 * (time.perf_counter() - received_at)

    def close(self) -> dict[str, Any]:
        """Connection gone: an unfinished episode counts as unsuccessful."""
        return self.end(False)
