"""Parent-child pairs for HAE training (Sec. 3.1 "Parent-child Memory Construction").

Parent = the hidden state of the global instruction; child = the hidden state at a sub-goal transition.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


@dataclass
class HierarchyEpisode:
    """One episode's hidden states: the instruction (parent) and its sub-goal transitions (children).

    ``instruction_state [D]``; ``subgoals``: ``(state [D], sub-goal text)`` per transition, in order;
    ``extra_states [T, D]`` optional other frames, used only as plain reconstruction samples.
    """

    instruction_state: torch.Tensor
    subgoals: Sequence[tuple[torch.Tensor, str]]
    instruction: str = ""
    extra_states: torch.Tensor | None = None


def _as_episode(item, index: int) -> HierarchyEpisode:
    if isinstance(item, HierarchyEpisode):
        return item
    if isinstance(item, (tuple, list)) and len(item) in (2, 3):
        return HierarchyEpisode(item[0], item[1], extra_states=item[2] if len(item) == 3 else None)
    raise ValueError(
        f"episode {index} must be a HierarchyEpisode or (instruction_state, [(subgoal_state, text), ...][, extra_states]), "
        f"got {type(item).__name__}"
    )


def _check_state(t, dim: int | None, what: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.ndim != 1:
        desc = f"shape {tuple(t.shape)} {t.dtype}" if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"{what} must be a 1-d floating-point hidden state, got {desc}")
    if dim is not None and t.shape[0] != dim:
        raise ValueError(f"{what} has width {t.shape[0]}, expected {dim} like the first episode")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{what} contains NaN or Inf")
    return t.detach().float()


@dataclass
class PairDataset:
    """(h_parent, h_child) pairs from episodes, plus plain reconstruction samples.

    Built with :meth:`from_episodes`. ``parents[i]``/``children[i]`` is pair i; ``episode[i]`` its
    episode index, ``subgoal_text[i]`` / ``instruction[i]`` its texts; ``recon`` the episodes'
    ``extra_states`` stacked (``[M, D]``, possibly empty). Indexing yields ``(h_parent, h_child)``.
    """

    parents: torch.Tensor
    children: torch.Tensor
    episode: torch.Tensor
    subgoal_text: list[str] = field(default_factory=list)
    instruction: list[str] = field(default_factory=list)
    recon: torch.Tensor | None = None

    @classmethod
    def from_episodes(cls, episodes: Iterable) -> PairDataset:
        parents, children, ep_index, texts, instr, extras = [], [], [], [], [], []
        dim = None
        for e, item in enumerate(episodes):
            ep = _as_episode(item, e)
            hp = _check_state(ep.instruction_state, dim, f"episode {e} instruction_state")
            dim = hp.shape[0]
            for s, sub in enumerate(ep.subgoals):
                if not (isinstance(sub, (tuple, list)) and len(sub) == 2 and isinstance(sub[1], str)):
                    raise ValueError(f"episode {e} sub-goal {s} must be a (state, text) pair")
                children.append(_check_state(sub[0], dim, f"episode {e} sub-goal {s} state"))
                parents.append(hp)
                ep_index.append(e)
                texts.append(sub[1])
                instr.append(ep.instruction)
            if ep.extra_states is not None:
                x = ep.extra_states
                if (
                    not isinstance(x, torch.Tensor)
                    or x.ndim != 2
                    or x.shape[1] != dim
                    or not x.is_floating_point()
                ):
                    raise ValueError(f"episode {e} extra_states must be a floating-point [T, {dim}] tensor")
                if not bool(torch.isfinite(x).all()):
                    raise ValueError(f"episode {e} extra_states contains NaN or Inf")
                extras.append(x.detach().float())
        if not parents:
            raise ValueError("no parent-child pairs: the episodes have no sub-goal transitions")
        return cls(
            parents=torch.stack(parents),
            children=torch.stack(children),
            episode=torch.tensor(ep_index),
            subgoal_text=texts,
            instruction=instr,
            recon=torch.cat(extras) if extras else torch.zeros(0, dim),
        )

    def __len__(self) -> int:
        return self.parents.shape[0]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.parents[i], self.children[i]


def save_pairs(
    path: str | os.PathLike, parents: torch.Tensor, children: torch.Tensor, recon: torch.Tensor | None = None
) -> Path:
    """Write paired hidden states to a safetensors file with tensors ``parents``, ``children`` [, ``recon``]."""
    tensors = {
        "parents": parents.detach().float().contiguous(),
        "children": children.detach().float().contiguous(),
    }
    if recon is not None and recon.shape[0] > 0:
        tensors["recon"] = recon.detach().float().contiguous()
    _validate_pairs(tensors, str(path))
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, out)
    return out


def _validate_pairs(tensors: dict[str, torch.Tensor], source: str) -> None:
    for key in ("parents", "children"):
        if key not in tensors:
            raise ValueError(f"{source} has no {key!r} tensor (found: {sorted(tensors)})")
    p, c = tensors["parents"], tensors["children"]
    if p.ndim != 2 or p.shape != c.shape:
        raise ValueError(
            f"{source}: parents and children must both be [N, in_dim], got {tuple(p.shape)} and {tuple(c.shape)}"
        )
    r = tensors.get("recon")
    if r is not None and (r.ndim != 2 or r.shape[1] != p.shape[1]):
        raise ValueError(f"{source}: recon must be [M, {p.shape[1]}], got {tuple(r.shape)}")
    for key, t in tensors.items():
        if key in ("parents", "children", "recon"):
            if not t.is_floating_point():
                raise ValueError(f"{source}: {key} must be floating point, got {t.dtype}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{source}: {key} contains NaN or Inf")


def load_pairs(path: str | os.PathLike) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Read ``(parents, children, recon or None)`` from a safetensors file written by :func:`save_pairs`."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no pair file at {p}")
    try:
        tensors = load_file(str(p))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{p} is not a readable safetensors file: {exc}") from exc
    _validate_pairs(tensors, str(p))
    return (
        tensors["parents"].float(),
        tensors["children"].float(),
        tensors["recon"].float() if "recon" in tensors else None,
    )
