"""Serving TinyPi0 (optionally with ECHO memory) behind the :mod:`echo_vla.serve.protocol` contract.

One :class:`EchoPolicyService` holds the policy weights and the memory bank; each connection's
:class:`EchoSession` keeps its own episode state: the sampling noise generator (seeded per episode, so an
episode's actions do not depend on what other robots do), the sub-goal tracker, and its ECHO state.

The policy is shared, and its adapter hooks are per model, so one thread runs it: a :class:`Batcher` takes
the requests waiting at that moment (from any number of robots) and samples them as one batch. Nothing waits
for a batch to fill: a lone request runs at once, and under load the requests that queued during one forward
pass share the next. Each row keeps its own noise (drawn from its session's generator), so batching never
changes a robot's actions beyond float rounding.
"""

from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.policies.tiny_pi0 import TinyPi0
from echo_vla.serve.spec import ArraySpec, ObservationSpec

__all__ = ["Batcher", "EchoPolicyService", "EchoSession", "STATE_KEY", "IMAGE_KEYS"]

STATE_KEY = "observation/state"
IMAGE_KEYS = ("observation/image", "observation/wrist_image")


@dataclass
class _Request:
    state: np.ndarray  # [S] float32
    prompt: str
    noise: torch.Tensor  # [1, H, A]
    future: Future = field(default_factory=Future)


class Batcher:
    """One worker thread that runs ``run_batch(requests) -> [B, H, A]`` on whatever requests are waiting.

    ``submit`` blocks its caller until that request's row is ready. If a batch raises, its requests are
    retried one by one so that only the request at fault gets the error.
    """

    def __init__(self, run_batch: Any, max_batch: int = 16) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.run_batch, self.max_batch = run_batch, max_batch
        self._queue: queue.Queue[_Request | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="echo-serve-batcher", daemon=True)
        self._thread.start()
        self.batches = 0
        self.rows = 0

    def submit(self, request: _Request) -> np.ndarray:
        if not self._thread.is_alive():
            raise RuntimeError("the inference worker has stopped (server shutting down)")
        self._queue.put(request)
        return request.future.result()

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            self._run(batch)
            if stop:
                return

    def _run(self, batch: list[_Request]) -> None:
        try:
            out = self.run_batch(batch)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].future.set_exception(exc)
                return
            for r in batch:
                self._run([r])
            return
        self.batches += 1
        self.rows += len(batch)
        for i, r in enumerate(batch):
            r.future.set_result(out[i])

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(30)
        while True:  # anything submitted after the stop marker gets an error, not a hang
            try:
                r = self._queue.get_nowait()
            except queue.Empty:
                return
            if r is not None:
                r.future.set_exception(RuntimeError("server shutting down"))


class EchoPolicyService:
    """TinyPi0 (+ ECHO) for the websocket server. ``variant="vanilla"`` serves the bare policy."""

    def __init__(self, policy: TinyPi0, *, variant: str = "vanilla", seed: int = 0, image_size: int = 224,
                 name: str = "tiny-pi0", max_batch: int = 16) -> None:
        if policy.config.image_dim:
            raise ValueError(
                f"this TinyPi0 takes {policy.config.image_dim}-d image features, which the openpi wire format "
                "does not carry; serve a policy built with image_dim=0"
            )
        if variant != "vanilla":
            raise ValueError(f"variant {variant!r} needs ECHO memory; this build serves only 'vanilla'")
        self.policy = policy.eval()
        self.variant, self.seed, self.image_size, self.name = variant, int(seed), image_size, name
        self.closed = False
        self.batcher = Batcher(self._sample_batch, max_batch=max_batch)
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
        service = cls(model, variant=variant, seed=seed, name=f"tiny-pi0:{path.name}")
        service.warm_up()
        return service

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
        self.batcher.close()
        self.closed = True

    def warm_up(self, prompt: str = "pick up the object") -> None:
        """Load the text encoder and run one chunk now, so the first robot does not wait for it."""
        self.act(np.asarray(self.policy.state_mean, dtype=np.float32), prompt, torch.Generator().manual_seed(0))

    # --- inference -------------------------------------------------------------------------------------
    @torch.no_grad()
    def _sample_batch(self, batch: list[_Request]) -> np.ndarray:
        states = torch.from_numpy(np.stack([r.state for r in batch]))
        tokens, mask = self.policy.encode_instructions([r.prompt for r in batch])
        noise = torch.cat([r.noise for r in batch])
        return self.policy.sample_actions(states, tokens, mask, noise=noise).cpu().numpy()

    def act(self, state: np.ndarray, prompt: str, generator: torch.Generator) -> np.ndarray:
        """One raw action chunk ``[H, action_dim]``; ``generator`` supplies this request's noise.

        The noise is drawn exactly as ``TinyPi0.act`` draws it, so a served episode reproduces a local one.
        """
        cfg = self.policy.config
        noise = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=generator)
        return self.batcher.submit(_Request(np.asarray(state, dtype=np.float32), prompt, noise))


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
