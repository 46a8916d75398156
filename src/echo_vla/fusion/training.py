"""Training the memory pathway with the base policy frozen (Sec. 3.4).

The alignment cross-attention, the gate, proj and the null slot (optionally the HAE too) are trained on the
policy's own flow-matching loss, with memories retrieved from the bank for every training sample exactly as
the online loop would retrieve them (same query, same short-term buffer content, Eq. 7). The policy's
weights never change; only the residual it receives through the adapter does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from echo_vla.fusion.echo import EchoMemory, short_term_means, short_term_slots
from echo_vla.policies.base import BackboneAdapter
from echo_vla.policies.tiny_pi0 import ChunkDataset, InstructionTable, TinyPi0, TinyPi0Adapter, split_episodes


@dataclass
class PathwayTrainConfig:
    """Settings for :func:`train_memory_pathway`."""

    steps: int = 500
    batch_size: int = 64
    lr: float = 1e-3  # proj (and the HAE with train_hae)
    # alignment, gate and null slot: their 512-d projections start at the identity / a balanced gate, and at
    # proj's rate they drift from it within a few hundred steps, turning z_mem into noise before proj has
    # learned to read it; None: the same rate as proj, 0: frozen at their initialisation
    module_lr: float | None = None
    weight_decay: float = 0.0
    train_hae: bool = False  # also fine-tune the HAE (encoder of the query and decoder of v_prior)
    val_fraction: float = 0.2  # of episodes, held out
    eval_every: int = 100
    stride: int | None = None  # steps between lookups for z_short; None: the policy's chunk size
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1:
            raise ValueError("steps, batch_size and eval_every must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.module_lr is not None and self.module_lr < 0:
            raise ValueError(f"module_lr must be >= 0 or None, got {self.module_lr}")


class _BatchContext:
    """A ``ResidualSource`` that fuses precomputed per-sample context (training and validation)."""

    def __init__(self, echo: EchoMemory, train_hae: bool) -> None:
        self.echo, self.train_hae = echo, train_hae
        self.z = self.z_short = self.mem_z = self.mem_valid = None

    def set(self, z: torch.Tensor, z_short: torch.Tensor, mem_z: torch.Tensor | None, mem_valid: torch.Tensor | None) -> None:
        self.z, self.z_short, self.mem_z, self.mem_valid = z, z_short, mem_z, mem_valid

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        h_last = BackboneAdapter.pick_last(h, h_mask).detach()
        z = self.echo.hae.encode(h_last) if self.train_hae else self.z
        return self.echo.fuse(h_last, z, self.z_short, self.mem_z, self.mem_valid).residual.to(suffix.dtype)


@torch.no_grad()
def _latents(policy: TinyPi0, echo: EchoMemory, data: ChunkDataset, table: InstructionTable, batch: int = 512):
    out = []
    for s in range(0, len(data), batch):
        r = torch.arange(s, min(s + batch, len(data)))
        tokens, mask = table(data.instr_index[r])
        h, hm = TinyPi0.embed_prefix(policy, data.states[r], tokens, mask)  # class method: no adapter hooks
        out.append(echo.encode_state(h, hm)[1])
    return torch.cat(out)


@torch.no_grad()
def _retrieve_all(echo: EchoMemory, z: torch.Tensor, data: ChunkDataset, episode_ids: list[str]):
    K = echo.config.k_ret
    mem_z = torch.zeros(len(data), K, z.shape[1])
    valid = torch.zeros(len(data), K, dtype=torch.bool)
    saved = echo.episode_id
    try:
        for e in torch.unique(data.episode_index).tolist():
            rows = torch.nonzero(data.episode_index == e).flatten()
            echo.episode_id = episode_ids[e]  # exclude_same_episode filters on this
            found = echo.retrieve(z[rows])
            mem_z[rows], valid[rows] = found.z, found.valid
    finally:
        echo.episode_id = saved
    return mem_z, valid


def train_memory_pathway(
    echo: EchoMemory, policy: TinyPi0, episodes: list[Any], config: PathwayTrainConfig | None = None,
    val_episodes: list[Any] | None = None,
) -> dict[str, Any]:
    """Train ECHO's pathway on ``episodes`` (BC targets) with ``policy`` frozen; memories come from
    ``echo.memory`` (build the bank first).

    ``val_episodes``: the validation set (e.g. configurations disjoint from every episode the policy and the
    pathway trained on); None holds out ``config.val_fraction`` of ``episodes``.
    Returns ``{"step", "train_loss", "val_loss", "base_val_loss", ...}``: ``base_val_loss`` is the frozen
    policy without ECHO on the same held-out samples, noise and flow times as ``val_loss``.
    """
    cfg = config or PathwayTrainConfig()
    episodes = list(episodes)
    n_train = len(episodes)
    if val_episodes is not None:
        if not val_episodes:
            raise ValueError("val_episodes is empty: pass None to hold out a fraction of episodes instead")
        episodes += list(val_episodes)
    torch.manual_seed(cfg.seed)
    data = ChunkDataset.from_episodes(episodes, policy.config.chunk_size)
    episode_ids = [str((ep.get("episode_id") if isinstance(ep, dict) else getattr(ep, "episode_id", "")) or f"train-{i}")
                   for i, ep in enumerate(episodes)]
    table = InstructionTable(policy, data.instructions)
    if val_episodes is not None:
        train_eps, val_eps = list(range(n_train)), list(range(n_train, len(episodes)))
    else:
        train_eps, val_eps = split_episodes(len(episodes), cfg.val_fraction, cfg.seed)
    is_train = torch.isin(data.episode_index, torch.tensor(train_eps))
    train_rows, val_rows = torch.nonzero(is_train).flatten(), torch.nonzero(~is_train).flatten()

    requires = {n: p.requires_grad for n, p in policy.named_parameters()}
    for p in policy.parameters():
        p.requires_grad_(False)
    policy.eval()
    hae_requires = {n: p.requires_grad for n, p in echo.hae.named_parameters()}
    if not cfg.train_hae:
        for p in echo.hae.parameters():
            p.requires_grad_(False)
    echo.hae.eval()

    z = _latents(policy, echo, data, table)
    stride = int(cfg.stride or policy.config.chunk_size)
    z_short = short_term_means(z, data.episode_index, data.step, stride, echo.config.short_term_len, c=echo.c)
    mem_z = valid = None
    if echo.config.attends_buffer:
        mem_z, valid = short_term_slots(z, data.episode_index, data.step, stride, echo.config.short_term_len,
                                        echo.config.k_ret, c=echo.c)
    elif echo.config.uses_retrieval:
        mem_z, valid = _retrieve_all(echo, z, data, episode_ids)

    params = echo.pathway_parameters() + (list(echo.hae.parameters()) if cfg.train_hae else [])
    proj = list(echo.injector.parameters()) + (list(echo.hae.parameters()) if cfg.train_hae else [])
    proj_ids = {id(p) for p in proj}
    modules = [p for p in params if id(p) not in proj_ids]
    module_lr = cfg.lr if cfg.module_lr is None else cfg.module_lr
    groups = [{"params": proj, "lr": cfg.lr}]
    if module_lr > 0:
        groups.append({"params": modules, "lr": module_lr})
    else:
        params = proj  # frozen at their initialisation: no gradient clipping share, no update
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    source = _BatchContext(echo, cfg.train_hae)
    adapter = TinyPi0Adapter().attach(policy, source)
    g = torch.Generator().manual_seed(cfg.seed)

    def context(r: torch.Tensor) -> None:
        source.set(z[r], z_short[r], None if mem_z is None else mem_z[r], None if valid is None else valid[r])

    def loss_of(r: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        tokens, mask = table(data.instr_index[r])
        return policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=gen)

    @torch.no_grad()
    def validate(with_echo: bool) -> float:
        if val_rows.numel() == 0:
            return float("nan")
        gen = torch.Generator().manual_seed(cfg.seed + 9973)
        total = 0.0
        for s in range(0, val_rows.numel(), 256):
            r = val_rows[s : s + 256]
            context(r)
            if with_echo:
                total += float(loss_of(r, gen).sum())
            else:
                tokens, mask = table(data.instr_index[r])
                total += float(_base_loss(policy, adapter, r, tokens, mask, data, gen).sum())
        return total / val_rows.numel()

    history: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [], "base_val_loss": None,
                               "train_episodes": len(train_eps), "val_episodes": len(val_eps), "samples": len(data),
                               "variant": echo.variant}
    try:
        history["base_val_loss"] = validate(with_echo=False)
        iterator = range(1, cfg.steps + 1)
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(iterator, desc="train-memory-pathway", unit="step")
            iterator = bar
        running = 0.0
        echo.train()
        echo.hae.train(cfg.train_hae)
        for step in iterator:
            r = train_rows[torch.randint(train_rows.numel(), (cfg.batch_size,), generator=g)]
            context(r)
            loss = loss_of(r, g).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if cfg.train_hae and hasattr(echo.hae, "clamp_parameters_"):
                echo.hae.clamp_parameters_()
            running += float(loss.detach())
            if step % cfg.eval_every == 0 or step == cfg.steps:
                n = cfg.eval_every if step % cfg.eval_every == 0 else step % cfg.eval_every
                echo.eval()
                history["step"].append(step)
                history["train_loss"].append(running / n)
                history["val_loss"].append(validate(with_echo=True))
                echo.train()
                running = 0.0
                if bar is not None:
                    bar.set_postfix(train=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}",
                                    base=f"{history['base_val_loss']:.4f}")
    finally:
        adapter.detach()
        echo.eval()
        for n, p in policy.named_parameters():
            p.requires_grad_(requires[n])
        for n, p in echo.hae.named_parameters():
            p.requires_grad_(hae_requires[n])
    return history


def _base_loss(policy: TinyPi0, adapter: TinyPi0Adapter, r: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor,
               data: ChunkDataset, gen: torch.Generator) -> torch.Tensor:
    """The frozen policy's loss without ECHO: the adapter's source answers zeros for this call."""
    real = adapter.source
    adapter.source = _Zero()
    try:
        return policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=gen)
    finally:
        adapter.source = real


class _Zero:
    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        return torch.zeros(suffix.shape[0], 1, suffix.shape[-1], dtype=suffix.dtype)
