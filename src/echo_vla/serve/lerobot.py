"""Serving a LeRobot pi0 / pi0.5 / SmolVLA checkpoint, with ECHO memory per robot, over openpi's protocol.

``echo-vla serve --policy lerobot:<repo-or-path>`` builds a :class:`LeRobotPolicyService`. What every robot
shares and what each connection keeps are those of the TinyPi0 server (:mod:`echo_vla.serve.echo`): one
prototype ``EchoMemory`` (HAE, trained pathway) over one durable ``MemoryBank`` with its background
consolidator, and per connection an :class:`~echo_vla.serve.echo.EchoSession` (its own short-term buffer,
pending entries, noise stream and sub-goal tracker). Memory writes follow the same commit rule: sub-goal
transitions go to the bank's pool, ``"episode_end": {"success": true}`` commits them, anything else discards.

The wire is openpi's LIBERO layout: ``observation/state``, one uint8 ``HxWx3`` image per camera and
``prompt``. The checkpoint's cameras are matched to the wire by name with the same rules ``echo-vla eval``
uses for an env's cameras (:func:`~echo_vla.policies.lerobot.match_cameras`): a checkpoint camera named like
the agent-view camera (``image``, ``base_0_rgb``, ``agentview``, ...) reads ``observation/image``, one named
like the wrist camera (``image2``, ``wrist``, ``left_wrist_0_rgb``, ...) reads ``observation/wrist_image``;
``cameras`` (``--camera KEY=image``) maps one explicitly. A name that matches nothing is an error at start;
an observation without a camera the checkpoint reads is refused naming the key (and what the message sent
instead). Each observation then goes through the checkpoint's own pre- and post-processors
(:func:`~echo_vla.policies.lerobot.env_observation_to_lerobot`, as in ``eval``); the policy resizes the frames
itself, so any frame size is accepted.

Requests waiting together are batched into one ``predict_action_chunk`` call (whole chunks: LeRobot's
sampling loop runs inside the policy, so a late request waits for the running chunk), each row with its own
seeded noise and its own ECHO state (the residual is computed row by row by each robot's ``EchoMemory``
through the shared router, as for TinyPi0).

LeRobot is imported lazily (it needs Python >= 3.12); importing this module does not need it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.serve.echo import (
    _NO_SESSION,
    STATE_KEY,
    Batcher,
    EchoServiceBase,
    EchoSession,
    _Row,
    check_serve_inputs,
    open_echo,
)
from echo_vla.serve.spec import STATE_MAX_ABS, ArraySpec, ObservationSpec

__all__ = ["LeRobotPolicyService", "WIRE_PREFIX", "wire_cameras", "lerobot_spec"]

log = logging.getLogger("echo_vla.serve")

WIRE_PREFIX = "observation/"  # openpi's LIBERO keys: observation/image, observation/wrist_image, observation/state


def wire_cameras(config: Any, cameras: Mapping[str, str] | None = None) -> dict[str, str]:
    """``{wire key: checkpoint camera key}``, e.g. ``{"observation/image": "observation.images.image"}``.

    Each checkpoint camera is matched to an env camera (``image`` | ``wrist_image``) by
    :func:`~echo_vla.policies.lerobot.match_cameras` (``cameras``: checkpoint key -> env camera, explicit) and
    read from ``observation/<env camera>``. Raises ValueError naming the cameras that match nothing.
    """
    from echo_vla.policies.lerobot import match_cameras

    return {f"{WIRE_PREFIX}{env}": key for key, env in match_cameras(list(config.image_features), cameras).items()}


def lerobot_spec(config: Any, cameras: Mapping[str, str] | None = None) -> ObservationSpec:
    """The wire observation a LeRobot checkpoint needs: its matched cameras (uint8 ``HxWx3``, any size: the
    policy resizes), its state width and the prompt."""
    image = ArraySpec((None, None, 3), kinds="u", cast=None, itemsize=1)
    wires = wire_cameras(config, cameras)
    state_dim = int(config.input_features["observation.state"].shape[0])
    return ObservationSpec(
        arrays={**{w: image for w in wires}, STATE_KEY: ArraySpec((state_dim,), kinds="fi", max_abs=STATE_MAX_ABS)},
        text=("prompt",),
        notes={w: f"the checkpoint's camera {key}" for w, key in wires.items()},
    )


@dataclass
class _ObsRequest:
    raw: dict[str, Any]  # one raw LeRobot observation (env_observation_to_lerobot)
    noise: torch.Tensor  # [1, chunk, max_action_dim]
    session: EchoSession | None = None
    future: Future = field(default_factory=Future)
    queued_at: float = 0.0


class LeRobotPolicyService(EchoServiceBase):
    """A LeRobot pi0 / pi0.5 / SmolVLA checkpoint (+ ECHO) for the websocket server.

    ``lerobot_policy``: anything with ``.policy``, ``.preprocessor``, ``.postprocessor`` (a
    :class:`~echo_vla.policies.lerobot.LeRobotPolicy` from ``load_lerobot_policy``, or a tiny one). ``echo``,
    ``bank``, ``judge``, ``commit_judge`` and ``seed`` as for :class:`~echo_vla.serve.echo.EchoPolicyService`;
    ``cameras`` maps checkpoint camera keys to ``image`` / ``wrist_image`` where the names do not match.
    """

    def __init__(self, lerobot_policy: Any, *, echo: Any | None = None, bank: Any | None = None, seed: int = 0,
                 name: str | None = None, cameras: Mapping[str, str] | None = None, judge: str = "gripper",
                 commit_judge: str | None = None, max_batch: int = 16) -> None:
        from echo_vla.policies.lerobot import CpuBridge, adapter_for, policy_widths

        self.lp = lerobot_policy
        self.policy = lerobot_policy.policy
        config = self.policy.config
        self.policy_type = str(config.type)
        self.explicit_cameras = dict(cameras or {})
        self.spec = lerobot_spec(config, self.explicit_cameras)  # unmatched cameras fail before anything starts
        self.cameras = wire_cameras(config, self.explicit_cameras)
        width, expert_width = policy_widths(self.policy)
        self._init_memory(echo, bank, seed=seed, name=name or f"lerobot:{self.policy_type}", judge=judge,
                          commit_judge=commit_judge, state_dim=int(config.input_features["observation.state"].shape[0]),
                          width=width, expert_width=expert_width)
        self.chunk_size = int(config.chunk_size)
        self.action_dim = int(config.output_features["action"].shape[0])
        self.noise_dim = int(config.max_action_dim)
        self.policy.eval()
        self.adapter = None
        try:
            if self.echo is not None:
                # ECHO runs on the CPU next to its bank; a policy on a GPU sends h over and gets the residual back
                source = self.router if self.device.type == "cpu" else CpuBridge(self.router)
                self.adapter = adapter_for(self.policy).attach(self.policy, source)
            self.batcher = Batcher(self._run_batch, max_batch=max_batch)
        except Exception:
            if self.consolidator is not None:
                self.consolidator.stop()
            if self.adapter is not None:
                self.adapter.detach()
            raise

    @classmethod
    def from_spec(cls, policy: str | Any, *, memory: str | Path | None = None, hae: str | Path | None = None,
                  pathway: str | Path | None = None, variant: str = "echo", seed: int = 0, judge: str = "gripper",
                  commit_judge: str | None = None, cameras: Mapping[str, str] | None = None,
                  device: str | None = None, warm_up: bool = True, max_batch: int = 16) -> LeRobotPolicyService:
        """Load ``lerobot:<repo-or-path>`` (or take an already loaded policy) with what ``variant`` needs: the
        HAE, the pathway (a fresh, zero-initialised one when omitted) and the bank folder (created when
        missing); the flags' rules are :func:`~echo_vla.serve.echo.check_serve_inputs`'. Raises ValueError
        for a missing or inapplicable input, an unmatched camera, or an HAE / pathway of another width."""
        check_serve_inputs(variant, hae=hae, memory=memory, pathway=pathway)  # before the model loads
        if isinstance(policy, str):
            from echo_vla.policies.lerobot import load_lerobot_policy

            lp = load_lerobot_policy(policy, device=device)
        else:
            lp = policy
        wire_cameras(lp.policy.config, cameras)  # before the HAE and the bank are opened
        from echo_vla.policies.lerobot import policy_widths

        width, expert_width = policy_widths(lp.policy)
        echo, bank = open_echo(variant=variant, hae=hae, memory=memory, pathway=pathway, width=width,
                               expert_width=expert_width)
        try:
            service = cls(lp, echo=echo, bank=bank, seed=seed, name=_service_name(lp), cameras=cameras, judge=judge,
                          commit_judge=commit_judge, max_batch=max_batch)
        except Exception:
            if bank is not None:
                bank.close()
            raise
        if warm_up:
            try:
                service.warm_up()
            except Exception:
                service.close()
                raise
        return service

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    # --- PolicyService ---------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        return self._with_memory({
            "policy": self.name,
            "policy_type": self.policy_type,
            "action_horizon": self.chunk_size,
            "action_dim": self.action_dim,
            "state_dim": self.state_dim,
            "variant": self.variant,
            "judge": self.judge,
            "commit_judge": self.commit_judge or "none",
            "cameras": dict(self.cameras),
            "observation_spec": self.spec.describe(),
        })

    def _warm_observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {STATE_KEY: np.zeros(self.state_dim, np.float32)}
        for wire, key in self.cameras.items():
            _, height, width = self.policy.config.image_features[key].shape
            obs[wire] = np.zeros((height, width, 3), np.uint8)
        return obs

    # --- inference -------------------------------------------------------------------------------------
    def infer_row(self, obs: dict[str, Any], prompt: str, generator: torch.Generator,
                  session: EchoSession | None = None) -> _Row:
        """One chunk ``[chunk, action_dim]`` in the robot's units for a validated wire observation; the noise
        ``[1, chunk, max_action_dim]`` comes from ``generator`` (the session's, seeded per episode)."""
        from echo_vla.policies.lerobot import env_observation_to_lerobot

        env_obs = {"state": obs[STATE_KEY], **{w[len(WIRE_PREFIX):]: obs[w] for w in self.cameras}}
        raw = env_observation_to_lerobot(env_obs, prompt, self.policy.config, self.explicit_cameras)
        noise = torch.randn(1, self.chunk_size, self.noise_dim, generator=generator)
        return self.batcher.submit(_ObsRequest(raw, noise, session))

    @torch.no_grad()
    def _run_batch(self, batch: list[_ObsRequest]) -> list[_Row]:
        """One ``predict_action_chunk`` for the waiting requests: the checkpoint's processors, one noise row
        and one memory lookup per robot. A failure restores every robot's short-term buffer (the batcher then
        retries the rows one by one)."""
        from echo_vla.policies.lerobot import stack_observations

        sessions = [r.session for r in batch]
        snapshots = [s.snapshot() if s is not None else None for s in sessions]
        self.router.sessions, self.router.h_last = [s or _NO_SESSION for s in sessions], None
        try:
            model_batch = self.lp.preprocessor(stack_observations([r.raw for r in batch]))
            noise = torch.cat([r.noise for r in batch]).to(self.device)
            chunk = self.policy.predict_action_chunk(model_batch, noise=noise)
            actions = self.lp.postprocessor(chunk).detach().float().cpu().numpy()
        except Exception:
            for s, snap in zip(sessions, snapshots, strict=True):
                if s is not None:
                    s.restore(snap)
            raise
        h_last = self.router.h_last if self.adapter is not None else None
        return [_Row(actions[i], None if h_last is None else h_last[i].clone()) for i in range(len(batch))]


def _service_name(lp: Any) -> str:
    """``lerobot:<type>:<checkpoint folder name or hub id>``."""
    kind = str(lp.policy.config.type)
    source = getattr(lp, "source", None) or getattr(lp, "folder", None)
    if source is None:
        return f"lerobot:{kind}"
    path = Path(str(source)).expanduser()
    return f"lerobot:{kind}:{path.name if path.is_dir() else source}"
