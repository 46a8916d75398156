"""Every ECHO variant on a LeRobot pi0 / pi0.5 / SmolVLA policy, through the batched evaluation loop.

* :class:`LeRobotBatchPolicy` is a :class:`~echo_vla.eval.rollouts.BatchPolicy` over a LeRobot checkpoint:
  :func:`~echo_vla.eval.rollouts.run_batch` hands it the env observations (cameras, state, instruction), it
  runs the checkpoint's own pre/post-processors and ``predict_action_chunk`` on the whole batch with one
  seeded noise stream per row (a row's actions do not depend on its batch mates), and, with ECHO attached,
  one memory lookup per chunk. ``hidden`` returns ``h_last`` from a prefix-only pass (no denoising, no
  lookup) for memory collection.
* :func:`load_lerobot_stack` opens what a variant needs (HAE, bank, trained pathway) and checks every
  width against the policy, with a clear error for a flag that does not apply.
* :func:`collect_memory` rolls the policy out, captures ``h`` at the judge's sub-goal transitions, keeps the
  judged (verified, successful) episodes and commits their transitions to a new bank.

LeRobot is imported lazily (it needs Python >= 3.12); importing this module does not need it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.policies.base import BackboneAdapter
from echo_vla.policies.lerobot import CpuBridge  # moved there (serve uses it too); still importable from here

from .rollouts import row_traces


class NullResidual:
    """A ``ResidualSource`` that adds nothing: the vanilla variant keeps an adapter only to read ``h``."""

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        return torch.zeros(suffix.shape[0], 1, suffix.shape[-1], dtype=suffix.dtype, device=suffix.device)


def language_tail(policy_type: str) -> int:
    """Prefix positions after the language tokens of a LeRobot policy: pi0 / pi0.5 end with the language,
    SmolVLA puts one state token after it (``lerobot.policies.*.embed_prefix``, LeRobot 0.6.1)."""
    return 1 if policy_type == "smolvla" else 0


class LeRobotBatchPolicy:
    """A LeRobot policy (optionally with an ``EchoMemory``) for :func:`~echo_vla.eval.rollouts.run_batch`.

    ``lerobot_policy`` is anything with ``.policy``, ``.preprocessor``, ``.postprocessor`` (a
    :class:`~echo_vla.policies.lerobot.LeRobotPolicy` or a tiny one). ``cameras`` maps checkpoint camera
    keys to env cameras where the name rules do not (:func:`~echo_vla.policies.lerobot.match_cameras`).
    The adapter stays attached until :meth:`close`.
    """

    observes = True  # run_batch passes observation dicts, not state arrays

    def __init__(self, lerobot_policy: Any, echo: Any | None = None, seed: int = 0,
                 cameras: Mapping[str, str] | None = None, record_traces: bool = False) -> None:
        from echo_vla.policies.lerobot import adapter_for, match_cameras

        self.lp = lerobot_policy
        self.policy = lerobot_policy.policy
        self.config = self.policy.config
        self.policy_type = str(self.config.type)
        self.echo = echo
        self.cameras = match_cameras(list(self.config.image_features), cameras)  # fail before any rollout
        self.explicit_cameras = dict(cameras or {})
        self.chunk_size = int(self.config.chunk_size)
        self.record_traces = record_traces
        self.traces: list[dict[str, Any]] = []
        self.generator = torch.Generator().manual_seed(int(seed))
        self.row_generators: list[torch.Generator] | None = None
        self.policy.eval()
        source: Any = NullResidual() if echo is None else echo
        if echo is not None and self.device.type != "cpu":
            source = CpuBridge(echo)
        self.adapter = adapter_for(self.policy).attach(self.policy, source)
        self.instruction = ""
        self.lookups = 0
        self._instruction_hidden: np.ndarray | None = None
        # (the observation dicts, h_last) of the last pass; holding the dicts keeps their ids from being reused
        self._last: tuple[list[dict[str, Any]], np.ndarray] | None = None

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    def reset(self, instruction: str, batch: int, source: str = "", row_seeds: Sequence[int] | None = None) -> None:
        """Start ``batch`` episodes of one task; ``row_seeds`` gives each row its own noise stream."""
        self.instruction = instruction
        self.policy.reset()
        self.row_generators = None
        if row_seeds is not None:
            if len(row_seeds) != batch:
                raise ValueError(f"{len(row_seeds)} row seeds for a batch of {batch}")
            self.row_generators = [torch.Generator().manual_seed(int(s)) for s in row_seeds]
        self._instruction_hidden = None
        self._last = None
        if self.echo is not None:
            self.echo.reset(instruction, source=source)

    # ------------------------------------------------------------------------------------------ inputs
    def model_batch(self, observations: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """The env observations as one preprocessed LeRobot batch (stacked, then the checkpoint's processor)."""
        from echo_vla.policies.lerobot import env_observation_to_lerobot, stack_observations

        rows = [env_observation_to_lerobot(o, self.instruction, self.config, self.explicit_cameras)
                for o in observations]
        return self.lp.preprocessor(stack_observations(rows))

    def _noise(self, batch: int) -> torch.Tensor:
        shape = (self.chunk_size, int(self.config.max_action_dim))
        if self.row_generators is not None:
            if len(self.row_generators) != batch:
                raise ValueError(f"{batch} observations for {len(self.row_generators)} seeded rows")
            noise = torch.stack([torch.randn(shape, generator=g) for g in self.row_generators])
        else:
            noise = torch.randn(batch, *shape, generator=self.generator)
        return noise.to(self.device)

    # ------------------------------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, observations: Sequence[dict[str, Any]]) -> np.ndarray:
        """One chunk ``[B, chunk, action_dim]`` in the robot's units for the observations of a batch."""
        batch = self.model_batch(observations)
        noise = self._noise(len(observations))
        chunk = self.policy.predict_action_chunk(batch, noise=noise)
        self.lookups += 1
        h, mask = self.adapter.last_hidden, self.adapter.last_mask
        if h is not None and mask is not None:
            self._last = (list(observations), BackboneAdapter.pick_last(h, mask).cpu().numpy())
            if self._instruction_hidden is None:
                self._instruction_hidden = self._language_pool(h, mask, batch)
        actions = self.lp.postprocessor(chunk)
        return actions.detach().float().cpu().numpy()

    def on_chunk(self, step: int, active: np.ndarray) -> None:
        """Keep the retrieval trace of the rows still running (as ``TinyPi0BatchPolicy`` does)."""
        if not self.record_traces or self.echo is None or self.echo.last_trace is None:
            return
        self.traces += row_traces(self.echo.last_trace, step, active)

    @torch.no_grad()
    def hidden(self, observations: Sequence[dict[str, Any]]) -> np.ndarray:
        """``h_last [B, D]`` of the observations: reused from the chunk just planned on them, else one
        prefix-only pass (no denoising, no memory lookup)."""
        last = self._last
        if last is not None and len(last[0]) == len(observations) and all(
                a is b for a, b in zip(last[0], observations, strict=True)):
            return last[1]
        batch = self.model_batch(observations)
        n = len(observations)
        h, mask = self.adapter.prefix_only(lambda: self.policy.predict_action_chunk(batch, noise=self._zeros(n)))
        if self._instruction_hidden is None:
            self._instruction_hidden = self._language_pool(h, mask, batch)
        out = BackboneAdapter.pick_last(h, mask).cpu().numpy()
        self._last = (list(observations), out)
        return out

    def _zeros(self, batch: int) -> torch.Tensor:
        # the prefix-only pass stops before the noise is used; zeros keep the rows' noise streams untouched
        return torch.zeros(batch, self.chunk_size, int(self.config.max_action_dim), device=self.device)

    def _language_pool(self, h: torch.Tensor, mask: torch.Tensor, batch: dict[str, Any]) -> np.ndarray:
        """The first row's instruction state (the episode's parent node; every row has the same instruction)."""
        lang_mask = batch["observation.language.attention_mask"][:1]
        pooled = BackboneAdapter.language_pool(h[:1], mask[:1], lang_mask, language_tail(self.policy_type))
        return pooled[0].cpu().numpy()

    def instruction_hidden(self) -> np.ndarray:
        """The instruction's hidden state, pooled at the episode's first observation."""
        if self._instruction_hidden is None:
            raise RuntimeError("instruction_hidden is known after the first act or hidden call of an episode")
        return self._instruction_hidden

    def close(self) -> None:
        if self.adapter is not None:
            self.adapter.detach()
            self.adapter = None


# ------------------------------------------------------------------------------------------- stacks
@dataclass
class LeRobotStack:
    """A LeRobot policy, optionally with an ``EchoMemory`` over an open ``MemoryBank`` (close it after use)."""

    lerobot_policy: Any
    variant: str = "vanilla"
    echo: Any | None = None
    bank: Any | None = None
    cameras: dict[str, str] = field(default_factory=dict)

    def batch_policy(self, seed: int, record_traces: bool = False) -> LeRobotBatchPolicy:
        return LeRobotBatchPolicy(self.lerobot_policy, self.echo, seed=seed, cameras=self.cameras,
                                  record_traces=record_traces)

    def close(self) -> None:
        if self.bank is not None:
            self.bank.close()
            self.bank = None


def check_variant_inputs(variant: str, *, hae: Any = None, memory: Any = None, pathway: Any = None,
                         alpha_0: float | None = None) -> None:
    """Raise ValueError for a missing input a variant needs or an input that does not apply to it."""
    from echo_vla.fusion import VARIANTS, EchoConfig

    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    given = {"--hae": hae, "--memory": memory, "--pathway": pathway, "--alpha-0": alpha_0}
    if variant == "vanilla":
        extra = [k for k, v in given.items() if v is not None]
        if extra:
            raise ValueError(f"{', '.join(extra)} do(es) not apply to the vanilla variant (no ECHO): drop them "
                             "or choose another --variant")
        return
    needs = ["--hae", "--pathway"] + (["--memory"] if EchoConfig(variant=variant).uses_retrieval else [])
    missing = [k for k in needs if given[k] is None]
    if missing:
        raise ValueError(f"variant {variant!r} needs {', '.join(missing)}")
    if memory is not None and "--memory" not in needs:
        raise ValueError(f"--memory does not apply to variant {variant!r} (it has no long-term memory)")


def load_lerobot_stack(policy: str | Any, *, variant: str = "vanilla", hae: str | Path | None = None,
                       memory: str | Path | Any | None = None, pathway: str | Path | None = None,
                       alpha_0: float | None = None, cameras: Mapping[str, str] | None = None,
                       device: str | None = None) -> LeRobotStack:
    """Open a LeRobot checkpoint (``lerobot:<repo-or-path>``, or an already loaded policy) with what
    ``variant`` needs: the HAE, the memory bank (retrieval variants) and the trained pathway.

    ``memory`` is a bank folder (opened here, closed by :meth:`LeRobotStack.close`) or an open
    ``MemoryBank`` (a bank admits one opener: variants evaluated together share it; the caller closes it).
    Raises ValueError for a missing or inapplicable input, an HAE whose ``in_dim`` is not the policy's
    width D, or a pathway trained for another ``D_expert``.
    """
    from echo_vla.policies.lerobot import load_lerobot_policy, match_cameras, policy_widths

    check_variant_inputs(variant, hae=hae, memory=memory, pathway=pathway, alpha_0=alpha_0)
    lp = load_lerobot_policy(policy, device=device) if isinstance(policy, str) else policy
    match_cameras(list(lp.policy.config.image_features), cameras)
    if variant == "vanilla":
        return LeRobotStack(lp, variant, cameras=dict(cameras or {}))
    from echo_vla.fusion import EchoMemory
    from echo_vla.hae import load_hae

    width, expert_width = policy_widths(lp.policy)
    h = load_hae(hae)
    if int(h.in_dim) != width:
        raise ValueError(f"the HAE at {hae} encodes D={h.in_dim}, the policy's prefix width is D={width}")
    from echo_vla.memory.store import MemoryBank

    bank = own = None
    if isinstance(memory, MemoryBank):
        bank = memory
    elif memory is not None:
        bank = own = MemoryBank.open(memory)
    try:
        echo = EchoMemory.load(pathway, h, memory=bank, variant=variant, consolidate_on_end=False)
        if echo.expert_dim != expert_width:
            raise ValueError(f"the pathway at {pathway} injects D_expert={echo.expert_dim}, the policy's "
                             f"action expert is D_expert={expert_width}")
        if alpha_0 is not None:
            echo.injector.alpha_0 = float(alpha_0)
        echo.cpu()  # ECHO runs on the CPU next to its bank (LeRobotBatchPolicy bridges a GPU policy to it)
    except Exception:
        if own is not None:
            own.close()
        raise
    return LeRobotStack(lp, variant, echo, own, dict(cameras or {}))


# --------------------------------------------------------------------------------- memory collection
@dataclass
class CollectConfig:
    """Settings of :func:`collect_memory`."""

    tasks: Sequence[str]
    episodes: int = 10  # per task
    init_offset: int = 0  # LIBERO: episode i starts from init state init_offset + i
    max_steps: int | None = None
    replan_every: int = 5
    judge: str = "oracle"
    seed: int = 0
    consolidate: bool = True  # the echo bank; False builds the insertion-only "cone tree" bank
    env_kwargs: dict[str, Any] = field(default_factory=lambda: {"render": True})

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("collect_memory needs at least one task")
        if self.episodes < 1 or self.replan_every < 1:
            raise ValueError("episodes and replan_every must be >= 1")


@dataclass
class CollectReport:
    episodes: int
    successes: int
    verified: int
    entries: int
    bank: str | None
    episode_dir: str | None


def record_rollouts(policy: LeRobotBatchPolicy, config: CollectConfig, *,
                    envs: Mapping[str, Sequence[Any]] | None = None) -> list[Any]:
    """Roll ``policy`` out on ``config.tasks`` recording ``h`` at every step, the judge's sub-goal events and
    its verdict (``Episode.verified``). ``envs`` maps a task to already-built environments (one per
    episode; tests pass scripted ones)."""
    from .protocols import noise_seed
    from .rollouts import run_batch

    episodes = []
    for task in config.tasks:
        seeds = list(range(config.init_offset, config.init_offset + config.episodes))
        libero = task.startswith("libero:")
        res = run_batch(task, seeds, policy, replan_every=config.replan_every, max_steps=config.max_steps,
                        record=True, judge=config.judge, policy_name=f"lerobot:{policy.policy_type}",
                        envs=None if envs is None else envs[task], env_kwargs=config.env_kwargs,
                        row_seeds=[noise_seed(config.seed, i) for i in range(len(seeds))],
                        init_states=seeds if libero else None)
        for i, ep in enumerate(res.episodes):
            ep.episode_id = f"{task.replace(':', '_')}-{config.seed}-{seeds[i]}"
        episodes += res.episodes
    return episodes


def hae_pairs(episodes: Sequence[Any], recon_stride: int = 5) -> dict[str, torch.Tensor]:
    """``{"parents", "children", "recon"}`` for ``echo-vla train-hae --data``: per usable episode, the
    instruction state as parent of each sub-goal transition state, and every ``recon_stride``-th state."""
    from .pipeline import usable

    good = usable(episodes)
    if not good:
        raise ValueError("no verified successful episode with sub-goal transitions: no HAE pairs")
    parents, children, recon = [], [], []
    for ep in good:
        for ev in ep.events:
            parents.append(ep.instruction_hidden)
            children.append(ep.hidden[ev.step])
        recon.append(ep.hidden[::recon_stride])
    return {"parents": torch.from_numpy(np.stack(parents)).float(),
            "children": torch.from_numpy(np.stack(children)).float(),
            "recon": torch.from_numpy(np.concatenate(recon)).float()}


def bank_from_episodes(episodes: Sequence[Any], hae: Any, bank_path: str | Path, horizon: int, *,
                       consolidate: bool = True) -> int:
    """Commit the sub-goal transitions of the verified successful episodes to a new bank (encoded by
    ``hae``); returns the number of entries. Raises ValueError when no episode is usable."""
    from .pipeline import build_bank, memory_entries, usable

    good = usable(episodes)
    if not good:
        raise ValueError(f"none of the {len(episodes)} episodes succeeded and passed the judge's check: no memory "
                         "to commit (more episodes, another judge, or a better policy)")
    entries = memory_entries(hae, good, horizon)
    build_bank(bank_path, entries, consolidate=consolidate).close()
    return len(entries)


def collect_memory(policy: LeRobotBatchPolicy, hae: Any, bank_path: str | Path, config: CollectConfig, *,
                   episode_dir: str | Path | None = None, envs: Mapping[str, Sequence[Any]] | None = None,
                   log: Any = print) -> CollectReport:
    """:func:`record_rollouts`, then :func:`bank_from_episodes` at ``bank_path`` (each entry's action chunk
    is the policy's own). ``episode_dir`` also stores every episode (hidden states included)."""
    from echo_vla.envs import EpisodeWriter

    episodes = record_rollouts(policy, config, envs=envs)
    if episode_dir is not None:
        writer = EpisodeWriter(episode_dir)
        for ep in episodes:
            writer.write(ep)
    report = CollectReport(len(episodes), sum(e.success for e in episodes), sum(bool(e.verified) for e in episodes),
                           0, None, None if episode_dir is None else str(episode_dir))
    if log is not None:
        log(f"collected {report.episodes} episodes: {report.successes} successful, {report.verified} verified")
    report.entries = bank_from_episodes(episodes, hae, bank_path, policy.chunk_size, consolidate=config.consolidate)
    report.bank = str(bank_path)
    return report
