"""What both pathway trainers share (Sec. 3.4): each sample's online context, the residual sources the
adapter reads during training and validation, and the optimisation loop."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from echo_vla.fusion.echo import EchoMemory, short_term_means, short_term_slots
from echo_vla.policies.base import BackboneAdapter

Context = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]


@torch.no_grad()
def sample_context(echo: EchoMemory, z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, stride: int,
                   episode_names: Sequence[str] | Mapping[int, str]) -> Context:
    """``(z, z_short, mem_z, mem_valid, mem_scores)`` for every sample: what the online loop would have had at that
    frame (Eq. 7). ``z [N, n+1]``: the samples' latent states; ``episode``/``step [N]``: their episode index
    and frame; ``z_short``: the short-term buffer over the frames looked up at (every ``stride``) before it
    in the same episode; ``mem_z [N, K, n+1]``/``mem_valid [N, K]``: the buffer's slots for the variants that
    attend it, the memories retrieved for ``z`` for the retrieval variants (each episode excluding itself by
    its name ``episode_names[e]``; with ``EchoConfig.query="episode_start"`` for the ``z`` of the episode's
    earliest sample, as online), None for the others; ``mem_scores [N, K]``: the retriever's scores of those
    memories (None without retrieval)."""
    cfg = echo.config
    z_short = short_term_means(z, episode, step, stride, cfg.short_term_len, c=echo.c)
    mem_z = mem_valid = mem_scores = None
    if cfg.attends_buffer:
        mem_z, mem_valid = short_term_slots(z, episode, step, stride, cfg.short_term_len, cfg.k_ret, c=echo.c)
    elif cfg.uses_retrieval:
        mem_z = torch.zeros(len(z), cfg.k_ret, z.shape[1])
        mem_valid = torch.zeros(len(z), cfg.k_ret, dtype=torch.bool)
        mem_scores = torch.zeros(len(z), cfg.k_ret)
        saved = echo.episode_id
        try:
            for e in torch.unique(episode).tolist():
                rows = torch.nonzero(episode == e).flatten()
                echo.episode_id = episode_names[e]  # exclude_same_episode filters on this
                if cfg.query == "episode_start":  # every sample asks with its episode's first frame: one search
                    first = rows[torch.argmin(step[rows])]
                    found = echo.retrieve(z[first : first + 1])
                else:
                    found = echo.retrieve(z[rows])
                # one row broadcasts over the episode
                mem_z[rows], mem_valid[rows], mem_scores[rows] = found.z, found.valid, found.scores
        finally:
            echo.episode_id = saved
    return z, z_short, mem_z, mem_valid, mem_scores


class SampleContext:
    """A ``ResidualSource`` that fuses the precomputed context (:func:`sample_context`) of the samples
    chosen by :meth:`select`. ``encode``: encode ``h_last`` with the HAE instead (the HAE is trained)."""

    def __init__(self, echo: EchoMemory, *, encode: bool = False, device: torch.device | None = None) -> None:
        self.echo, self.encode, self.device = echo, encode, device
        self.context: Context | None = None
        self.z = self.z_short = self.mem_z = self.mem_valid = self.mem_scores = None

    def select(self, rows: torch.Tensor) -> None:
        assert self.context is not None, "set .context first"

        def pick(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t[rows].to(self.device)

        self.z, self.z_short, self.mem_z, self.mem_valid, self.mem_scores = (pick(t) for t in self.context)

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        h_last = BackboneAdapter.pick_last(h, h_mask).detach().float()
        z = self.echo.hae.encode(h_last) if self.encode else self.z
        out = self.echo.fuse(h_last, z, self.z_short, self.mem_z, self.mem_valid, self.mem_scores)
        return out.residual.to(suffix.dtype)


class ZeroResidual:
    """A ``ResidualSource`` that adds nothing: the frozen policy without ECHO, for the base validation loss."""

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        return torch.zeros(suffix.shape[0], 1, suffix.shape[-1], dtype=suffix.dtype, device=suffix.device)


def optimise(echo: EchoMemory, batch_loss: Callable[[], torch.Tensor], opt: torch.optim.Optimizer,
             params: list[torch.nn.Parameter], validate: Callable[[], float], history: dict[str, Any], *,
             steps: int, eval_every: int, progress: str | None = None,
             after_step: Callable[[], None] | None = None) -> None:
    """``steps`` optimiser steps on ``batch_loss()`` (each call draws its batch), gradients clipped to norm 1.

    Every ``eval_every`` steps and at the last, appends to ``history``'s ``step``, ``train_loss`` (the mean
    since the last record) and ``val_loss`` (``validate()``, with ``echo`` in eval mode). ``progress``: show
    a tqdm bar with this description; ``after_step``: called after each update (e.g. the HAE's clamp).
    """
    iterator: Any = range(1, steps + 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = iterator = tqdm(iterator, desc=progress, unit="step")
    running = 0.0
    for step in iterator:
        loss = batch_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if after_step is not None:
            after_step()
        running += float(loss.detach())
        if step % eval_every == 0 or step == steps:
            n = eval_every if step % eval_every == 0 else step % eval_every
            echo.eval()
            history["step"].append(step)
            history["train_loss"].append(running / n)
            history["val_loss"].append(validate())
            echo.train()
            running = 0.0
            if bar is not None:
                bar.set_postfix(train=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}",
                                base=f"{history['base_val_loss']:.4f}")
