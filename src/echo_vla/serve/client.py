"""Client side of the serving protocol: a raw websocket client and a policy for the eval loop.

:class:`PolicyClient` speaks exactly what openpi's ``WebsocketClientPolicy`` speaks (plus the optional
episode control keys). :class:`RemotePolicy` turns an environment observation (``echo_vla.envs``
conventions: ``state``, ``image``, ``wrist_image``) into the LIBERO wire keys, replays each returned action
chunk for ``replan_steps`` control steps, and reports the episode outcome so the server can commit or
discard the episode's memories. ``echo-vla eval --policy ws://host:port`` builds one with
:func:`remote_policy_from_url`.
"""

from __future__ import annotations

import inspect
import time
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.sync.client import ClientConnection, connect

from echo_vla.envs.base import resize_with_pad
from echo_vla.serve import codec

__all__ = ["ServerError", "PolicyClient", "RemotePolicy", "is_remote_policy", "remote_policy_from_url", "remote_rollout"]


# websockets >= 17 warns unless a directly held connection opts in with legacy=True; older ones lack the flag.
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


class ServerError(RuntimeError):
    """The server answered with an error text frame."""


def is_remote_policy(spec: str) -> bool:
    """True for ``ws://`` / ``wss://`` policy specs."""
    return spec.startswith(("ws://", "wss://"))


class PolicyClient:
    """Blocking client for one connection (one robot). Not thread-safe: one request at a time."""

    def __init__(
        self, url: str, api_key: str | None = None, open_timeout: float = 10.0, retry_s: float = 0.0
    ) -> None:
        if not is_remote_policy(url):
            url = f"ws://{url}"
        self.url = url
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        deadline = time.monotonic() + retry_s
        while True:
            try:
                self._ws: ClientConnection = connect(
                    url, compression=None, max_size=None, additional_headers=headers, open_timeout=open_timeout,
                    **_CONNECT_KW,
                )
                break
            except (ConnectionRefusedError, OSError):
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)
        self.metadata: dict[str, Any] = self._recv()

    def _recv(self) -> Any:
        frame = self._ws.recv()
        if isinstance(frame, str):
            raise ServerError(frame)
        return codec.unpack(frame)

    def send_raw(self, frame: bytes | str) -> Any:
        """Send one frame as is and return the decoded reply (for protocol tests and tools)."""
        self._ws.send(frame)
        return self._recv()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One observation in, the reply map out (``actions``, ``server_timing``, ``episode_id``, ``step``)."""
        return self.send_raw(codec.pack(obs))

    def end_episode(self, success: bool) -> dict[str, Any]:
        """Tell the server how the episode went; returns its summary (memories committed or discarded)."""
        return self.send_raw(codec.pack({"episode_end": {"success": bool(success)}}))["episode"]

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RemotePolicy:
    """An eval-loop policy whose actions come from ``echo-vla serve`` (or any openpi server).

    ``reset(instruction)`` starts an episode; ``act(obs)`` returns one action ``[action_dim]``, asking
    the server for a new chunk every ``replan_steps`` steps; ``end_episode(success)`` reports the outcome.
    """

    def __init__(
        self, url: str, api_key: str | None = None, replan_steps: int = 5, image_size: int = 224, retry_s: float = 0.0
    ) -> None:
        if replan_steps < 1:
            raise ValueError(f"replan_steps must be >= 1, got {replan_steps}")
        self.client = PolicyClient(url, api_key=api_key, retry_s=retry_s)
        self.replan_steps, self.image_size = replan_steps, image_size
        self.instruction: str | None = None
        self._chunk: np.ndarray | None = None
        self._cursor = 0
        self._reset_pending = False
        self.requests = 0

    @property
    def metadata(self) -> dict[str, Any]:
        return self.client.metadata

    def reset(self, instruction: str) -> None:
        """Start an episode; the server opens it with the first observation (``reset: true``)."""
        self.instruction = instruction
        self._chunk, self._cursor, self._reset_pending = None, 0, True
        return None  # the hidden state stays on the server; eval records none for remote policies

    def wire_observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Env observation -> openpi LIBERO message."""
        if self.instruction is None:
            raise RuntimeError("call reset(instruction) before act()")
        state = np.asarray(obs["state"], dtype=np.float32).reshape(-1)
        msg: dict[str, Any] = {"observation/state": state, "prompt": self.instruction}
        for src, dst in (("image", "observation/image"), ("wrist_image", "observation/wrist_image")):
            if obs.get(src) is not None:
                msg[dst] = resize_with_pad(np.asarray(obs[src], dtype=np.uint8), self.image_size)
        return msg

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        """The ``echo_vla.envs`` policy convention: observation in, one action ``[action_dim]`` out."""
        return self.act(obs)

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        if self._chunk is None or self._cursor >= min(self.replan_steps, len(self._chunk)):
            msg = self.wire_observation(obs)
            if self._reset_pending:
                msg["reset"] = True
                self._reset_pending = False
            self._chunk = np.asarray(self.client.infer(msg)["actions"], dtype=np.float32)
            self._cursor = 0
            self.requests += 1
        action = self._chunk[self._cursor]
        self._cursor += 1
        return action

    def end_episode(self, success: bool) -> dict[str, Any]:
        """Report the outcome; an episode that never reached the server has nothing to commit."""
        started = not self._reset_pending and self.instruction is not None
        self._chunk, self.instruction, self._reset_pending = None, None, False
        return self.client.end_episode(success) if started else {"episode_id": None, "success": bool(success)}

    def close(self) -> None:
        self.client.close()


def remote_policy_from_url(url: str, **kwargs: Any) -> RemotePolicy:
    """``ws://host:port?replan=5&api_key_env=NAME`` -> :class:`RemotePolicy` (query keys optional)."""
    import os

    parts = urlsplit(url)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    base = parts._replace(query="").geturl()
    if "replan" in query:
        kwargs.setdefault("replan_steps", int(query["replan"]))
    if "api_key_env" in query:
        kwargs.setdefault("api_key", os.environ.get(query["api_key_env"]))
    kwargs.setdefault("api_key", os.environ.get("ECHO_VLA_API_KEY"))
    return RemotePolicy(base, **kwargs)


def remote_rollout(env: Any, policy: RemotePolicy, *, seed: int, max_steps: int | None = None,
                   policy_name: str = "remote", **kwargs: Any) -> Any:
    """One episode of ``env`` driven by a served policy, then the outcome reported to the server.

    ``echo_vla.rollout.rollout`` runs the episode (unprivileged: the policy never sees the simulator's success or
    sub-goal flags); the episode's success (and its judge's consistency check, when it ran one) is then sent
    as ``episode_end``, so the server commits the episode's memories only for a verified success. The
    server's summary lands in ``episode.meta["server"]``.
    """
    from echo_vla.rollout import rollout

    episode = rollout(env, policy, seed=seed, max_steps=max_steps, policy_name=policy_name, privileged=False,
                      **kwargs)
    verified = getattr(episode, "verified", None)
    passed = bool(episode.success) and verified is not False
    episode.meta["server"] = policy.end_episode(passed)
    return episode
