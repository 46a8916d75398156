"""Serving TinyPi0 (optionally with ECHO memory) behind the :mod:`echo_vla.serve.protocol` contract.

One :class:`EchoPolicyService` holds the policy weights and the memory bank; each connection's
:class:`EchoSession` keeps its own episode state: the sampling noise generator (seeded per episode, so an
episode's actions do not depend on what other robots do), the sub-goal tracker, and its ECHO state. The
policy is shared, so inference runs under one lock: the adapter's capture/inject hooks and the policy's
train/eval flag are per-model, not per-call. On a 2-core machine serialising inference costs nothing;
decoding, validation and I/O still run concurrently.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.policies.tiny_pi0 import TinyPi0
from echo_vla.serve.spec import ArraySpec, ObservationSpec

__all__ = ["EchoPolicyService", "EchoSession", "STATE_KEY", "IMAGE_KEYS"]

STATE_KEY = "observation/state"
IMAGE_KEYS = ("observation/image", "observation/wrist_image")


class EchoPolicyService:
    """TinyPi0 (+ ECHO) for the websocket server. ``variant="vanilla"`` serves the bare policy."""

    def __init__(self, policy: TinyPi0, *, variant: str = "vanilla", seed: int = 0, image_size: int = 224,
                 name: str = "tiny-pi0") -> None:
        if policy.config.image_dim:
            raise ValueError(
                f"this TinyPi0 takes {policy.config.image_dim}-d image features, which the openpi wire format "
                "does not carry; serve a policy built with image_dim=0"
            )
        if variant != "vanilla":
            raise ValueError(f"variant {variant!r} needs ECHO memory; this build serves only 'vanilla'")
        self.policy = policy.eval()
        self.variant, self.seed, self.image_size, self.name = variant, int(seed), image_size, name
        self.lock = threading.Lock()
        self.closed = False
        cfg = policy.config
        image = ArraySpec((image_size, image_size, 3), kinds="u", cast=None, itemsize=1)
        # The wire carries the cameras (openpi's LIBERO client always sends them); this policy reads
        # proprioception and language only, so the frames are checked when present but not required.
        self.spec = ObservationSpec(
            arrays={IMAGE_KEYS[0]: image, IMAGE_KEYS[1]: image, STATE_KEY: ArraySpec((cfg.state_dim,), kinds="fi")},
            text=("prompt",),
            optional=frozenset(IMAGE_KEYS),
        )

    @classmethod
    def from_paths(cls, policy: str | Path, memory: str | Path | None = None, variant: str = "echo",
                   seed: int = 0, text_encoder: Any = None) -> EchoPolicyService:
        """Load a TinyPi0 checkpoint folder (and, for ECHO variants, the memory bank folder)."""
        path = Path(policy)
        if not path.is_dir():
            raise ValueError(f"--policy {policy}: not a folder (expected a TinyPi0 checkpoint or 'linear')")
        model = TinyPi0.load(path, text_encoder=text_encoder)
        if memory is None and variant != "vanilla":
            raise ValueError(f"variant {variant!r} needs --memory BANK (or use --variant vanilla)")
        return cls(model, variant=variant, seed=seed, name=f"tiny-pi0:{path.name}")

    # --- PolicyService ---------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        cfg = self.policy.config
        return {
            "policy": self.name,
            "action_horizon": cfg.chunk_size,
            "action_dim": cfg.action_dim,
            "state_dim": cfg.state_dim,
            "variant": self.variant,
            "observation_spec": self.spec.describe(),
        }

    def observation_spec(self) -> ObservationSpec:
        return self.spec

    def open_session(self) -> EchoSession:
        return EchoSession(self)

    def close(self) -> None:
        self.closed = True

    # --- inference -------------------------------------------------------------------------------------
    def act(self, state: np.ndarray, prompt: str, generator: torch.Generator) -> np.ndarray:
        """One raw action chunk ``[H, action_dim]`` (under the model lock)."""
        with self.lock:
            return self.policy.act({"state": state}, prompt, generator=generator)


class EchoSession:
    """One robot's episode state against a shared :class:`EchoPolicyService`."""

    def __init__(self, service: EchoPolicyService) -> None:
        self.service = service
        self.episode_key: str | None = None
        self.prompt: str | None = None
        self.generator = torch.Generator()
        self.steps = 0

    def start_episode(self, episode_key: str, prompt: str) -> None:
        self.episode_key, self.prompt, self.steps = episode_key, prompt, 0
        self.generator.manual_seed(self.service.seed)

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        assert self.prompt is not None, "start_episode first"
        state = np.asarray(obs[STATE_KEY], dtype=np.float32)
        # Keep the generator's state if inference fails, so a failed request changes nothing.
        snapshot = self.generator.get_state()
        try:
            actions = self.service.act(state, self.prompt, self.generator)
        except Exception:
            self.generator.set_state(snapshot)
            raise
        self.steps += 1
        return actions

    def end_episode(self, success: bool) -> dict[str, Any]:
        self.episode_key, self.prompt = None, None
        return {"committed": 0, "discarded": 0}
