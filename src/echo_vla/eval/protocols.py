"""Evaluation protocols (Table 1, Fig. 3, Table 3): which episodes, which seeds, how results pool.

* **Standard**: every task of a suite, ``episodes`` trials per task and evaluation seed; LIBERO trial ``i``
  uses init state ``i`` (50 per task by default, as the official protocol), Meta-World trial ``i`` uses goal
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
    batch: int = 16  # episodes of one task stepped together
    heldout_offset: int = MW_EVAL_VARIANTS.start

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("the protocol needs at least one task")
        if self.episodes < 1 or self.batch < 1 or self.replan_every < 1:
            raise ValueError("episodes, batch and replan_every must be >= 1")
        if not self.seeds:
            raise ValueError("the protocol needs at least one seed")

    def env_seeds(self, task: str, seed: int) -> list[int]:
        """Environment seeds of the trials of ``task`` under evaluation seed ``seed``.

        Meta-World: ``variant = env_seed % 50`` walks the held-out goal variants, and the seed block shifts
        the environment's reset randomness. LIBERO: the trial index is the init-state index.
        """
        if task.startswith("libero:"):
            return list(range(self.episodes))
        n_heldout = MW_NUM_VARIANTS - self.heldout_offset
        return [MW_NUM_VARIANTS * (1000 + seed) + self.heldout_offset + (i % n_heldout) for i in range(self.episodes)]


@dataclass
class VariantSpec:
    """A named policy configuration: ``make(seed)`` returns a fresh batch policy (with or without ECHO)."""

    name: str
    make: Callable[[int], Any]
    meta: dict[str, Any] = field(default_factory=dict)


def evaluate(variant: VariantSpec, protocol: ProtocolConfig, *, progress: bool = True,
             traces: list[dict[str, Any]] | None = None) -> VariantResult:
    """Run one variant through the protocol and pool its outcomes.

    ``traces`` (a list) receives the policy's per-lookup retrieval traces, tagged with task, seed and
    episode, when the policy records them (``TinyPi0BatchPolicy(record_traces=True)``).
    """
    outcomes: list[EpisodeOutcome] = []
    total = len(protocol.tasks) * len(protocol.seeds) * protocol.episodes
    bar = tqdm(total=total, desc=f"eval {variant.name}", unit="ep", disable=not progress, leave=False)
    for seed in protocol.seeds:
        policy = variant.make(int(seed))
        try:
            for task in protocol.tasks:
                env_seeds = protocol.env_seeds(task, int(seed))
                for start in range(0, len(env_seeds), protocol.batch):
                    block = env_seeds[start: start + protocol.batch]
                    res = run_batch(task, block, policy, replan_every=protocol.replan_every,
                                    max_steps=protocol.max_steps, policy_name=variant.name)
                    for i, ep in enumerate(res.episodes):
                        outcomes.append(EpisodeOutcome(variant.name, task, int(seed), start + i, bool(ep.success),
                                                       ep.num_steps, res.lookups))
                    recorded = getattr(policy, "traces", None)
                    if traces is not None and recorded:
                        for tr in recorded:
                            ep = res.episodes[tr["row"]]
                            traces.append({**tr, "task": task, "seed": int(seed), "instruction": ep.instruction,
                                           "episode": f"{task}/seed{seed}/trial{start + tr['row']}",
                                           "success": bool(ep.success)})
                        recorded.clear()
                    bar.update(len(block))
                    bar.set_postfix(success=f"{sum(o.success for o in outcomes) / len(outcomes):.2f}")
        finally:
            close = getattr(policy, "close", None)
            if close is not None:
                close()
    bar.close()
    return aggregate(variant.name, outcomes)


def evaluate_all(variants: Sequence[VariantSpec], protocol: ProtocolConfig, *, progress: bool = True,
                 log: Callable[[str], None] = print) -> list[VariantResult]:
    """The ablation protocol: every variant on the same protocol, one result per variant."""
    results = []
    for v in variants:
        r = evaluate(v, protocol, progress=progress)
        log(f"  {v.name:<15} success {100 * r.success_rate:5.1f}% +- {100 * r.std:4.1f} ({r.episodes} episodes)")
        results.append(r)
    return results
