"""Evaluation protocols (Table 1, Fig. 3, Table 3): which episodes, which seeds, how results pool.

* **Standard**: every task of a suite, ``episodes`` trials per task and evaluation seed; LIBERO trial ``i``
  uses init state ``init_offset + i`` (offset 0 and 50 trials per task by default, as the official protocol;
  the demo holds out init states 35-49 with ``init_offset=35``), Meta-World trial ``i`` uses goal
  variant ``heldout_offset + i`` so that evaluated goals are disjoint from those memories were built from.
  Success is reported per task and as mean +- std over seeds.
* **Ablation**: the six variants of Table 3 on the same tasks, trials, memory bank and fusion settings.
* **Cross-suite**: memory built only from source tasks, evaluated on unseen target tasks.

Evaluated episodes never enter the memory before they are tested: banks are built in earlier stages and
used read-only during evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from .results import EpisodeOutcome, VariantResult, aggregate
from .rollouts import run_batch

# Meta-World goal variants: 0..24 expert demos, 25..34 memory rollouts, 35..49 evaluation (disjoint).
MW_DEMO_VARIANTS = range(0, 25)
MW_MEMORY_VARIANTS = range(25, 35)
MW_EVAL_VARIANTS = range(35, 50)
MW_NUM_VARIANTS = 50


@dataclass
class ProtocolConfig:
    """Which episodes an evaluation runs (see the module docstring)."""

    tasks: Sequence[str]
    seeds: Sequence[int] = (0, 1, 2)
    episodes: int = 10  # per task and seed
    max_steps: int | None = None  # None: the environment's official limit
    replan_every: int = 5
    batch: int = 32  # trials of one task stepped together (environments are shared by the variants)
    heldout_offset: int = MW_EVAL_VARIANTS.start
    init_offset: int = 0  # LIBERO: trial i uses init state init_offset + i
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # for make_env (e.g. LIBERO object_state)
    # simulators on workers, the policy batched here (echo_vla.eval.distributed); results do not depend on it
    workers: int = 1
    backend: str = "auto"  # auto | ray | process | local
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("the protocol needs at least one task")
        if self.episodes < 1 or self.batch < 1 or self.replan_every < 1:
            raise ValueError("episodes, batch and replan_every must be >= 1")
        if not self.seeds:
            raise ValueError("the protocol needs at least one seed")
        if self.init_offset < 0:
            raise ValueError(f"init_offset must be >= 0, got {self.init_offset}")
        self.distribution()  # validates workers / backend / ray_address

    def distribution(self) -> Any:
        """The :class:`~echo_vla.eval.distributed.DistributedConfig` of this protocol."""
        from .distributed import DistributedConfig

        return DistributedConfig(workers=self.workers, backend=self.backend, address=self.ray_address)

    def env_seeds(self, task: str, seed: int) -> list[int]:
        """Environment seeds of the trials of ``task`` under evaluation seed ``seed``.

        Meta-World: ``variant = env_seed % 50`` walks the held-out goal variants, and the seed block shifts
        the environment's reset randomness. LIBERO: trial ``i`` is init state ``init_offset + i`` (the
        environment seed and the init-state index coincide, as in the official protocol).
        """
        if task.startswith("libero:"):
            return list(range(self.init_offset, self.init_offset + self.episodes))
        n_heldout = MW_NUM_VARIANTS - self.heldout_offset
        return [MW_NUM_VARIANTS * (1000 + seed) + self.heldout_offset + (i % n_heldout) for i in range(self.episodes)]


@dataclass
class VariantSpec:
    """A named policy configuration: ``make(seed)`` returns a fresh batch policy (with or without ECHO)."""

    name: str
    make: Callable[[int], Any]
    meta: dict[str, Any] = field(default_factory=dict)


def noise_seed(seed: int, trial: int) -> int:
    """The policy-noise seed of one trial: a function of (evaluation seed, trial) only, so a trial draws the
    same noise whichever rows share its batch and whichever variant runs it (paired comparisons)."""
    return 1_000_003 * int(seed) + int(trial)


def evaluate_all(variants: Sequence[VariantSpec], protocol: ProtocolConfig, *, progress: bool = True,
                 log: Callable[[str], None] | None = print,
                 traces: dict[str, list[dict[str, Any]]] | None = None,
                 episode_log: str | Path | None = None) -> list[VariantResult]:
    """Run every variant through the protocol; one result per variant, in order.

    Trials of one task (all seeds together) run as one batch, and the environments built for a batch serve
    every variant in turn: each variant sees exactly the same initial states and noise seeds. ``traces``
    maps a variant name to a list that receives its per-lookup retrieval traces (tagged with task, seed and
    episode) when its policy records them (``TinyPi0BatchPolicy(record_traces=True)``). At most ``batch``
    environments are open at a time (a LIBERO environment holds ~0.5 GB).

    ``episode_log``: a JSONL file (:class:`~echo_vla.eval.episode_log.EpisodeLog`) that receives every
    episode as its block finishes; episodes already in it are not run again, so an interrupted run resumes
    where it stopped. A resumed block runs only its missing rows, each with its own seeded noise and init
    state (a batched float result can differ from the full block's in the last bits).
    """
    from .distributed import EnvPool
    from .episode_log import EpisodeLog, protocol_fingerprint

    book = EpisodeLog(episode_log, protocol_fingerprint(protocol)) if episode_log is not None else None
    outcomes: dict[str, list[EpisodeOutcome]] = {v.name: [] for v in variants}
    total = len(protocol.tasks) * len(protocol.seeds) * protocol.episodes * len(variants)
    bar = tqdm(total=total, desc="eval", unit="ep", disable=not progress, leave=False)
    for task in protocol.tasks:
        rows = [(int(seed), trial, env_seed) for seed in protocol.seeds
                for trial, env_seed in enumerate(protocol.env_seeds(task, int(seed)))]
        libero = task.startswith("libero:")
        if book is not None and all(book.done((v.name, task, r[0], r[1])) for v in variants for r in rows):
            for v in variants:  # finished before an interruption: no environment to build
                outcomes[v.name].extend(book.outcomes[(v.name, task, r[0], r[1])] for r in rows)
            bar.update(len(rows) * len(variants))
            continue
        # one set of environments per task serves every block and variant (every run_batch resets them)
        n_envs = min(protocol.batch, len(rows))
        pool = EnvPool(task, n_envs, protocol.distribution(), protocol.env_kwargs)
        task_envs = pool.envs
        try:
            for start in range(0, len(rows), protocol.batch):
                full = rows[start: start + protocol.batch]
                for v in variants:
                    block = full
                    if book is not None:
                        for seed, trial, _ in full:
                            if book.done((v.name, task, seed, trial)):
                                outcomes[v.name].append(book.outcomes[(v.name, task, seed, trial)])
                        block = [r for r in full if not book.done((v.name, task, r[0], r[1]))]
                        bar.update(len(full) - len(block))
                        if not block:
                            continue
                    envs = task_envs[: len(block)]
                    policy = v.make(block[0][0])
                    try:
                        res = run_batch(task, [r[2] for r in block], policy, replan_every=protocol.replan_every,
                                        max_steps=protocol.max_steps, policy_name=v.name, envs=envs,
                                        row_seeds=[noise_seed(r[0], r[1]) for r in block],
                                        init_states=[r[2] for r in block] if libero else None)
                        recorded = getattr(policy, "traces", None)
                    finally:
                        close = getattr(policy, "close", None)
                        if close is not None:
                            close()
                    new = [EpisodeOutcome(v.name, task, seed, trial, bool(ep.success), ep.num_steps, res.lookups)
                           for (seed, trial, _), ep in zip(block, res.episodes, strict=True)]
                    outcomes[v.name].extend(new)
                    if book is not None:
                        book.append(new)
                    if traces is not None and v.name in traces and recorded:
                        for tr in recorded:
                            seed, trial, _ = block[tr["row"]]
                            ep = res.episodes[tr["row"]]
                            traces[v.name].append({**tr, "task": task, "seed": seed, "instruction": ep.instruction,
                                                   "episode": f"{task}/seed{seed}/trial{trial}",
                                                   "success": bool(ep.success)})
                    bar.update(len(block))
                    bar.set_postfix(variant=v.name)
        finally:
            pool.close()
    bar.close()
    results = [aggregate(v.name, outcomes[v.name]) for v in variants]
    if log is not None:
        for r in results:
            log(f"  {r.variant:<15} success {100 * r.success_rate:5.1f}% +- {100 * r.std:4.1f} ({r.episodes} episodes)")
    return results


def evaluate(variant: VariantSpec, protocol: ProtocolConfig, *, progress: bool = True,
             traces: list[dict[str, Any]] | None = None, episode_log: str | Path | None = None) -> VariantResult:
    """One variant through the protocol (see :func:`evaluate_all`)."""
    sink = {variant.name: traces} if traces is not None else None
    return evaluate_all([variant], protocol, progress=progress, log=None, traces=sink, episode_log=episode_log)[0]
