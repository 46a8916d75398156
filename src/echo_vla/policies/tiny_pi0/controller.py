"""Closed-loop control with a :class:`~echo_vla.policies.tiny_pi0.TinyPi0`, one environment at a time."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from echo_vla.policies.base import BackboneAdapter

from .modeling import TinyPi0


class TinyPi0Controller:
    """Closed-loop control with a :class:`TinyPi0` in the ``echo_vla.envs`` policy convention.

    ``reset(instruction)`` returns the instruction hidden state (mean of the prefix states over the language
    tokens, the ECHO parent node); calling it with an observation returns ``PolicyOutput(action, hidden)``
    where ``hidden`` is ``h_last`` of that observation's prefix. A new chunk is sampled every
    ``replan_every`` steps (open-loop in between); with ECHO attached, one memory lookup per chunk.
    """

    def __init__(self, policy: TinyPi0, replan_every: int | None = None, echo: Any | None = None, seed: int = 0) -> None:
        self.policy = policy
        self.replan_every = int(replan_every or policy.config.chunk_size)
        if not 1 <= self.replan_every <= policy.config.chunk_size:
            raise ValueError(f"replan_every must be in [1, {policy.config.chunk_size}], got {replan_every}")
        self.echo = echo
        self.generator = torch.Generator().manual_seed(seed)
        self._chunk: np.ndarray | None = None
        self._cursor = 0
        self.instruction: str | None = None

    def reset(self, instruction: str) -> np.ndarray:
        self.instruction = instruction
        self.policy.set_instruction(instruction)
        self._chunk, self._cursor = None, 0
        if self.echo is not None:
            self.echo.reset(instruction)
        tokens, mask = self.policy.encode_instructions([instruction])
        dummy = torch.zeros(1, self.policy.config.state_dim) + self.policy.state_mean
        with torch.no_grad():
            h, hmask = TinyPi0.embed_prefix(self.policy, dummy, tokens, mask)  # class method: no ECHO capture
        return BackboneAdapter.language_pool(h, hmask, mask, int(self.policy.config.state_last))[0].numpy().astype(np.float32)

    def __call__(self, obs: dict[str, Any]) -> Any:
        from echo_vla.envs.base import PolicyOutput

        if self._chunk is None or self._cursor >= self.replan_every:
            self._chunk = self.policy.act(obs, self.instruction, generator=self.generator)
            self._cursor = 0
        # the class method, not the instance hook: recording the hidden state must not count as a lookup
        state, tokens, mask, image = self.policy._obs_inputs(obs, self.instruction)
        with torch.no_grad():
            h, mask = TinyPi0.embed_prefix(self.policy, state, tokens, mask, image)
        hidden = BackboneAdapter.pick_last(h, mask)[0].detach().numpy().astype(np.float32)
        action = self._chunk[self._cursor]
        self._cursor += 1
        return PolicyOutput(action=action.astype(np.float32), hidden=hidden)
