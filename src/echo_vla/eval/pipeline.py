"""From verified episodes to ECHO's inputs: HAE parent-child pairs and long-term memory entries (Sec. 3.1, 3.2).

Parents are the instruction hidden states of episodes, children the hidden states at their sub-goal
transition frames; a memory entry is ``M_i = (z_i, g_i, s_i, a_i)`` with ``z_i = E(h_t)`` at a transition
frame ``t``, the instruction ``g_i``, the sub-goal ``s_i`` and the action chunk ``a_i = a_{t : t+H}``.
Only episodes that passed the judge's consistency check (``episode.verified``) and succeeded are used.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.envs import Episode

from .results import write_json


def usable(episodes: Iterable[Episode]) -> list[Episode]:
    """Episodes that may build memory: successful, verified, with hidden states and at least one event."""
    out = []
    for ep in episodes:
        if ep.success and ep.verified is True and ep.hidden is not None and ep.instruction_hidden is not None and ep.events:
            out.append(ep)
    return out


def subgoal_text(ep: Episode, event: Any) -> str:
    """A readable sub-goal description: the judge's description, else ``"<instruction>: <name>"``."""
    if getattr(event, "description", ""):
        return str(event.description)
    return f"{ep.instruction}: {str(event.name).replace('_', ' ')}"


PARENTS = ("instruction", "first_frame")


def hae_episodes(episodes: Sequence[Episode], recon_stride: int = 5, parent: str = "instruction",
                 state_children: bool = False) -> list[Any]:
    """``HierarchyEpisode`` inputs for ``hae.PairDataset``: parent, (child, text) per event, extra states.

    ``parent="instruction"``: the instruction's hidden state (docs/architecture.md), one parent per
    task. ``parent="first_frame"``: the hidden state of the episode's first observation, i.e. the instruction
    as given in this scene, one parent per configuration; the graph and entailment terms (Eq. 2-3) then pull
    an episode's sub-goal states toward the scene they started from, which is what lets a query from that
    scene find them (docs/eval.md, "Memory that matters").
    ``state_children=True`` also makes every ``recon_stride``-th state of the episode a child of its parent:
    online lookups query from every step, not only from transitions, so the hierarchy terms must cover them.
    """
    from echo_vla.hae import HierarchyEpisode

    if parent not in PARENTS:
        raise ValueError(f"parent must be one of {', '.join(PARENTS)}, got {parent!r}")
    out = []
    for ep in episodes:
        hid = torch.from_numpy(ep.hidden)
        subs = [(hid[ev.step], subgoal_text(ep, ev)) for ev in sorted(ep.events, key=lambda e: e.step)]
        if state_children:
            subs += [(hid[t], f"{ep.instruction}: state {t}") for t in range(0, hid.shape[0], recon_stride)]
        root = hid[0] if parent == "first_frame" else torch.from_numpy(ep.instruction_hidden)
        out.append(HierarchyEpisode(root, subs, instruction=ep.instruction, extra_states=hid[::recon_stride]))
    return out


def fit_hae(pairs: Any, input_dim: int, config: Any, model_dir: Path, history: Path, *, latent_dim: int,
            hidden_dim: int) -> dict[str, float]:
    """Train a new HAE on ``pairs`` (a ``hae.PairDataset``) with ``config`` (``hae.HAEConfig``), save it at
    ``model_dir`` and its training history at ``history``; returns its hierarchy metrics on the pairs."""
    from echo_vla.hae import HyperbolicAutoencoder, hierarchy_metrics, save_hae, train_hae

    model = HyperbolicAutoencoder(input_dim, latent_dim=latent_dim, hidden_dim=hidden_dim)
    hist = train_hae(model, pairs.parents, pairs.children, config, recon=pairs.recon)
    save_hae(model, model_dir)
    write_json(history, hist.to_dict())
    metrics = hierarchy_metrics(model, pairs.parents, pairs.children)
    return {k: float(v) for k, v in metrics.items()}


def action_chunk(ep: Episode, t: int, horizon: int) -> np.ndarray:
    """``a_{t : t+H}``, padded with the episode's last action when it ends sooner."""
    a = ep.action[t: t + horizon]
    if a.shape[0] < horizon:
        a = np.concatenate([a, np.repeat(ep.action[-1:], horizon - a.shape[0], axis=0)])
    return a.astype(np.float32)


@torch.no_grad()
def memory_entries(hae: Any, episodes: Sequence[Episode], horizon: int, *, start: bool = False) -> list[Any]:
    """One ``MemoryEntry`` per sub-goal transition of each usable episode, encoded by ``hae``.

    ``start``: also one ``"start"`` entry per episode, its first frame (the scene as the task was given, step
    0): what ``EchoConfig.query="episode_start"`` compares a new episode's first frame with.
    """
    from echo_vla.memory import MemoryEntry

    hae.eval()
    out = []
    for ep in episodes:
        events = sorted(ep.events, key=lambda e: e.step)
        if not events:
            continue
        steps = ([0] if start else []) + [int(ev.step) for ev in events]
        texts = ([f"{ep.instruction}: start"] if start else []) + [subgoal_text(ep, ev) for ev in events]
        z = hae.encode(torch.from_numpy(np.stack([ep.hidden[t] for t in steps]))).float()
        for t, text, zi in zip(steps, texts, z, strict=True):
            out.append(MemoryEntry(
                z=zi, instruction=ep.instruction, subgoal=text,
                actions=torch.from_numpy(action_chunk(ep, t, horizon)), episode_id=ep.episode_id or "",
                step=t, source=ep.task,
            ))
    return out


def insertion_only(config: Any = None) -> Any:
    """The tree settings of the "cone tree" ablation (Table 3), which has no consolidation.

    Entries still descend top-down and open new branches by Eq. 4, and a leaf over capacity is still
    bisected, but there are no violation-ratio splits (``tau_split = 1``: Eq. 5 never fires), no
    de-duplication (``dedup_dist = 0``) and no merging of small sibling leaves (``min_split_size = 2``).
    """
    from dataclasses import replace

    from echo_vla.memory import ConeTreeConfig

    return replace(config or ConeTreeConfig(), tau_split=1.0, dedup_dist=0.0, min_split_size=2)


def build_bank(path: Any, entries: Sequence[Any], *, consolidate: bool, config: Any = None) -> Any:
    """Write ``entries`` into a new ``MemoryBank`` at ``path``, one episode at a time, as a robot would.

    ``consolidate=True`` (full ECHO): every episode goes through the online path (pool -> commit), then one
    idle-time consolidation drains the pool into the tree (splits, merges, de-duplication, labels).
    ``consolidate=False`` (the "cone tree" ablation): each episode is inserted straight into the tree with
    :func:`insertion_only` settings.
    """
    from echo_vla.memory import EntryTable
    from echo_vla.memory.store import MemoryBank

    if not entries:
        raise ValueError("no memory entries to build a bank from (no verified successful episodes?)")
    dim = int(entries[0].z.shape[0])
    bank = MemoryBank.create(path, dim, config=config if consolidate else insertion_only(config))
    by_episode: dict[str, list[Any]] = {}
    for e in entries:
        by_episode.setdefault(e.episode_id, []).append(e)
    for eid, group in by_episode.items():
        if consolidate:
            bank.append_many(group)
            bank.commit(eid)
        else:
            bank.add_to_tree(EntryTable.from_entries(group))
    if consolidate:
        bank.consolidate()
    return bank
