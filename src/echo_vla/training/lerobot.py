"""Training ECHO's memory pathway on a LeRobot pi0 / pi0.5 / SmolVLA policy, base frozen (Sec. 3.4).

The data is a ``LeRobotDataset`` (v3 format, read with LeRobot's own class, action chunks from the policy's
``action_delta_indices`` exactly as ``lerobot-train`` builds them); the loss is the policy's own
``forward`` (flow matching) with the residual injected through the adapter. As in
:func:`echo_vla.training.pathway.train_memory_pathway`, each sample's context is what the online loop would
have had: its latent state ``z = E(h_last)``, the short-term buffer ``z_short`` over the frames the policy
looked up at before it in the same episode (every ``stride`` frames), and the memories retrieved from the
bank for ``z``. Only the pathway's parameters (alignment, gate, proj, null slot) move; the policy and the
HAE are frozen (``attach_echo(freeze_backbone=True)``; flags restored on detach).

LeRobot is imported lazily (Python >= 3.12); this module imports without it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from echo_vla.fusion.echo import EchoMemory
from echo_vla.policies.base import BackboneAdapter
from echo_vla.training.common import SampleContext, ZeroResidual, optimise, sample_context


@dataclass
class LeRobotPathwayConfig:
    """Settings of :func:`train_lerobot_pathway`."""

    steps: int = 500
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    val_fraction: float = 0.2  # of episodes, held out (ignored when val_episodes is given)
    eval_every: int = 100
    stride: int = 5  # frames between lookups (the evaluation's --replan-every) for z_short
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1 or self.stride < 1:
            raise ValueError("steps, batch_size, eval_every and stride must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def open_lerobot_dataset(root: str | Path, policy_config: Any, repo_id: str | None = None) -> Any:
    """A local ``LeRobotDataset`` with the action chunks ``policy_config`` trains on (LeRobot's
    ``resolve_delta_timestamps``). ``repo_id`` defaults to ``local/<folder name>``."""
    from echo_vla.policies.lerobot import require_lerobot

    require_lerobot()
    try:
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    except ImportError as exc:
        raise ImportError(f"LeRobot's dataset support is missing ({exc}); install 'lerobot[dataset]==0.6.1'") from exc
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    repo = repo_id or f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo, root=root)
    missing = [k for k in (*policy_config.input_features, "action") if k not in meta.features]
    if missing:
        raise ValueError(f"{root} lacks the feature(s) {missing} the policy reads; it has {sorted(meta.features)}")
    return LeRobotDataset(repo, root=root, delta_timestamps=resolve_delta_timestamps(policy_config, meta))


def _collate(dataset: Any, rows: Sequence[int]) -> dict[str, Any]:
    from torch.utils.data import default_collate

    return default_collate([dataset[int(i)] for i in rows])


def _split(episodes: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold out ``val_fraction`` of the episodes (at least one when there are two or more)."""
    if len(episodes) < 2 or val_fraction == 0:
        return episodes, []
    g = torch.Generator().manual_seed(seed)
    order = [episodes[i] for i in torch.randperm(len(episodes), generator=g).tolist()]
    n_val = max(1, round(val_fraction * len(episodes)))
    return sorted(order[n_val:]), sorted(order[:n_val])


