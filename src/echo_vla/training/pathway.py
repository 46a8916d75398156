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

from echo_vla.fusion.echo import EchoMemory
from echo_vla.policies.tiny_pi0 import ChunkDataset, InstructionTable, TinyPi0, TinyPi0Adapter, split_episodes
from echo_vla.training.common import SampleContext, ZeroResidual, optimise, sample_context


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
    # the frozen policy's prefix hidden states computed once for every sample and read at each step, instead
    # of a prefix pass per step: the same numbers bit for bit (tests/test_echo_memory_training.py), ~25% of a
    # step saved; False runs the prefix encoder every step (the reference)
    cache_prefix: bool = True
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


@torch.no_grad()
def _latents(policy: TinyPi0, echo: EchoMemory, data: ChunkDataset, table: InstructionTable, batch: int = 512
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every sample's latent z, and its prefix hidden states and mask: the frozen policy's prefix is the same
    at every step, so training reads it from here instead of running the prefix encoder again (the rows of
    a batch come out bit for bit as a fresh pass gives them: tests/test_echo_memory_training.py)."""
    z, hs, ms = [], [], []
    for s in range(0, len(data), batch):
        r = torch.arange(s, min(s + batch, len(data)))
        tokens, mask = table(data.instr_index[r])
        h, hm = TinyPi0.embed_prefix(policy, data.states[r], tokens, mask)  # class method: no adapter hooks
        z.append(echo.encode_state(h, hm)[1])
        hs.append(h)
        ms.append(hm)
    return torch.cat(z), torch.cat(hs), torch.cat(ms)


class LatentCache:
    """What :func:`_latents` computed for one training set, kept for the next training on the same frozen
    policy, HAE and episodes (the points of an alpha_0 sweep and their short-term control): the prefix pass
    over every sample is then made once. It holds the policy, the HAE and the episodes it was computed from
    and answers only when all three are the same objects again; a training that fine-tunes the HAE
    (``train_hae``) neither reads nor fills it. The caller must not change their weights in between."""

    def __init__(self) -> None:
        self._owners: tuple[Any, ...] = ()
        self._value: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def lookup(self, policy: TinyPi0, hae: Any, episodes: list[Any], compute: Any
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        same = (self._value is not None and len(self._owners) == 2 + len(episodes)
                and all(a is b for a, b in zip(self._owners, (policy, hae, *episodes), strict=True)))
        if not same:
            self._value = compute()
            self._owners = (policy, hae, *episodes)
        assert self._value is not None
        return self._value


def train_memory_pathway(
    echo: EchoMemory, policy: TinyPi0, episodes: list[Any], config: PathwayTrainConfig | None = None,
    val_episodes: list[Any] | None = None, latent_cache: LatentCache | None = None,
) -> dict[str, Any]:
    """Train ECHO's pathway on ``episodes`` (BC targets) with ``policy`` frozen; memories come from
    ``echo.memory`` (build the bank first).

    ``val_episodes``: the validation set (e.g. configurations disjoint from every episode the policy and the
    pathway trained on); None holds out ``config.val_fraction`` of ``episodes``.
    Returns ``{"step", "train_loss", "val_loss", "base_val_loss", ...}``: ``base_val_loss`` is the frozen
    policy without ECHO on the same held-out samples, noise and flow times as ``val_loss``.
    ``latent_cache``: a :class:`LatentCache` shared by trainings on the same policy, HAE and episodes.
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

    if latent_cache is not None and not cfg.train_hae:
        z, prefix_h, prefix_mask = latent_cache.lookup(policy, echo.hae, episodes,
                                                       lambda: _latents(policy, echo, data, table))
    else:
        z, prefix_h, prefix_mask = _latents(policy, echo, data, table)
    stride = int(cfg.stride or policy.config.chunk_size)
    context = sample_context(echo, z, data.episode_index, data.step, stride, episode_ids)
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
    source = SampleContext(echo, encode=cfg.train_hae)
    source.context = context
    adapter = TinyPi0Adapter().attach(policy, source)
    g = torch.Generator().manual_seed(cfg.seed)

    def loss_of(r: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        tokens, mask = table(data.instr_index[r])
        prefix = None
        if cfg.cache_prefix:
            prefix = (prefix_h[r], prefix_mask[r])
            adapter.capture(*prefix)  # what the prefix hook records
        return policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=gen,
                                   prefix=prefix)

    @torch.no_grad()
    def validate(with_echo: bool) -> float:
        if val_rows.numel() == 0:
            return float("nan")
        gen = torch.Generator().manual_seed(cfg.seed + 9973)
        total = 0.0
        for s in range(0, val_rows.numel(), 256):
            r = val_rows[s : s + 256]
            source.select(r)
            if with_echo:
                total += float(loss_of(r, gen).sum())
            else:
                total += float(_base_loss(adapter, r, loss_of, gen).sum())
        return total / val_rows.numel()

    history: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [], "base_val_loss": None,
                               "train_episodes": len(train_eps), "val_episodes": len(val_eps), "samples": len(data),
                               "variant": echo.variant}
    try:
        history["base_val_loss"] = validate(with_echo=False)
        echo.train()
        echo.hae.train(cfg.train_hae)

        def batch_loss() -> torch.Tensor:
            r = train_rows[torch.randint(train_rows.numel(), (cfg.batch_size,), generator=g)]
            source.select(r)
            return loss_of(r, g).mean()

        clamp = getattr(echo.hae, "clamp_parameters_", None) if cfg.train_hae else None
        optimise(echo, batch_loss, opt, params, lambda: validate(with_echo=True), history, steps=cfg.steps,
                 eval_every=cfg.eval_every, progress="train-memory-pathway" if cfg.progress else None,
                 after_step=clamp)
    finally:
        adapter.detach()
        echo.eval()
        for n, p in policy.named_parameters():
            p.requires_grad_(requires[n])
        for n, p in echo.hae.named_parameters():
            p.requires_grad_(hae_requires[n])
    return history


def _base_loss(adapter: TinyPi0Adapter, r: torch.Tensor, loss_of: Any, gen: torch.Generator) -> torch.Tensor:
    """The frozen policy's loss without ECHO: the adapter's source answers zeros for this call."""
    real = adapter.source
    adapter.source = ZeroResidual()
    try:
        return loss_of(r, gen)
    finally:
        adapter.source = real
