"""Helpers shared by the LeRobot integration tests (importable without LeRobot)."""

from __future__ import annotations

import torch

KINDS = ("pi0", "pi05", "smolvla")


class ProjSource(torch.nn.Module):
    """A minimal ResidualSource: ``proj(h_last)`` with a zero-initialised linear proj (as in Eq. 9).

    Counts its calls so tests can check there is one lookup per action chunk.
    """

    def __init__(self, width: int, expert_width: int) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(width, expert_width)
        torch.nn.init.zeros_(self.proj.weight)
        torch.nn.init.zeros_(self.proj.bias)
        self.calls = 0
        self.seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        from echo_vla.policies.base import BackboneAdapter

        self.calls += 1
        self.seen.append((h, h_mask))
        return self.proj(BackboneAdapter.pick_last(h, h_mask)).unsqueeze(1)

    def randomize(self, seed: int = 0, std: float = 0.5) -> None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            self.proj.weight.copy_(torch.randn(self.proj.weight.shape, generator=g) * std)
            self.proj.bias.copy_(torch.randn(self.proj.bias.shape, generator=g) * std)


def widths(policy) -> tuple[int, int]:
    """(D, D_expert) of a LeRobot policy."""
    from echo_vla.policies.lerobot import policy_widths

    return policy_widths(policy)


def chunk(policy, batch, seed: int = 123) -> torch.Tensor:
    """predict_action_chunk with fixed noise (LeRobot draws the noise from the global generator)."""
    policy.reset()
    torch.manual_seed(seed)
    return policy.predict_action_chunk(dict(batch))
