"""Behaviour cloning of a :class:`~echo_vla.policies.tiny_pi0.TinyPi0` with pi0's flow-matching loss."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .modeling import TinyPi0


@dataclass
class PolicyTrainConfig:
    """Behaviour-cloning settings for :func:`train_policy`."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    val_fraction: float = 0.1  # of episodes, held out for the validation loss
    eval_every: int = 200
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def _field(ep: Any, *names: str) -> Any:
    for name in names:
        value = ep.get(name) if isinstance(ep, dict) else getattr(ep, name, None)
        if value is not None:
            return value
    raise ValueError(f"episode has none of the fields {names}")


@dataclass
class ChunkDataset:
    """Every step of every episode as a BC sample: state, instruction index, the next H actions, pad mask.

    Chunks that run past an episode's end are padded by repeating the last action and marked in
    ``is_pad`` so the loss ignores them (pi0's ``action_is_pad``).
    """

    states: torch.Tensor  # [N, S]
    actions: torch.Tensor  # [N, H, A]
    is_pad: torch.Tensor  # [N, H] bool
    instr_index: torch.Tensor  # [N] long, into ``instructions``
    episode_index: torch.Tensor  # [N] long
    step: torch.Tensor  # [N] long
    instructions: list[str]

    @classmethod
    def from_episodes(cls, episodes: list[Any], chunk_size: int) -> ChunkDataset:
        if not episodes:
            raise ValueError("need at least one episode")
        instructions: list[str] = []
        lookup: dict[str, int] = {}
        S, A, P, Ix, E, T = [], [], [], [], [], []
        for e, ep in enumerate(episodes):
            state = np.asarray(_field(ep, "state", "states"), dtype=np.float32)
            action = np.asarray(_field(ep, "action", "actions"), dtype=np.float32)
            text = str(_field(ep, "instruction"))
            if state.ndim != 2 or action.ndim != 2 or state.shape[0] != action.shape[0] or state.shape[0] == 0:
                raise ValueError(f"episode {e}: state {state.shape} and action {action.shape} must be [T, .] with T >= 1")
            n = state.shape[0]
            idx = np.minimum(np.arange(n)[:, None] + np.arange(chunk_size)[None, :], n - 1)
            pad = (np.arange(n)[:, None] + np.arange(chunk_size)[None, :]) >= n
            if text not in lookup:
                lookup[text] = len(instructions)
                instructions.append(text)
            S.append(state)
            A.append(action[idx])
            P.append(pad)
            Ix.append(np.full(n, lookup[text]))
            E.append(np.full(n, e))
            T.append(np.arange(n))
        return cls(
            states=torch.from_numpy(np.concatenate(S)),
            actions=torch.from_numpy(np.concatenate(A)),
            is_pad=torch.from_numpy(np.concatenate(P)),
            instr_index=torch.from_numpy(np.concatenate(Ix)).long(),
            episode_index=torch.from_numpy(np.concatenate(E)).long(),
            step=torch.from_numpy(np.concatenate(T)).long(),
            instructions=instructions,
        )

    def __len__(self) -> int:
        return int(self.states.shape[0])


class InstructionTable:
    """Instruction token embeddings looked up by index, encoded once."""

    def __init__(self, policy: TinyPi0, instructions: list[str]) -> None:
        self.tokens, self.mask = policy.encode_instructions(instructions)

    def __call__(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.tokens[index], self.mask[index]


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Episode indices for training and validation (at least one training episode)."""
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = min(int(round(n * val_fraction)), n - 1)
    return sorted(order[n_val:]), sorted(order[:n_val])


@torch.no_grad()
def evaluate_flow_loss(
    policy: TinyPi0, data: ChunkDataset, table: InstructionTable, rows: torch.Tensor, seed: int = 1234,
    batch_size: int = 256,
) -> float:
    """Mean flow-matching loss over ``rows`` with fixed noise and times (comparable across calls)."""
    if rows.numel() == 0:
        return float("nan")
    g = torch.Generator().manual_seed(seed)
    total, count = 0.0, 0
    was = policy.training
    policy.eval()
    for start in range(0, rows.numel(), batch_size):
        r = rows[start : start + batch_size]
        tokens, mask = table(data.instr_index[r])
        loss = policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=g)
        total += float(loss.sum())
        count += int(r.numel())
    policy.train(was)
    return total / count


def train_policy(policy: TinyPi0, episodes: list[Any], config: PolicyTrainConfig | None = None) -> dict[str, Any]:
    """Behaviour cloning of ``policy`` on ``episodes`` with the flow-matching loss.

    Sets the normalisation statistics from the training episodes, trains with AdamW, and returns a history
    ``{"step": [...], "train_loss": [...], "val_loss": [...], "train_episodes": n, "val_episodes": m}``
    where ``val_loss`` uses fixed noise so successive values are comparable.
    """
    cfg = config or PolicyTrainConfig()
    episodes = list(episodes)
    torch.manual_seed(cfg.seed)
    data = ChunkDataset.from_episodes(episodes, policy.config.chunk_size)
    if data.states.shape[1] != policy.config.state_dim or data.actions.shape[2] != policy.config.action_dim:
        raise ValueError(
            f"episodes have state {data.states.shape[1]}-d and actions {data.actions.shape[2]}-d; the policy "
            f"expects {policy.config.state_dim} and {policy.config.action_dim}"
        )
    train_eps, val_eps = split_episodes(len(episodes), cfg.val_fraction, cfg.seed)
    is_train = torch.isin(data.episode_index, torch.tensor(train_eps))
    train_rows, val_rows = torch.nonzero(is_train).flatten(), torch.nonzero(~is_train).flatten()
    policy.set_normalization(data.states[train_rows], data.actions[train_rows][:, 0])
    table = InstructionTable(policy, data.instructions)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr * 0.1)
    g = torch.Generator().manual_seed(cfg.seed)
    history: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [],
                               "train_episodes": len(train_eps), "val_episodes": len(val_eps),
                               "samples": len(data)}
    iterator = range(1, cfg.steps + 1)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(iterator, desc="train-policy", unit="step")
        iterator = bar
    policy.train()
    running = 0.0
    for step in iterator:
        r = train_rows[torch.randint(train_rows.numel(), (cfg.batch_size,), generator=g)]
        tokens, mask = table(data.instr_index[r])
        loss = policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=g).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        running += float(loss.detach())
        if step % cfg.eval_every == 0 or step == cfg.steps:
            n = cfg.eval_every if step % cfg.eval_every == 0 else step % cfg.eval_every
            history["step"].append(step)
            history["train_loss"].append(running / n)
            history["val_loss"].append(evaluate_flow_loss(policy, data, table, val_rows))
            running = 0.0
            if bar is not None:
                bar.set_postfix(train=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}")
    policy.eval()
    return history
