"""A deterministic NumPy policy behind the serving protocol, for wiring checks without any weights.

``echo-vla serve --policy linear`` serves it, so a robot or eval client can test its connection, message
layout and episode handling before a trained checkpoint exists. Actions are a fixed random linear map of
simple observation features squashed by ``tanh``; every step of an episode is kept as a pending record
that :meth:`end_episode` commits (success) or drops, mirroring how ECHO's memory pool behaves.
"""

from __future__ import annotations

import hashlib
import threading
from typing import Any

import numpy as np

from echo_vla.serve.protocol import SwapsEpisodes
from echo_vla.serve.spec import ObservationSpec, libero_spec

__all__ = ["LinearPolicyService", "LinearSession"]


def _prompt_features(prompt: str, dim: int = 8) -> np.ndarray:
    """A stable prompt code in [-1, 1]^dim (sha256 bytes), so different instructions give different actions."""
    digest = np.frombuffer(hashlib.sha256(prompt.encode()).digest()[:dim], dtype=np.uint8)
    return digest.astype(np.float32) / 127.5 - 1.0


class LinearPolicyService:
    """Shared weights and the committed-record store; sessions keep their own pending records."""

    def __init__(
        self, horizon: int = 10, action_dim: int = 7, spec: ObservationSpec | None = None, seed: int = 0
    ) -> None:
        self.horizon, self.action_dim = horizon, action_dim
        self.spec = spec or libero_spec()
        self._images = [k for k, s in self.spec.arrays.items() if len(s.shape) == 3]
        self._vectors = [k for k, s in self.spec.arrays.items() if len(s.shape) == 1]
        n_in = 3 * len(self._images) + sum(self.spec.arrays[k].shape[0] or 0 for k in self._vectors) + 8 + 1
        rng = np.random.default_rng(seed)
        self.weight = (rng.standard_normal((horizon * action_dim, n_in)) / np.sqrt(n_in)).astype(np.float32)
        self.committed: list[dict[str, Any]] = []
        self.closed = False
        self._lock = threading.Lock()

    def features(self, obs: dict[str, Any], step: int) -> np.ndarray:
        parts = [obs[k].reshape(-1, 3).mean(axis=0, dtype=np.float32) / 255.0 for k in self._images]
        parts += [np.asarray(obs[k], dtype=np.float32) for k in self._vectors]
        parts += [_prompt_features(obs.get("prompt", "")), np.array([step / 100.0], dtype=np.float32)]
        return np.concatenate(parts)

    def metadata(self) -> dict[str, Any]:
        return {
            "policy": "linear-reference",
            "action_horizon": self.horizon,
            "action_dim": self.action_dim,
            "observation_spec": self.spec.describe(),
        }

    def observation_spec(self) -> ObservationSpec:
        return self.spec

    def open_session(self) -> LinearSession:
        return LinearSession(self)

    def commit(self, records: list[dict[str, Any]]) -> None:
        with self._lock:
            self.committed.extend(records)

    def close(self) -> None:
        self.closed = True


class LinearSession(SwapsEpisodes):
    def __init__(self, service: LinearPolicyService) -> None:
        self.service = service
        self.episode_key: str | None = None
        self.pending: list[dict[str, Any]] = []
        self.step = 0

    def start_episode(self, episode_key: str, prompt: str) -> None:
        self.episode_key, self.pending, self.step = episode_key, [], 0

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        x = self.service.features(obs, self.step)
        actions = np.tanh(self.service.weight @ x).reshape(self.service.horizon, self.service.action_dim)
        # Record only after the actions exist: a failed request leaves no trace.
        self.pending.append({"episode_id": self.episode_key, "step": self.step, "prompt": obs.get("prompt", "")})
        self.step += 1
        return actions

    def suspend_episode(self) -> tuple:
        state = (self.episode_key, self.pending, self.step)
        self.episode_key, self.pending, self.step = None, [], 0
        return state

    def resume_episode(self, state: tuple) -> None:
        self.episode_key, self.pending, self.step = state

    def end_episode(self, success: bool) -> dict[str, Any]:
        n = len(self.pending)
        if success:
            self.service.commit(self.pending)
        self.pending, self.episode_key = [], None
        return {"committed": n if success else 0, "discarded": 0 if success else n}
