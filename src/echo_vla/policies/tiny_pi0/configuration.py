"""TinyPi0's configuration: the sizes of the built-in policy, stored in every checkpoint's ``config.json``."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from echo_vla.policies.text import TEXT_DIM


@dataclass
class TinyPi0Config:
    """Sizes of the built-in policy. Defaults fit Meta-World (39-d state, 4-d actions) and train on a CPU."""

    state_dim: int = 39
    action_dim: int = 4
    chunk_size: int = 10
    text_dim: int = TEXT_DIM
    image_dim: int = 0  # 0: no image tokens; else the width of precomputed image features
    width: int = 128  # prefix hidden size D (what ECHO's HAE encodes)
    depth: int = 2
    heads: int = 4
    expert_width: int = 64  # D_expert
    expert_depth: int = 2
    expert_heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    max_lang_tokens: int = 32
    num_steps: int = 10  # Euler steps in sample_actions
    # token order of the prefix: False = pi0's [state, image..., language...] (h_last is the last instruction
    # token); True = pi0.5's [image..., language..., state] (the state follows the prompt, so h_last is the
    # state token, conditioned on the task and carrying the observation at full resolution)
    state_last: bool = False

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "chunk_size", "text_dim", "width", "depth", "heads",
                     "expert_width", "expert_depth", "expert_heads", "max_lang_tokens", "num_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TinyPi0Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.image_dim < 0:
            raise ValueError(f"TinyPi0Config.image_dim must be >= 0, got {self.image_dim}")
        if self.width % self.heads or self.expert_width % self.expert_heads:
            raise ValueError("width and expert_width must be divisible by their head counts")
        if self.expert_width % 2:
            raise ValueError("expert_width must be even (sine-cosine timestep embedding)")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TinyPi0Config:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TinyPi0Config keys: {sorted(unknown)}")
        return cls(**data)
