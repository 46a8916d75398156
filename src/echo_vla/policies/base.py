"""The contract between a VLA backbone and ECHO (Sec. 3.4).

An adapter captures the policy's task-conditioned prefix hidden states ``h [B, L, D]`` with their padding
mask, and adds ECHO's residual ``proj(alpha_t (v_prior - h_last))`` (Eq. 9) to the action-expert suffix
embeddings. One memory lookup per action chunk: the residual is computed on the first suffix embedding of a
chunk and reused across that chunk's denoising steps.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol, runtime_checkable

import torch

from echo_vla.fusion.echo import pick_last


@runtime_checkable
class ResidualSource(Protocol):
    """What an adapter asks ECHO for (``echo_vla.fusion.EchoMemory`` implements it)."""

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        """Residual to add to ``suffix [B, T, D_expert]`` given prefix states ``h [B, L, D]``.

        ``h_mask [B, L]`` is True at valid (non-padded) prefix positions. The result broadcasts to
        ``suffix``'s shape.
        """
        ...


class BackboneAdapter(ABC):
    """Attach ECHO to a policy without changing its weights; ``detach`` restores it exactly."""

    def __init__(self) -> None:
        self.policy: Any | None = None
        self.source: ResidualSource | None = None
        self.last_hidden: torch.Tensor | None = None
        self.last_mask: torch.Tensor | None = None
        self._residual: torch.Tensor | None = None

    @property
    def attached(self) -> bool:
        return self.policy is not None

    def attach(self, policy: Any, source: ResidualSource) -> BackboneAdapter:
        if self.attached:
            raise RuntimeError("adapter is already attached; call detach() first")
        if not isinstance(source, ResidualSource):
            raise TypeError(f"source must implement ResidualSource.residual(h, h_mask, suffix), got {type(source)!r}")
        self._install(policy)
        self.policy, self.source = policy, source
        return self

    def detach(self) -> None:
        if not self.attached:
            return
        self._uninstall(self.policy)
        self.policy = self.source = None
        self.last_hidden = self.last_mask = None
        self._residual = None

    def capture(self, h: torch.Tensor, h_mask: torch.Tensor) -> None:
        """Record a fresh prefix pass; the next ``inject`` asks the source for a new residual.

        Subclasses call this from the policy's prefix hook. A new prefix means a new action chunk, so the
        cached residual is dropped here: one memory lookup per chunk, not per denoising step.
        """
        if h.dim() != 3 or h_mask.shape != h.shape[:2]:
            raise ValueError(f"expected h [B, L, D] and mask [B, L], got {tuple(h.shape)} and {tuple(h_mask.shape)}")
        self.last_hidden, self.last_mask = h, h_mask.bool()
        self._residual = None

    def use_residual(self, residual: torch.Tensor) -> None:
        """Inject exactly ``residual`` ``[B, 1, D]`` until the next captured prefix, instead of asking the
        source: for a caller that batches denoising steps of rows whose prefixes ran in different passes
        (each row keeps the residual its own lookup produced)."""
        self._residual = residual

    def inject(self, suffix: torch.Tensor) -> torch.Tensor:
        """``suffix + residual``, the residual computed once per captured prefix and reused after."""
        if self.source is None:
            return suffix
        if self.last_hidden is None or self.last_mask is None:
            raise RuntimeError("the suffix was embedded before any prefix pass was captured")
        if self._residual is None or self._residual.shape[0] != suffix.shape[0]:
            residual = self.source.residual(self.last_hidden, self.last_mask, suffix)
            if residual.dim() == 2:
                residual = residual.unsqueeze(1)
            self._residual = residual
        return suffix + self._residual.to(dtype=suffix.dtype, device=suffix.device)

    @abstractmethod
    def _install(self, policy: Any) -> None:
        """Install the capture and injection points on ``policy`` (instance attributes only)."""

    @abstractmethod
    def _uninstall(self, policy: Any) -> None:
        """Remove everything ``_install`` put on ``policy``."""

    @staticmethod
    def pick_last(h: torch.Tensor, h_mask: torch.Tensor) -> torch.Tensor:
        """``h_last [B, D]``: the hidden state at the last valid prefix position of each row (``fusion.pick_last``)."""
        return pick_last(h, h_mask)

    @staticmethod
    def language_pool(h: torch.Tensor, h_mask: torch.Tensor, lang_mask: torch.Tensor, tail: int = 0) -> torch.Tensor:
        """The instruction's parent node ``[B, D]``: the mean prefix state over its valid language tokens.

        The ``lang_mask.shape[1]`` language positions end the prefix, followed by ``tail`` more (one state token
        in pi0.5's and SmolVLA's order, none in pi0's). A position counts when both masks mark it valid.
        """
        n = lang_mask.shape[1]
        end = h.shape[1] - tail
        if end - n < 0:
            raise ValueError(f"a prefix of {h.shape[1]} positions cannot hold {n} language tokens and {tail} after")
        lang = torch.zeros_like(h_mask, dtype=torch.bool)
        lang[:, end - n: end] = lang_mask.to(h_mask.device).bool() & h_mask[:, end - n: end].bool()
        count = lang.sum(1, keepdim=True)
        if not bool(count.all()):
            raise RuntimeError("no valid language token in the prefix: cannot pool the instruction state")
        # masked sum over the whole prefix, not a mean of the selected rows: the built-in policy's memories were
        # encoded from this exact arithmetic (the two round differently in the last bit)
        return (h.float() * lang[..., None]).sum(1) / count

    def __enter__(self) -> BackboneAdapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.detach()