def train_lerobot_pathway(echo: EchoMemory, lerobot_policy: Any, dataset: Any,
                          config: LeRobotPathwayConfig | None = None,
                          val_episodes: Sequence[int] | None = None) -> dict[str, Any]:
    """Train ``echo``'s pathway on ``dataset`` with ``lerobot_policy`` (``.policy``, ``.preprocessor``)
    frozen; memories come from ``echo.memory`` for the retrieval variants (build the bank first).

    ``val_episodes``: dataset episode indices held out for validation (default: ``config.val_fraction`` of
    them at random). Returns ``{"step", "train_loss", "val_loss", "base_val_loss", "moved", ...}``:
    ``base_val_loss`` is the frozen policy without ECHO on the same held-out frames, noise and flow times
    as ``val_loss``; ``moved`` lists ECHO's parameters that changed (the pathway's, never the HAE's).
    """
    from echo_vla.policies.lerobot import adapter_for, policy_widths

    cfg = config or LeRobotPathwayConfig()
    if echo.variant == "vanilla":
        raise ValueError("the vanilla variant has no pathway to train")
    policy, preprocessor = lerobot_policy.policy, lerobot_policy.preprocessor
    width, expert_width = policy_widths(policy)
    if int(echo.hae.in_dim) != width or echo.expert_dim != expert_width:
        raise ValueError(f"ECHO is built for D={echo.hae.in_dim}, D_expert={echo.expert_dim}; the policy has "
                         f"D={width}, D_expert={expert_width}")
    device = next(policy.parameters()).device
    echo.to(device)
    hf = dataset.hf_dataset
    episode_of = torch.as_tensor(hf["episode_index"]).long()
    frame_of = torch.as_tensor(hf["frame_index"]).long()
    episodes = sorted(set(episode_of.tolist()))
    if val_episodes is not None:
        val_eps = sorted(int(e) for e in val_episodes)
        unknown = sorted(set(val_eps) - set(episodes))
        if unknown or not val_eps:
            raise ValueError(f"val_episodes {unknown or val_eps} are not episodes of the dataset ({episodes})")
        train_eps = [e for e in episodes if e not in set(val_eps)]
    else:
        train_eps, val_eps = _split(episodes, cfg.val_fraction, cfg.seed)
    if not train_eps:
        raise ValueError("no training episode left after the validation split")
    is_val = torch.isin(episode_of, torch.tensor(val_eps or [-1]))
    train_rows, val_rows = torch.nonzero(~is_val).flatten(), torch.nonzero(is_val).flatten()

    echo_params = {n: p.detach().clone() for n, p in echo.named_parameters()}  # small: the pathway and the HAE
    hae_flags = {n: p.requires_grad for n, p in echo.hae.named_parameters()}
    for p in echo.hae.parameters():
        p.requires_grad_(False)
    policy.eval()
    echo.hae.eval()
    source = SampleContext(echo, device=device)
    adapter = adapter_for(policy, freeze_backbone=True).attach(policy, source)
    history: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [], "base_val_loss": None,
                               "train_episodes": len(train_eps), "val_episodes": len(val_eps),
                               "samples": len(dataset), "variant": echo.variant}
    try:
        # every frame's latent state, from a prefix-only pass (the h the policy's own inference sees)
        zs = []
        with torch.no_grad():
            for s in range(0, len(dataset), 32):
                batch = preprocessor(_collate(dataset, range(s, min(s + 32, len(dataset)))))
                h, m = adapter.prefix_only(lambda b=batch: policy.predict_action_chunk(b))
                zs.append(echo.hae.encode(BackboneAdapter.pick_last(h, m).float()).cpu())
        z = torch.cat(zs)
        source.context = sample_context(echo, z, episode_of, frame_of, cfg.stride,
                                        {e: f"dataset-episode-{e}" for e in episodes})
        mem_valid = source.context[3]
        history["retrieved_per_sample"] = None if mem_valid is None else float(mem_valid.float().sum(1).mean())

        params = echo.pathway_parameters()
        opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        g = torch.Generator().manual_seed(cfg.seed)

        def loss_on(rows: torch.Tensor) -> torch.Tensor:
            source.select(rows)
            loss, _ = policy.forward(preprocessor(_collate(dataset, rows.tolist())))
            return loss

        @torch.no_grad()
        def validate(with_echo: bool) -> float:
            if val_rows.numel() == 0:
                return float("nan")
            adapter.source = source if with_echo else ZeroResidual()
            total = 0.0
            try:
                for i, s in enumerate(range(0, val_rows.numel(), 16)):
                    rows = val_rows[s: s + 16]
                    # LeRobot draws the flow noise and time from the global generator: the same draws for
                    # both arms of the comparison
                    torch.manual_seed(cfg.seed + 9973 + i)
                    total += float(loss_on(rows)) * rows.numel()
            finally:
                adapter.source = source
            return total / val_rows.numel()

        history["base_val_loss"] = validate(with_echo=False)
        echo.train()
        echo.hae.eval()
        torch.manual_seed(cfg.seed)

        def batch_loss() -> torch.Tensor:
            return loss_on(train_rows[torch.randint(train_rows.numel(), (cfg.batch_size,), generator=g)])

        optimise(echo, batch_loss, opt, params, lambda: validate(with_echo=True), history, steps=cfg.steps,
                 eval_every=cfg.eval_every, progress="train-pathway (lerobot)" if cfg.progress else None)
    finally:
        adapter.detach()
        echo.eval()
        for n, p in echo.hae.named_parameters():
            p.requires_grad_(hae_flags[n])
    history["moved"] = sorted(n for n, p in echo.named_parameters() if not torch.equal(p.detach(), echo_params[n]))
    return history
