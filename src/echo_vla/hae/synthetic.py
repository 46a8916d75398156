"""A synthetic task / sub-goal hierarchy embedded in R^in_dim, for tests, docs and smoke runs."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class SyntheticHierarchy:
    """Paired hidden states of a synthetic hierarchy (row i of ``parents`` and ``children`` is one pair).

    ``task`` and ``subgoal`` give each pair's task index and sub-goal index within the task.
    """

    parents: torch.Tensor
    children: torch.Tensor
    task: torch.Tensor
    subgoal: torch.Tensor


class HierarchyGenerator:
    """Task prototypes with sub-goal children, pushed through a fixed random nonlinear map.

    In a ``source_dim``-d source space, task t has a prototype ``mu_t ~ N(0, I)`` and sub-goal s of task t
    the point ``mu_t + delta_ts`` with ``delta_ts ~ N(0, subgoal_scale^2 I)``. An episode of task t draws its
    parent (instruction) state ``mu_t + eps`` and, for each sub-goal, a child ``mu_t + delta_ts + eps'``
    (``eps`` of scale ``noise``). Both go through ``f(x) = A2 tanh(A1 x + b1)`` into R^in_dim, with A1, b1,
    A2 fixed by ``seed``, as a VLM's hidden states would be a nonlinear function of the task content.
    The same generator (same seed) can draw any number of independent train and held-out episodes.
    """

    def __init__(
        self,
        in_dim: int = 64,
        n_tasks: int = 12,
        subgoals_per_task: int = 4,
        source_dim: int = 16,
        subgoal_scale: float = 0.6,
        noise: float = 0.05,
        seed: int = 0,
    ) -> None:
        if min(in_dim, n_tasks, subgoals_per_task, source_dim) < 1:
            raise ValueError("in_dim, n_tasks, subgoals_per_task and source_dim must be >= 1")
        g = torch.Generator().manual_seed(seed)
        self.in_dim, self.n_tasks, self.subgoals_per_task = in_dim, n_tasks, subgoals_per_task
        self.noise = float(noise)
        self.prototypes = torch.randn(n_tasks, source_dim, generator=g)
        self.offsets = subgoal_scale * torch.randn(n_tasks, subgoals_per_task, source_dim, generator=g)
        width = max(in_dim, 2 * source_dim)
        self.a1 = torch.randn(width, source_dim, generator=g) / source_dim**0.5
        self.b1 = 0.1 * torch.randn(width, generator=g)
        self.a2 = torch.randn(in_dim, width, generator=g) / width**0.5

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The fixed nonlinear map from the source space to R^in_dim."""
        return torch.tanh(x @ self.a1.T + self.b1) @ self.a2.T

    def sample(self, episodes_per_task: int, seed: int) -> SyntheticHierarchy:
        """Draw ``episodes_per_task`` episodes of every task: ``n_tasks * episodes_per_task * subgoals`` pairs."""
        g = torch.Generator().manual_seed(seed)
        t = torch.arange(self.n_tasks).repeat_interleave(episodes_per_task)  # one entry per episode
        parent_src = self.prototypes[t] + self.noise * torch.randn(
            len(t), self.prototypes.shape[1], generator=g
        )
        s = self.subgoals_per_task
        child_src = (
            self.prototypes[t][:, None, :]
            + self.offsets[t]
            + self.noise * torch.randn(len(t), s, self.prototypes.shape[1], generator=g)
        )
        parents = self.embed(parent_src).repeat_interleave(s, dim=0)
        children = self.embed(child_src.reshape(-1, child_src.shape[-1]))
        return SyntheticHierarchy(
            parents=parents.float(),
            children=children.float(),
            task=t.repeat_interleave(s),
            subgoal=torch.arange(s).repeat(len(t)),
        )
