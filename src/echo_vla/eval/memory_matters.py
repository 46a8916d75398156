"""Memory that matters: a partially observable benchmark where ECHO's long-term memory carries what the policy
cannot see (``echo-vla demo`` runs it first; docs/eval.md "Memory that matters").

**The information gap.** Meta-World reach / push / pick-place with the goal coordinates hidden from the policy
(``MetaWorldEnv(hide_goal=True)``): no observation says where the goal is, so behaviour cloning learns an
average motion, and the goal-blind policy rarely succeeds. What the policy *does* see identifies the
configuration: the objects' placement at episode start (``initial_obs=True`` keeps that first frame in the
observation; a configuration's objects and goal are drawn together). A memory of an earlier success in the
same configuration holds the state at its sub-goal transitions, the hand and object *at the goal*: the one
thing the policy lacks. Memory can only help through retrieval of that configuration's experience.

**Configurations.** Each role draws its own 50 goal/object variations per task (``variant_seed``), so the
policy's demos, the pathway's training demos, the validation set, the evaluated configurations and the
wrong-memory bank never share a configuration:

* ``policy``    one noisy expert demo per configuration: behaviour cloning of the goal-blind policy
* ``pathway``   two demos per configuration: the pathway learns with memories of the *other* demo; its
                configurations come from ``pathway_draws`` Meta-World draws (roles ``pathway``, ``pathway2``, ...),
                because a pathway fitted on 40 configurations per task did not carry the goal to unseen ones
* ``val``       two demos per configuration: the validation loss that picks alpha_0 (never evaluated)
* ``eval``      evaluated configurations; their bank holds one earlier demo of each (never an evaluated episode)
* ``wrong``     as many memories of other configurations: the wrong-memory control's bank
* ``lifelong``  the lifelong protocol's configurations (its bank starts empty)

**Arms** (same episodes, same noise): ``vanilla`` (the frozen policy), ``short_term`` (the equal-capacity
control: the same attention, gate and proj over the episode's own buffered states, no long-term memory),
``echo`` (full ECHO on the bank with the evaluated configurations' memories), ``wrong_memory`` (ECHO's weights,
the bank with other configurations' memories instead), ``echo_paper_alpha`` (ECHO retrained at the paper's
alpha_0 = 0.03).

**Departures from the paper, and why** (docs/architecture.md, measured in docs/eval.md):

* the policy is TinyPi0 in pi0.5's token order (``state_last``), so ``h_last`` is the state token, which holds
  the scene at 4x finer resolution than the last instruction token;
* the HAE's parents are the hidden states of an episode's first frame (the instruction in this scene), every
  lookup state of the episode is a child, and a weak contrastive parent-child term (``hae_contrast``) teaches
  a child to be nearer its own scene than other scenes' children;
* the cone tree ranks children by distance (``EchoConfig.rank``), not by phi;
* the memory is asked with the episode's first frame (``EchoConfig.query="episode_start"``, compared with the
  ``start`` memory every stored episode carries) and each match is read at its outcome, the last sub-goal
  memory of the matched episode (``EchoConfig.lookahead="outcome"``), one memory per lookup (``k_ret = 1``):
  the goal lives only in that memory (docs/eval.md "Asking for the goal memory"); the banks do not
  de-duplicate (:func:`tree_config`);
* alpha_0 is picked on the validation configurations by a sweep that retrains the pathway at each value (the
  paper's 0.03 is reported beside it).
"""

from __future__ import annotations

import copy
import functools
import json
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .results import write_json
from .stages import StageRunner
from .stats import paired_summary, rate_summary

MM_TASKS = ("reach-v3", "push-v3", "pick-place-v3")
# one Meta-World MT1 draw of 50 goal/object variations per role: disjoint configurations by construction
ROLE_SEEDS = {"policy": 101, "pathway": 102, "val": 103, "eval": 104, "wrong": 105, "lifelong": 106,
              "pathway2": 107, "pathway3": 108, "pathway4": 109, "pathway5": 110, "pathway6": 111}
MAX_PATHWAY_DRAWS = sum(role.startswith("pathway") for role in ROLE_SEEDS)  # one seed per draw
ENV_KWARGS = {"hide_goal": True, "initial_obs": True}
STATE_DIM = 57  # 39-d observation (goal zeroed) + the 18-d first frame
ARMS = ("vanilla", "short_term", "echo", "wrong_memory", "swapped_memory", "echo_paper_alpha")
PAPER_ALPHA = 0.03
PRECISION_K = 4  # retrieval precision is reported top-1 and top-4, whatever k_ret the pathway uses


@dataclass
class MemoryMattersConfig:
    """Sizes of the memory-matters benchmark; every field can be overridden (``--set mm.<field>=value``)."""

    tasks: tuple[str, ...] = MM_TASKS
    policy_configs: int = 50  # per task
    pathway_configs: int = 40  # per task and draw
    # Meta-World draws of pathway configurations (each its own variant seed): with the goal-carrying memory
    # given, the pathway's validation loss fell from 0.176 to 0.161 going from 40 to 190 configurations per
    # task (docs/eval.md "Where the goal is lost")
    pathway_draws: int = 4
    val_configs: int = 15
    eval_configs: int = 50
    # noise draws per evaluated configuration: one, so every paired episode is a distinct configuration (150 per
    # arm); the 2026-12-22 runs at 2 draws measured ECHO - vanilla +16.3 points on 62 / 13 discordant pairs of 300,
    # so half of them still decides far below p = 0.01 (docs/eval.md), and the demo needed the time
    eval_draws: int = 1
    val_draws: int = 2  # noise draws per validation configuration (the alpha_0 sweep's success: 90 episodes)
    # 40 per task (120 configurations per trial) and 3 trials since 2026-12-22 (were 50 and 4: the demo needed the
    # time; the corrected arm's rise by trial 3 was +18.0 points on 150 configurations, docs/eval.md)
    lifelong_configs: int = 40
    lifelong_trials: int = 3
    # a second ECHO arm in the lifelong protocol that also commits an operator's correction (one expert demo)
    # after each failed attempt: the robot's own successes come only from configurations it can already solve
    lifelong_corrections: bool = True
    demo_noise: float = 0.1  # std of the noise on the expert's executed actions (labels stay clean)
    bc_steps: int = 2000
    # the goal-seeing policy of the information-gap stage: fewer steps than the goal-blind one can only shrink
    # the measured gap (it is a lower bound), and it halves the stage's cost
    gap_bc_steps: int = 1000
    bc_batch: int = 64
    hae_steps: int = 1500
    hae_before_steps: int = 600  # the paper-objective HAE that only serves the "before" precision rows
    # weight of the contrastive parent-child term (HAEConfig.contrast_weight): 0.1 keeps both the key and the
    # value in the latent (retrieval top-1 0.73 and the goal decodable at R^2 0.96 / 0.79); at 1.0 retrieval
    # reached 0.92 but the goal was no longer decodable from the memories (R^2 0.39 / 0.25)
    hae_contrast: float = 0.1
    latent_dim: int = 512
    hae_hidden: int = 256
    # with the goal memory retrieved, the validation loss after 800 steps was 0.171 at lr 3e-4 / alpha_0 1 and
    # 0.178 at lr 1e-3 / alpha_0 0.3 (the oracle's: 0.170 / 0.176; benchmarks/memory_ceiling.py, val configurations)
    pathway_steps: int = 1200
    pathway_lr: float = 3e-4
    pathway_module_lr: float | None = None  # PathwayTrainConfig.module_lr (alignment, gate, null slot)
    alphas: tuple[float, ...] = (0.03, 0.3, 1.0)
    # one memory: asked with the start, the top-1 is the configuration's own goal memory in 98% of validation
    # lookups, and the next ones are other configurations' goals that attention cannot tell apart
    k_ret: int = 1
    # the memory a retrieval match reads (EchoConfig.lookahead): "outcome", the matched episode's last sub-goal
    # memory, which holds the hidden goal; "none", the matched memory itself (the paper), whose stage the robot
    # is in now (docs/eval.md "Where the goal is lost")
    lookahead: str = "outcome"
    # which state asks the memory (EchoConfig.query): "episode_start", the episode's first frame, compared with
    # the banks' "start" memories (the scene as each remembered task was given); "current", the state now
    query: str = "episode_start"
    # s_t from the start match at this temperature (EchoConfig.match_tau): in the training bank two episodes of
    # one configuration start d_L = 0 apart and the nearest start of another configuration >= 0.0026 (1% quantile
    # 0.0029), so 1e-3 keeps s_t = 1 for the configuration's own memory and <= 0.07 for any other; with it the
    # pathway's validation loss after 1,200 steps fell from 0.168 to 0.160 (the goal-memory oracle's: 0.158)
    match_tau: float | None = 1e-3
    max_steps: int = 150
    replan_every: int = 5
    tree_leaf_capacity: int = 32
    tree_min_split: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("policy_configs", "pathway_configs", "val_configs", "eval_configs", "lifelong_configs"):
            v = getattr(self, name)
            if not 1 <= v <= 50:
                raise ValueError(f"{name} must be in [1, 50] (one Meta-World draw has 50 variations), got {v}")
        if not 1 <= self.pathway_draws <= MAX_PATHWAY_DRAWS:
            raise ValueError(f"pathway_draws must be in [1, {MAX_PATHWAY_DRAWS}], got {self.pathway_draws}")
        if self.eval_draws < 1 or self.val_draws < 1 or self.lifelong_trials < 2:
            raise ValueError("eval_draws and val_draws must be >= 1 and lifelong_trials >= 2 (a curve needs two "
                             "points)")
        if not self.alphas or any(not 0 < a <= 1 for a in self.alphas):
            raise ValueError(f"alphas must be non-empty values in (0, 1], got {self.alphas}")
        _check_retrieval_modes(self.lookahead, self.query)
        if self.match_tau is not None and not self.match_tau > 0:
            raise ValueError(f"match_tau must be > 0 or None (the paper's s_t), got {self.match_tau}")
        if self.demo_noise < 0:
            raise ValueError(f"demo_noise must be >= 0, got {self.demo_noise}")
        unknown = [t for t in self.tasks if not t.endswith("-v3")]
        if unknown or not self.tasks:
            raise ValueError(f"tasks must be Meta-World v3 task names, got {self.tasks}")

    def override(self, pairs: Sequence[str]) -> MemoryMattersConfig:
        """``["eval_configs=20", "tasks=reach-v3,push-v3", "alphas=0.1,1"]`` -> a new config."""
        values = asdict(self)
        for pair in pairs:
            key, sep, raw = pair.partition("=")
            key = key.strip().replace("-", "_")
            if not sep or key not in values:
                raise ValueError(f"bad memory-matters override {pair!r}: expected key=value with key one of "
                                 f"{', '.join(values)}")
            cur = values[key]
            try:
                if isinstance(cur, tuple):
                    items = [x.strip() for x in raw.split(",") if x.strip()]
                    kind = type(cur[0]) if cur else str
                    values[key] = tuple(kind(x) for x in items)
                elif isinstance(cur, bool):
                    values[key] = raw.strip().lower() in ("1", "true", "yes", "on")
                elif cur is None or key in ("pathway_module_lr", "match_tau"):  # optional float
                    values[key] = None if raw.strip().lower() in ("", "none") else float(raw)
                else:
                    values[key] = type(cur)(raw.strip())
            except ValueError:
                raise ValueError(f"bad memory-matters override {pair!r}: {raw!r} is not a {type(cur).__name__}") from None
        return MemoryMattersConfig(**values)

    @classmethod
    def small(cls) -> MemoryMattersConfig:
        """A reduced size for the end-to-end test."""
        return cls(tasks=("reach-v3",), policy_configs=6, pathway_configs=4, val_configs=2, eval_configs=4,
                   eval_draws=1, val_draws=1, lifelong_configs=3, lifelong_trials=2, bc_steps=60, gap_bc_steps=30,
                   pathway_draws=2, hae_steps=40,
                   hae_before_steps=20, latent_dim=32,
                   hae_hidden=32, pathway_steps=20, alphas=(0.1, 1.0), max_steps=80)


# ---------------------------------------------------------------------------------------------- helpers
def _check_retrieval_modes(lookahead: str, query: str) -> None:
    from echo_vla.fusion.config import LOOKAHEAD_MODES, QUERY_MODES

    if lookahead not in LOOKAHEAD_MODES:
        raise ValueError(f"lookahead must be 'none' or 'outcome', got {lookahead!r}")
    if query not in QUERY_MODES:
        raise ValueError(f"query must be 'current' or 'episode_start', got {query!r}")


SEP = "__"  # episode ids are file names: no "/"


def config_id(role: str, task: str, variant: int) -> str:
    """A configuration's name, shared by every episode and memory recorded in it."""
    return f"{role}{SEP}{task}{SEP}v{variant}"


def config_of_episode(episode_id: str) -> str:
    """``"eval__reach-v3__v3__d0"`` -> ``"eval__reach-v3__v3"`` (an episode id is its configuration + a suffix)."""
    return episode_id.rsplit(SEP, 1)[0]


def pathway_role_names(draws: int) -> list[str]:
    """The roles holding the pathway's configurations: ``pathway``, then ``pathway2`` ... (one draw each)."""
    return ["pathway"] + [f"pathway{k}" for k in range(2, draws + 1)]


def role_demo_dir(run_dir: str | Path, role: str) -> Path:
    """Where a role's expert demos live in a benchmark folder: the policy's in the ``demos`` stage, every other
    role's in ``role_demos`` (collected in the side process while the policy trains)."""
    return Path(run_dir) / ("demos" if role == "policy" else "role_demos") / role


def env_kwargs(role: str) -> dict[str, Any]:
    return {**ENV_KWARGS, "variant_seed": ROLE_SEEDS[role]}


class NoisyExpert:
    """A scripted expert whose executed actions carry Gaussian noise while ``labels`` keep its clean actions
    (DART-style demonstrations: the cloned policy sees the expert's corrections, and two demos of one
    configuration differ)."""

    def __init__(self, expert: Any, std: float, seed: int) -> None:
        self.expert, self.std = expert, float(std)
        self.rng = np.random.default_rng(seed)
        self.labels: list[np.ndarray] = []

    def reset(self, instruction: str) -> None:
        self.labels = []
        self.expert.reset(instruction)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        label = np.asarray(self.expert(obs), dtype=np.float32)
        self.labels.append(label.copy())
        noisy = label + self.rng.normal(0.0, self.std, label.shape).astype(np.float32)
        return np.clip(noisy, -1.0, 1.0)


def collect_role_demos(role: str, tasks: Sequence[str], n_configs: int, per_config: int, out: Path, *,
                       noise: float, max_steps: int, seed: int) -> dict[str, Any]:
    """Noisy expert demos of ``n_configs`` configurations per task of one role, ``per_config`` each, written
    as episodes (``episode_id = <configuration>/d<k>``)."""
    from echo_vla.envs import EpisodeWriter, expert_for, make_env
    from echo_vla.rollout import rollout

    writer = EpisodeWriter(out)
    stats: dict[str, Any] = {}
    for t, task in enumerate(tasks):
        env = make_env(f"metaworld:{task}", **env_kwargs(role))
        try:
            # crc32, not hash(): str hashes change with every process (PYTHONHASHSEED), seeds must not
            actor = NoisyExpert(expert_for(env), noise, seed=zlib.crc32(f"{role}/{t}/{seed}".encode()))
            ok = 0
            for v in range(n_configs):
                for k in range(per_config):
                    ep = rollout(env, actor, seed=1000 * k + v, init_state=v, max_steps=max_steps)
                    ep.action = np.stack(actor.labels).astype(np.float32)
                    ep.episode_id = f"{config_id(role, task, v)}{SEP}d{k}"
                    ep.meta.update(demo_noise=noise, role=role, variant_seed=ROLE_SEEDS[role],
                                   goal=[float(x) for x in env.goal])
                    writer.write(ep)
                    ok += bool(ep.success and ep.verified)
            stats[task] = {"demos": n_configs * per_config, "verified_successes": ok}
        finally:
            env.close()
    return stats


def with_policy_hidden(policy: Any, episodes: Sequence[Any]) -> list[Any]:
    """Verified successful episodes with the policy's hidden states along their states (teacher-forced), so
    expert demos build memory exactly like the policy's own rollouts would."""
    from .rollouts import TinyPi0BatchPolicy

    bp = TinyPi0BatchPolicy(policy)
    out = []
    for ep in episodes:
        if not (ep.success and ep.verified is True and ep.events):
            continue
        bp.reset(ep.instruction, int(ep.state.shape[0]))
        ep.hidden = bp.hidden(ep.state).astype(np.float32)
        ep.instruction_hidden = bp.instruction_hidden().astype(np.float32)
        out.append(ep)
    return out


def tree_config(cfg: MemoryMattersConfig) -> Any:
    """The banks' tree settings. No de-duplication: two demos of one configuration start from the same frame,
    and merging their identical ``start`` memories would keep one episode's link to its outcome and drop the
    other's (half the pathway's training lookups then found only their own, excluded, episode)."""
    from echo_vla.memory import ConeTreeConfig

    return ConeTreeConfig(leaf_capacity=cfg.tree_leaf_capacity, min_split_size=cfg.tree_min_split, seed=cfg.seed,
                          dedup_dist=0.0)


def swap_outcomes(entries: Sequence[Any]) -> list[Any]:
    """The swapped-memory control's bank: each episode keeps its ``start`` memory (so the scene is found, and
    with ``match_tau`` the residual is injected at full strength) but its sub-goal memories are those of the
    next episode of the same task (episodes in name order, cyclic), so what it reads is another
    configuration's goal. A task with one episode keeps it as is."""
    import dataclasses

    by_ep: dict[str, list[Any]] = {}
    for e in entries:
        by_ep.setdefault(e.episode_id, []).append(e)
    by_task: dict[str, list[str]] = {}
    for ep in sorted(by_ep):
        by_task.setdefault(config_of_episode(ep).split(SEP)[1], []).append(ep)
    def is_start(e: Any) -> bool:  # eval.pipeline.memory_entries(start=True)'s entry
        return e.step == 0 and e.subgoal.endswith(": start")

    out: list[Any] = []
    for eps in by_task.values():
        for i, ep in enumerate(eps):
            donor = eps[(i + 1) % len(eps)]
            out += [e for e in by_ep[ep] if is_start(e)]
            out += [dataclasses.replace(e, episode_id=ep) for e in by_ep[donor] if not is_start(e)]
    return out


def build_bank_from(path: Path, entries: Sequence[Any], cfg: MemoryMattersConfig) -> Any:
    """A consolidated bank (full ECHO) holding ``entries``."""
    from .pipeline import build_bank

    return build_bank(path, entries, consolidate=True, config=tree_config(cfg))


def retrieval_precision(hae: Any, bank: Any, episodes: Sequence[Any], entry_configs: dict[str, str], *, k: int,
                        every: int, beam_width: int = 3, rank: str = "distance",
                        lookahead: str = "none", query: str = "current") -> dict[str, Any]:
    """How often retrieval from a query state finds memories of the same configuration (from another
    episode), top-1 and among the top ``k``, overall and per stage (the sub-goal the episode heads for); and how
    often it finds the configuration's *goal memory* (the last sub-goal memory of another episode of the same
    configuration: the one memory that holds the hidden goal).

    Queries are the states an online lookup would see: every ``every`` steps of each episode. ``rank``: the
    cone tree's ranking ("phi", "distance"), or "exact" for exact Lorentz kNN over the bank. ``lookahead``:
    "outcome" wraps the retriever in :class:`~echo_vla.memory.OutcomeRetriever` (what ``EchoConfig.lookahead``
    does online). ``query``: "episode_start" asks every lookup with the episode's first frame
    (``EchoConfig.query``).
    """
    from echo_vla.memory import ConeTreeRetriever, HyperbolicKNN, OutcomeRetriever, outcome_rows

    retr = HyperbolicKNN(bank) if rank == "exact" else ConeTreeRetriever(bank, beam_width=beam_width, rank=rank)
    _check_retrieval_modes(lookahead, query)
    if lookahead == "outcome":
        retr = OutcomeRetriever(retr)
    table = bank.tree.table
    ids = table.ids.to_list()
    goal_ids = {ids[r] for r in set(outcome_rows(table.episode_id.to_list(), table.step).tolist())}
    by_stage: dict[str, dict[str, float]] = {}
    tot = {"top1": 0, "topk": 0, "goal1": 0, "goalk": 0, "n": 0}
    with torch.no_grad():
        for ep in episodes:
            own = config_of_episode(ep.episode_id)
            events = sorted(ep.events, key=lambda e: e.step)
            steps = list(range(0, ep.state.shape[0], every))
            asks = steps[:1] if query == "episode_start" else steps  # the start asks once for the whole episode
            z = hae.encode(torch.from_numpy(ep.hidden[asks])).float()
            results = [retr.search(q, 2 * k) for q in z] * (len(steps) // len(asks))
            for t, res in zip(steps, results, strict=True):
                hit_ids = [e.id for e in res.entries[0] if e.episode_id != ep.episode_id][:k]
                same = [entry_configs.get(i, "") == own for i in hit_ids]
                goal = [s and i in goal_ids for s, i in zip(same, hit_ids, strict=True)]
                stage = next((str(e.name) for e in events if e.step >= t), "after")
                row = {"top1": bool(same) and same[0], "topk": any(same), "goal1": bool(goal) and goal[0],
                       "goalk": any(goal), "n": 1}
                s = by_stage.setdefault(stage, dict.fromkeys(tot, 0))
                for key, v in row.items():
                    s[key] += v
                    tot[key] += v
    stages = {name: {"top1": v["top1"] / v["n"], "topk": v["topk"] / v["n"], "goal_topk": v["goalk"] / v["n"],
                     "n": int(v["n"])} for name, v in by_stage.items()}
    n = max(tot["n"], 1)
    return {"top1_same_config": tot["top1"] / n, "topk_same_config": tot["topk"] / n,
            "top1_goal_memory": tot["goal1"] / n, "topk_goal_memory": tot["goalk"] / n, "k": k,
            "lookahead": lookahead, "query": query, "lookups": tot["n"], "by_stage": stages}


# ---------------------------------------------------------------------------------------------- rollouts
def _run_arm(policy: Any, echo: Any | None, role: str, task: str, variants: Sequence[int], envs: Sequence[Any], *,
             draw: int, cfg: MemoryMattersConfig, record: bool = False, traces: bool = False,
             suffix: str = "d") -> tuple[list[Any], list[dict[str, Any]]]:
    """One batch: every configuration of ``variants`` once, noise seeded by (draw, configuration) only, so
    every arm runs exactly the same episodes."""
    from .protocols import noise_seed
    from .rollouts import TinyPi0BatchPolicy, run_batch

    bp = TinyPi0BatchPolicy(policy, echo, seed=draw, record_traces=traces)
    try:
        res = run_batch(f"metaworld:{task}", list(variants), bp, replan_every=cfg.replan_every,
                        max_steps=cfg.max_steps, record=record, policy_name="tiny_pi0", envs=envs,
                        row_seeds=[noise_seed(draw, v) for v in variants], init_states=list(variants))
        recorded = list(bp.traces)
    finally:
        bp.close()
    for ep, v in zip(res.episodes, variants, strict=True):
        ep.episode_id = f"{config_id(role, task, v)}{SEP}{suffix}{draw}"
    return res.episodes, recorded


def _make_envs(role: str, task: str, n: int) -> list[Any]:
    from echo_vla.envs import make_env

    return [make_env(f"metaworld:{task}", **env_kwargs(role)) for _ in range(n)]


# ---------------------------------------------------------------------------------------------- pipeline
def run_memory_matters(cfg: MemoryMattersConfig, run_dir: str | Path, *, force: bool = False, progress: bool = True,
                       log: Callable[[str], None] = print, side_process: bool = False) -> dict[str, Any]:
    """Run (or resume) the benchmark under ``run_dir`` (stages cached like the demo's); returns the
    ``memory_matters``, ``lifelong``, ``retrieval_precision`` and ``alpha_sweep`` summaries.

    ``side_process``: the work nothing else waits for runs in a second process while this one goes on (the
    non-policy roles' demos beside the policy's training; every second alpha_0 of the sweep, the lifelong
    vanilla arm and ``gap`` beside the pathways; the lifelong ECHO arms beside the paired evaluation, after
    which this process runs the lifelong short-term arm): on two cores that keeps both busy. Every stage seeds its own rollouts, so the results are the same either way."""
    if not side_process:
        return _run_memory_matters(cfg, Path(run_dir), force, progress, log, None)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as side:
        return _run_memory_matters(cfg, Path(run_dir), force, progress, log, side)


def _run_memory_matters(cfg: MemoryMattersConfig, run_dir: Path, force: bool, progress: bool,
                        log: Callable[[str], None], side: Any) -> dict[str, Any]:
    from echo_vla.envs import read_episodes

    torch.manual_seed(cfg.seed)
    runner = StageRunner(run_dir, force=force, log=log)
    t_start = time.perf_counter()
    tasks = list(cfg.tasks)
    base = {"tasks": tasks, "noise": cfg.demo_noise, "max_steps": cfg.max_steps, "seed": cfg.seed,
            "seeds": ROLE_SEEDS, "env": ENV_KWARGS}

    # 1. expert demos per role: the policy's first, the other roles' in the side process while it trains ----
    pathway_roles = pathway_role_names(cfg.pathway_draws)
    roles = {"policy": (cfg.policy_configs, 1), **{r: (cfg.pathway_configs, 2) for r in pathway_roles},
             "val": (cfg.val_configs, 2), "eval": (cfg.eval_configs, 1), "wrong": (cfg.eval_configs, 1)}
    runner.run("demos", {**base, "roles": {"policy": roles["policy"]}},
               functools.partial(_demos_job, cfg, {"policy": roles["policy"]}))
    other = {r: v for r, v in roles.items() if r != "policy"}
    runner.submit("role_demos", {**base, "roles": other}, functools.partial(_demos_job, cfg, other), executor=side)

    def role_eps(role: str) -> list[Any]:
        return list(read_episodes(role_demo_dir(run_dir, role)))

    # 2. the goal-blind policy ----------------------------------------------------------------------------
    def policy_stage(d: Path) -> dict[str, Any]:
        from echo_vla.policies.tiny_pi0 import PolicyTrainConfig, TinyPi0, train_policy

        eps = [e for e in role_eps("policy") if e.success]
        torch.manual_seed(cfg.seed)  # the initial weights, whichever stages were cached before
        policy = TinyPi0.from_config(state_dim=STATE_DIM, action_dim=4, state_last=True)
        hist = train_policy(policy, eps, PolicyTrainConfig(steps=cfg.bc_steps, batch_size=cfg.bc_batch,
                                                           seed=cfg.seed, progress=progress))
        policy.save(d / "policy")
        write_json(d / "history.json", hist)
        return {"episodes": len(eps), "final_val_loss": hist["val_loss"][-1] if hist["val_loss"] else None}

    runner.run("policy", {"steps": cfg.bc_steps, "batch": cfg.bc_batch}, policy_stage, after=("demos",))
    policy = _load_policy(run_dir)
    runner.wait("role_demos")
    hidden = {role: with_policy_hidden(policy, role_eps(role)) for role in ("pathway", "val", "eval", "wrong")}
    # the HAE fits on the first pathway draw and the val configurations; the pathway trains on every draw
    extra_pathway = [ep for r in pathway_roles[1:] for ep in with_policy_hidden(policy, role_eps(r))]

    # 3. the information gap (held-out BC loss and success of goal-blind vs goal-seeing cloning) is queued in
    #    the side process with the lifelong vanilla arm: 9a below

    # 4. HAE: "first_frame" (after: scene parents, every lookup state a child, the contrastive term) and
    #    "instruction" (before: the paper's objective with instruction parents) for the precision comparison
    def hae_stage(d: Path) -> dict[str, Any]:
        from echo_vla.hae import HAEConfig, PairDataset

        from .pipeline import fit_hae, hae_episodes

        out = {}
        for parent in ("first_frame", "instruction"):
            after = parent == "first_frame"
            pairs = PairDataset.from_episodes(hae_episodes(hidden["pathway"] + hidden["val"], parent=parent,
                                                           recon_stride=cfg.replan_every, state_children=after))
            steps = cfg.hae_steps if after else cfg.hae_before_steps
            hae_cfg = HAEConfig(max_steps=steps, seed=cfg.seed, progress=progress, norm_min_radius=0.5,
                                norm_weight=1.0, patience=steps, contrast_weight=cfg.hae_contrast if after else 0.0)
            torch.manual_seed(cfg.seed)  # the model's initial weights
            metrics = fit_hae(pairs, policy.config.width, hae_cfg, d / parent, d / f"{parent}_history.json",
                              latent_dim=cfg.latent_dim, hidden_dim=cfg.hae_hidden)
            out[parent] = {"pairs": len(pairs), "metrics": metrics}
        return out

    runner.run("hae", {"steps": cfg.hae_steps, "before_steps": cfg.hae_before_steps, "latent": cfg.latent_dim,
                       "hidden": cfg.hae_hidden, "contrast": cfg.hae_contrast}, hae_stage, after=("policy", "role_demos"))
    from echo_vla.hae import load_hae

    haes = {p: load_hae(runner.dir("hae") / p) for p in ("first_frame", "instruction")}
    hae = haes["first_frame"]

    # 5. banks: the training experience (pathway + val configurations), the evaluated configurations' memories,
    #    and as many memories of other configurations (the wrong-memory control) -------------------------------
    from .pipeline import memory_entries

    horizon = policy.config.chunk_size

    def bank_entries(model: Any) -> dict[str, list[Any]]:
        start = cfg.query == "episode_start"
        ent = {role: memory_entries(model, hidden[role], horizon, start=start)
               for role in ("pathway", "val", "eval", "wrong")}
        ent["pathway"] += memory_entries(model, extra_pathway, horizon, start=start)
        return ent

    def memory_stage(d: Path) -> dict[str, Any]:
        out = {}
        for parent, model in haes.items():
            ent = bank_entries(model)
            for name, entries in (("train", ent["pathway"] + ent["val"]), ("eval", ent["eval"]),
                                  ("wrong", ent["wrong"]), ("swapped", swap_outcomes(ent["eval"]))):
                if parent == "instruction" and name != "train":
                    continue  # the "before" HAE only serves the retrieval-precision comparison
                bank = build_bank_from(d / f"{parent}_{name}", entries, cfg)
                out[f"{parent}_{name}"] = {**bank.tree.stats(), "entries": len(bank.tree)}
                bank.close()
        return out

    runner.run("memory", {"leaf": cfg.tree_leaf_capacity, "min_split": cfg.tree_min_split, "dedup": 0.0, "swapped": 1,
                          "draws": cfg.pathway_draws, "start": cfg.query == "episode_start"}, memory_stage,
               after=("hae",))

    def open_bank(name: str, parent: str = "first_frame") -> Any:
        from echo_vla.memory.store import MemoryBank

        return MemoryBank.open(runner.dir("memory") / f"{parent}_{name}")

    # 6. retrieval precision on the validation demos (other demo of the same configuration = relevant):
    #    before = the paper's HAE objective and phi ranking, after = what the benchmark runs; the rows between
    #    attribute the change to the HAE and to the ranking ------------------------------------------------
    def precision_stage(d: Path) -> dict[str, Any]:
        out = {}
        rows = (("before", "instruction", "phi", "none", "current"),
                ("instruction_hae_distance", "instruction", "distance", "none", "current"),
                ("first_frame_hae_phi", "first_frame", "phi", "none", "current"),
                ("first_frame_hae_distance", "first_frame", "distance", "none", "current"),
                ("first_frame_hae_exact", "first_frame", "exact", "none", "current"),
                ("first_frame_hae_outcome", "first_frame", "distance", "outcome", "current"),
                ("after", "first_frame", "distance", cfg.lookahead, cfg.query))
        for label, parent, rank, lookahead, query in rows:
            bank = open_bank("train", parent)
            try:
                configs = _bank_configs(bank)
                out[label] = {"parent": parent, "rank": rank,
                              **retrieval_precision(haes[parent], bank, hidden["val"], configs, k=PRECISION_K,
                                                    every=cfg.replan_every, rank=rank, lookahead=lookahead,
                                                    query=query)}
            finally:
                bank.close()
        return out

    runner.run("precision", {"k": PRECISION_K, "every": cfg.replan_every, "rows": 7, "lookahead": cfg.lookahead,
                             "query": cfg.query},
               precision_stage,
               after=("memory",))

    # 9a. the side process's share of the pathway stage, queued behind the sweep's side training: the lifelong
    #     vanilla arm (it needs no pathway) and the information gap (the goal-blind policy's success is the
    #     vanilla arm's first noise draw: the same episodes); only the summary reads either, and this process's
    #     HAE training keeps the second core meanwhile (the other lifelong arms follow the pathway stage) -----
    queued: list[bool] = []

    def queue_side_tail() -> None:
        if queued:
            return
        queued.append(True)
        runner.submit("lifelong_vanilla", {"configs": cfg.lifelong_configs, "trials": cfg.lifelong_trials,
                                           "arms": ["vanilla"], "part": 1},
                      functools.partial(_lifelong_job, cfg, str(run_dir), None, ["vanilla"]), after=("policy",),
                      executor=side)
        runner.submit("gap", {"steps": cfg.gap_bc_steps, "batch": cfg.bc_batch,
                              "hidden_success": "eval vanilla draw 0"},
                      functools.partial(_gap_job, cfg, str(run_dir)), after=("policy", "role_demos"), executor=side)

    # 7. pathway: one ECHO per alpha_0 (retrained), the equal-capacity short-term control at the chosen one ---
    def pathway_stage(d: Path) -> dict[str, Any]:
        from echo_vla.training import LatentCache, train_memory_pathway

        train_eps, val_eps = hidden["pathway"] + extra_pathway, hidden["val"]
        # the sweep's trainings are independent: every second alpha_0 trains in the side process (on a copy
        # of the bank: one process at a time may open it); each starts from the same seeded initialisation
        away = {a: side.submit(_pathway_alpha_job, cfg, str(run_dir), a, d)
                for a in cfg.alphas[1::2]} if side is not None else {}
        if side is not None:
            queue_side_tail()
        rows: dict[float, dict[str, Any]] = {}
        latents = LatentCache()  # this process's trainings share the frozen prefix of every sample
        bank = open_bank("train")
        try:
            for a in cfg.alphas:
                if a not in away:
                    rows[a] = train_echo_alpha(policy, hae, bank, train_eps, val_eps, a, cfg, d, latents)
        finally:
            bank.close()
        rows.update({a: f.result() for a, f in away.items()})
        sweep = {f"{a:g}": rows[a] for a in cfg.alphas}
        for r in sweep.values():
            log(f"  echo alpha_0={r['alpha_0']:g}: pathway val loss {r['val_loss']:.4f} (frozen base "
                f"{r['base_val_loss']:.4f}), success on the val configurations {100 * r['success_rate']:.1f}%")
        # the validation configurations' success decides (never the evaluated ones); the loss breaks ties
        chosen = max(sweep.values(), key=lambda r: (r["success_rate"], -r["val_loss"]))["alpha_0"]
        base = rate_summary(_rollout_successes(policy, None, "val", cfg))  # alpha_0 = 0: the frozen policy
        torch.manual_seed(cfg.seed)  # the same initialisation as every ECHO of the sweep
        echo = _echo(hae, policy, None, "short_term", chosen, cfg)
        hist = train_memory_pathway(echo, policy, train_eps, _ptc(cfg), val_episodes=val_eps, latent_cache=latents)
        echo.save(d / "short_term")
        write_json(d / "short_term" / "history.json", hist)
        log(f"  short_term alpha_0={chosen:g}: pathway val loss {hist['val_loss'][-1]:.4f}")
        return {"sweep": sweep, "chosen_alpha": chosen, "vanilla_val": base,
                "short_term": {"alpha_0": chosen, "val_loss": hist["val_loss"][-1]}}

    runner.run("pathway", {"steps": cfg.pathway_steps, "lr": cfg.pathway_lr, "draws": cfg.pathway_draws, "module_lr": cfg.pathway_module_lr, "alphas": cfg.alphas,
                           "k": cfg.k_ret, "rank": "distance", "lookahead": cfg.lookahead, "query": cfg.query,
                           "match_tau": cfg.match_tau, "select": "val_success", "vanilla_val": True, "seeded_init": 1},
               pathway_stage, after=("memory",))
    queue_side_tail()  # inline, or when the pathway stage was cached
    chosen = float(runner.records["pathway"].summary["chosen_alpha"])
    paper_alpha = min(cfg.alphas, key=lambda a: abs(a - PAPER_ALPHA))

    def load_echo(name: str, memory: Any) -> Any:
        return _load_echo(run_dir, hae, name, memory)

    # 9b. lifelong (memory grows while the robot works): ECHO and the operator-corrected ECHO beside the paired
    #     evaluation, short_term in this process after it (each arm's episodes are seeded by trial and
    #     configuration alone, so where an arm runs changes nothing) -------------------------------------------
    side_arms = [a for a in lifelong_arms(cfg) if a in LIFELONG_MEMORY_ARMS]
    lifelong_key = {"configs": cfg.lifelong_configs, "trials": cfg.lifelong_trials, "alpha": chosen,
                    "query": cfg.query, "lookahead": cfg.lookahead, "dedup": 0.0,
                    "corrections": cfg.lifelong_corrections, "part": 1}
    runner.submit("lifelong", {**lifelong_key, "arms": side_arms},
                  functools.partial(_lifelong_job, cfg, str(run_dir), chosen, side_arms), after=("pathway",),
                  executor=side)

    # 8. the paired evaluation -------------------------------------------------------------------------------
    def eval_stage(d: Path) -> dict[str, Any]:
        banks = {"eval": open_bank("eval"), "wrong": open_bank("wrong"), "swapped": open_bank("swapped")}
        arms = {"vanilla": lambda: None, "short_term": lambda: load_echo("short_term", None),
                "echo": lambda: load_echo(f"echo_alpha{chosen:g}", banks["eval"]),
                "wrong_memory": lambda: load_echo(f"echo_alpha{chosen:g}", banks["wrong"]),
                "swapped_memory": lambda: load_echo(f"echo_alpha{chosen:g}", banks["swapped"]),
                "echo_paper_alpha": lambda: load_echo(f"echo_alpha{paper_alpha:g}", banks["eval"])}
        outcomes: dict[str, list[bool]] = {a: [] for a in arms}
        keys: list[str] = []
        draws: list[int] = []
        lookups: list[dict[str, Any]] = []
        configs = _bank_configs(banks["eval"])
        try:
            for task in tasks:
                variants = list(range(cfg.eval_configs))
                envs = _make_envs("eval", task, len(variants))
                try:
                    for draw in range(cfg.eval_draws):
                        keys += [config_id("eval", task, v) for v in variants]
                        draws += [draw] * len(variants)
                        for arm, make in arms.items():
                            eps, tr = _run_arm(policy, make(), "eval", task, variants, envs, draw=draw, cfg=cfg,
                                               traces=arm == "echo")
                            outcomes[arm] += [bool(e.success) for e in eps]
                            for t in tr:
                                own = config_id("eval", task, variants[t["row"]])
                                got = [configs.get(i, "") for i in (t.get("ids") or [])]
                                lookups.append({"step": t["step"], "top1": bool(got) and got[0] == own,
                                                "topk": own in got})
                finally:
                    for env in envs:
                        env.close()
        finally:
            for b in banks.values():
                b.close()
        write_json(d / "outcomes.json", {"configs": keys, "draws": draws, "arms": outcomes})
        groups = keys  # the bootstrap resamples whole configurations (every draw of one together)
        summary = {"protocol": _protocol(cfg), "tasks": tasks, "configs_per_task": cfg.eval_configs,
                   "draws": cfg.eval_draws, "alpha_0": chosen, "paper_alpha_0": paper_alpha,
                   "arms": {a: rate_summary(o) for a, o in outcomes.items()},
                   "paired": {f"echo_vs_{a}": paired_summary(outcomes["echo"], outcomes[a], groups)
                              for a in arms if a != "echo"},
                   "online_retrieval": _online_precision(lookups),
                   "vanilla_first_draw": rate_summary([o for o, k in zip(outcomes["vanilla"], draws, strict=True)
                                                       if k == 0])}
        return summary

    runner.run("eval", {"configs": cfg.eval_configs, "draws": cfg.eval_draws, "alpha": chosen, "arms": ARMS,
                        "summary": 2}, eval_stage,
               after=("pathway",))

    runner.run("lifelong_short_term", {**lifelong_key, "arms": ["short_term"]},
               functools.partial(_lifelong_job, cfg, str(run_dir), chosen, ["short_term"]), after=("pathway",))
    lifelong_parts = [runner.wait("lifelong_vanilla").summary, runner.records["lifelong_short_term"].summary,
                      runner.wait("lifelong").summary]

    ev = {**runner.records["eval"].summary, "per_task": per_task_rates(runner.dir("eval") / "outcomes.json")}
    gap = {**runner.wait("gap").summary, "hidden_success": ev["vanilla_first_draw"]}
    sweep = runner.records["pathway"].summary["sweep"]
    return {
        "memory_matters": {**{k: v for k, v in ev.items() if k != "vanilla_first_draw"}, "information_gap": gap},
        "lifelong": lifelong_summary(lifelong_parts, cfg),
        "retrieval_precision": runner.records["precision"].summary,
        "alpha_sweep": {"alphas": [sweep[k]["alpha_0"] for k in sweep],
                        "arms": {"echo": {"success_rate": [sweep[k]["success_rate"] for k in sweep],
                                          "ci95": [sweep[k]["ci95"] for k in sweep],
                                          "episodes": next(iter(sweep.values()))["episodes"]}},
                        "val_loss": [sweep[k]["val_loss"] for k in sweep],
                        "base_val_loss": next(iter(sweep.values()))["base_val_loss"],
                        "vanilla": runner.records["pathway"].summary.get("vanilla_val"),
                        "chosen": chosen, "paper": PAPER_ALPHA,
                        "selected_by": "success on the validation configurations (pathway retrained per alpha_0; "
                                       "ties: lower validation loss)"},
        "stages": runner.timings(),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "config": asdict(cfg),
    }


def _load_policy(run_dir: Path) -> Any:
    from echo_vla.policies.tiny_pi0 import TinyPi0

    return TinyPi0.load(run_dir / "policy" / "policy").eval()


def _load_echo(run_dir: Path, hae: Any, name: str, memory: Any) -> Any:
    """The pathway ``name`` of the ``pathway`` stage over ``memory``, never consolidating after an episode."""
    from echo_vla.fusion import EchoMemory

    e = EchoMemory.load(run_dir / "pathway" / name, hae, memory=memory)
    e.config.consolidate_on_end = False
    return e


def train_echo_alpha(policy: Any, hae: Any, bank: Any, train_eps: Sequence[Any], val_eps: Sequence[Any], alpha: float,
                     cfg: MemoryMattersConfig, d: Path, latent_cache: Any = None) -> dict[str, Any]:
    """One point of the alpha_0 sweep: ECHO trained at ``alpha`` from the seeded initialisation, saved as
    ``d/echo_alpha<alpha>``, with its validation loss and its success on the validation configurations.
    ``latent_cache``: a :class:`~echo_vla.training.LatentCache` shared by the sweep's trainings in one process."""
    from echo_vla.training import train_memory_pathway

    torch.manual_seed(cfg.seed)  # the alignment, gate and null slot start alike at every alpha_0
    echo = _echo(hae, policy, bank, "echo", alpha, cfg)
    hist = train_memory_pathway(echo, policy, train_eps, _ptc(cfg), val_episodes=val_eps, latent_cache=latent_cache)
    echo.save(d / f"echo_alpha{alpha:g}")
    write_json(d / f"echo_alpha{alpha:g}" / "history.json", hist)
    echo.eval()
    echo.config.exclude_same_episode = False  # a rollout is never in the bank
    wins = _rollout_successes(policy, echo, "val", cfg)
    return {"alpha_0": alpha, "val_loss": hist["val_loss"][-1], "base_val_loss": hist["base_val_loss"],
            **rate_summary(wins)}


def _pathway_alpha_job(cfg: MemoryMattersConfig, run_dir: str, alpha: float, d: Path) -> dict[str, Any]:
    """:func:`train_echo_alpha` from the run folder alone (the side process), on a private copy of the bank."""
    import shutil

    from echo_vla.envs import read_episodes
    from echo_vla.hae import load_hae
    from echo_vla.memory.store import MemoryBank

    torch.set_num_threads(1)
    root = Path(run_dir)
    policy = _load_policy(root)
    hae = load_hae(root / "hae" / "first_frame")

    def hidden(role: str) -> list[Any]:
        return with_policy_hidden(policy, list(read_episodes(role_demo_dir(root, role))))

    train_eps = [ep for role in pathway_role_names(cfg.pathway_draws) for ep in hidden(role)]
    copy = d / f"_bank_alpha{alpha:g}"
    shutil.copytree(root / "memory" / "first_frame_train", copy, ignore=shutil.ignore_patterns(".lock"))
    bank = MemoryBank.open(copy)
    try:
        return train_echo_alpha(policy, hae, bank, train_eps, hidden("val"), alpha, cfg, d)
    finally:
        bank.close()
        shutil.rmtree(copy, ignore_errors=True)


def _demos_job(cfg: MemoryMattersConfig, roles: dict[str, tuple[int, int]], d: Path) -> dict[str, Any]:
    """Expert demos of ``roles`` (``{role: (configurations per task, demos per configuration)}``) under ``d``."""
    return {role: collect_role_demos(role, list(cfg.tasks), n, per, d / role, noise=cfg.demo_noise,
                                     max_steps=cfg.max_steps, seed=cfg.seed)
            for role, (n, per) in roles.items()}


def _gap_job(cfg: MemoryMattersConfig, run_dir: str, d: Path) -> dict[str, Any]:
    """The ``gap`` stage from the run folder alone (it may run in another process)."""
    from echo_vla.envs import read_episodes

    torch.set_num_threads(1)
    root = Path(run_dir)
    return information_gap(_load_policy(root), list(read_episodes(root / "demos" / "policy")),
                           list(read_episodes(role_demo_dir(root, "val"))), cfg, d, hidden_success=False)


def _lifelong_job(cfg: MemoryMattersConfig, run_dir: str, alpha: float | None, arms: Sequence[str],
                  d: Path) -> dict[str, Any]:
    """A ``lifelong`` stage's :func:`lifelong_part` from the run folder alone (it may run in another process)."""
    from echo_vla.hae import load_hae

    torch.set_num_threads(1)
    root = Path(run_dir)
    hae = load_hae(root / "hae" / "first_frame")
    return lifelong_part(_load_policy(root), hae, functools.partial(_load_echo, root, hae), d, cfg, alpha, arms)


def per_task_rates(outcomes_path: Path) -> dict[str, dict[str, Any]]:
    """Success per task and arm (with its Wilson interval) from the evaluation's ``outcomes.json``."""
    saved = load_outcomes(outcomes_path)
    tasks = [c.split(SEP)[1] for c in saved["configs"]]
    return {t: {arm: rate_summary([o for o, tt in zip(rows, tasks, strict=True) if tt == t])
                for arm, rows in saved["arms"].items()} for t in dict.fromkeys(tasks)}


def _protocol(cfg: MemoryMattersConfig) -> str:
    """A one-line description of the evaluation (figure titles use it)."""
    return (f"goal hidden; {cfg.eval_configs} unseen configurations x {cfg.eval_draws} noise draws per task; "
            "paired arms")


def _rollout_successes(policy: Any, echo: Any, role: str, cfg: MemoryMattersConfig) -> list[bool]:
    """One rollout per configuration of ``role`` per noise draw (``val_draws`` / ``eval_draws``), every task."""
    n = {"val": cfg.val_configs, "eval": cfg.eval_configs}[role]
    draws = {"val": cfg.val_draws, "eval": cfg.eval_draws}[role]
    wins: list[bool] = []
    for task in cfg.tasks:
        envs = _make_envs(role, task, n)
        try:
            for draw in range(draws):
                eps, _ = _run_arm(policy, echo, role, task, list(range(n)), envs, draw=draw, cfg=cfg)
                wins += [bool(e.success) for e in eps]
        finally:
            for env in envs:
                env.close()
    return wins


def _ptc(cfg: MemoryMattersConfig) -> Any:
    from echo_vla.training import PathwayTrainConfig

    return PathwayTrainConfig(steps=cfg.pathway_steps, lr=cfg.pathway_lr, seed=cfg.seed, stride=cfg.replan_every,
                              eval_every=200, module_lr=cfg.pathway_module_lr)


def _echo(hae: Any, policy: Any, bank: Any, variant: str, alpha: float, cfg: MemoryMattersConfig) -> Any:
    from echo_vla.fusion import EchoConfig, EchoMemory

    ec = EchoConfig(variant=variant, k_ret=cfg.k_ret, alpha_0=alpha, latent_dim=cfg.latent_dim, lookahead=cfg.lookahead,
                    query=cfg.query, match_tau=cfg.match_tau if variant != "short_term" else None,
                    consolidate_on_end=False, exclude_same_episode=True,
                    short_term_attention=variant == "short_term")
    return EchoMemory(hae, policy.config.expert_width, memory=bank, config=ec)


def _bank_configs(bank: Any) -> dict[str, str]:
    """entry id -> configuration, for every entry in the bank's tree."""
    table = bank.tree.table
    ids, eps = table.ids.to_list(), table.episode_id.to_list()
    return {i: config_of_episode(e) for i, e in zip(ids, eps, strict=True)}


def _online_precision(lookups: list[dict[str, Any]]) -> dict[str, Any]:
    """Retrieval precision of the echo arm's own lookups during evaluation, overall and by step."""
    if not lookups:
        return {"top1_same_config": 0.0, "topk_same_config": 0.0, "lookups": 0, "by_step": {}}
    bins = ((0, 25), (25, 50), (50, 100), (100, 10**9))
    by = {}
    for lo, hi in bins:
        sel = [x for x in lookups if lo <= x["step"] < hi]
        if sel:
            by[f"{lo}-{hi if hi < 10**9 else 'end'}"] = {"top1": float(np.mean([x["top1"] for x in sel])),
                                                         "topk": float(np.mean([x["topk"] for x in sel])),
                                                         "n": len(sel)}
    return {"top1_same_config": float(np.mean([x["top1"] for x in lookups])),
            "topk_same_config": float(np.mean([x["topk"] for x in lookups])), "lookups": len(lookups), "by_step": by}


def information_gap(policy: Any, policy_eps: Sequence[Any], val_eps: Sequence[Any], cfg: MemoryMattersConfig,
                    out: Path, *, hidden_success: bool = True) -> dict[str, Any]:
    """What hiding the goal costs: held-out behaviour-cloning loss (on the val configurations) of the
    goal-blind ``policy`` and of one cloned from the same demos with the goal visible (``gap_bc_steps``), and the
    success of each on the evaluated configurations (one noise draw). ``hidden_success=False`` leaves out the
    goal-blind policy's rollouts (the benchmark takes them from the vanilla arm's first draw: the same episodes)."""
    from echo_vla.policies.tiny_pi0 import (
        ChunkDataset,
        InstructionTable,
        PolicyTrainConfig,
        TinyPi0,
        evaluate_flow_loss,
        train_policy,
    )

    def visible(eps: Sequence[Any]) -> list[Any]:
        out_eps = []
        for ep in eps:
            e = copy.copy(ep)
            e.state = ep.state.copy()
            e.state[:, 36:39] = _goal_of(ep)
            out_eps.append(e)
        return out_eps

    torch.manual_seed(cfg.seed)
    seeing = TinyPi0.from_config(state_dim=STATE_DIM, action_dim=4, state_last=True)
    train_policy(seeing, visible([e for e in policy_eps if e.success]),
                 PolicyTrainConfig(steps=cfg.gap_bc_steps, batch_size=cfg.bc_batch, seed=cfg.seed))
    seeing.save(out / "goal_visible_policy")
    result: dict[str, Any] = {}
    for name, pol, eps in (("hidden", policy, list(val_eps)), ("visible", seeing, visible(val_eps))):
        data = ChunkDataset.from_episodes(eps, pol.config.chunk_size)
        table = InstructionTable(pol, data.instructions)
        result[f"{name}_val_loss"] = evaluate_flow_loss(pol, data, table, torch.arange(len(data)))
    for name, pol, hide in (("hidden", policy, True), ("visible", seeing, False))[0 if hidden_success else 1:]:
        wins: list[bool] = []
        for task in cfg.tasks:
            from echo_vla.envs import make_env

            kw = {**env_kwargs("eval"), "hide_goal": hide}
            envs = [make_env(f"metaworld:{task}", **kw) for _ in range(cfg.eval_configs)]
            try:
                eps, _ = _run_arm(pol, None, "eval", task, list(range(cfg.eval_configs)), envs, draw=0, cfg=cfg)
                wins += [bool(e.success) for e in eps]
            finally:
                for env in envs:
                    env.close()
        result[f"{name}_success"] = rate_summary(wins)
    return result


def _goal_of(ep: Any) -> np.ndarray:
    """The goal the episode's configuration hid (recorded in its metadata at collection)."""
    goal = ep.meta.get("goal")
    if goal is None:
        raise ValueError(f"episode {ep.episode_id} has no recorded goal")
    return np.asarray(goal, dtype=np.float32)


LIFELONG_FLAT_ARMS = ("vanilla", "short_term")  # no long-term memory: the flat lines
LIFELONG_MEMORY_ARMS = ("echo", "echo_corrections")


def run_lifelong(policy: Any, hae: Any, load_echo: Callable[[str, Any], Any], out: Path,
                 cfg: MemoryMattersConfig, alpha: float) -> dict[str, Any]:
    """The lifelong protocol (:func:`lifelong_part` of every arm, then :func:`lifelong_summary`)."""
    return lifelong_summary([lifelong_part(policy, hae, load_echo, out, cfg, alpha)], cfg)


def lifelong_arms(cfg: MemoryMattersConfig) -> tuple[str, ...]:
    return LIFELONG_FLAT_ARMS + LIFELONG_MEMORY_ARMS[: 2 if cfg.lifelong_corrections else 1]


def lifelong_part(policy: Any, hae: Any, load_echo: Callable[[str, Any], Any], out: Path,
                  cfg: MemoryMattersConfig, alpha: float | None, arms: Sequence[str] | None = None) -> dict[str, Any]:
    """The lifelong protocol's episodes for ``arms`` (default: every arm of :func:`lifelong_arms`).

    The robot attempts each configuration ``lifelong_trials`` times; after each round, its verified successes
    are committed to the bank and consolidated (the robot's idle time), so trial k can use the memories of
    trials 1..k-1. The bank starts empty: on trial 1 ECHO finds nothing and injects nothing. Vanilla and the
    short-term control run the same episodes: the flat lines.

    With ``cfg.lifelong_corrections`` a second ECHO arm, ``echo_corrections`` (its own bank, same weights),
    also gets an operator's correction after each failed attempt: one scripted-expert demonstration of that
    configuration (the benchmark's demo noise, seeded by trial and configuration), committed when verified,
    as a person would teleoperate the robot through a task it got wrong.

    Every episode is seeded by (trial, configuration) alone and the flat arms share nothing with the banks,
    so the arms can run in separate processes (the demo runs vanilla while the pathways train, the other
    arms after) with the same outcomes. Returns the raw part (outcomes per arm and trial, bank sizes) that
    :func:`lifelong_summary` combines; ``out/outcomes.json`` holds the outcomes."""
    from echo_vla.memory.store import MemoryBank

    from .pipeline import memory_entries, usable

    every = lifelong_arms(cfg)
    arms = tuple(every if arms is None else arms)
    unknown = [a for a in arms if a not in every]
    if unknown or not arms:
        raise ValueError(f"lifelong arms must be a non-empty subset of {', '.join(every)}, got {list(arms)}")
    if alpha is None and any(a in LIFELONG_MEMORY_ARMS for a in arms):
        raise ValueError("the ECHO arms of the lifelong protocol need alpha (the pathway they load)")
    names = {"echo": "bank", "echo_corrections": "bank_corrections"}
    banks = {a: MemoryBank.create(out / names[a], int(cfg.latent_dim) + 1, config=tree_config(cfg))
             for a in arms if a in LIFELONG_MEMORY_ARMS}
    start_entries = {name: len(b.tree) for name, b in banks.items()}
    makers: dict[str, Callable[[], Any]] = {"vanilla": lambda: None, "short_term": lambda: load_echo("short_term", None)}
    for name, b in banks.items():
        makers[name] = functools.partial(load_echo, f"echo_alpha{alpha:g}", b)
    outcomes: dict[str, list[list[bool]]] = {a: [[] for _ in range(cfg.lifelong_trials)] for a in arms}
    committed: dict[str, list[int]] = {name: [] for name in banks}
    corrected: list[int] = []
    configs: list[str] = []
    start = cfg.query == "episode_start"

    def commit(bank: Any, episodes: Sequence[Any]) -> int:
        good = usable(episodes)
        for ep in good:  # the online loop: pool, then commit after the consistency check
            bank.append_many(memory_entries(hae, [ep], policy.config.chunk_size, start=start))
            bank.commit(ep.episode_id)
        return len(good)

    try:
        envs_by_task = {t: _make_envs("lifelong", t, cfg.lifelong_configs) for t in cfg.tasks}
        try:
            variants = list(range(cfg.lifelong_configs))
            for trial in range(cfg.lifelong_trials):
                added = dict.fromkeys(banks, 0)
                fixes = 0
                for task, envs in envs_by_task.items():
                    if trial == 0:
                        configs += [config_id("lifelong", task, v) for v in variants]
                    for arm in arms:
                        eps, _ = _run_arm(policy, makers[arm](), "lifelong", task, variants, envs, draw=trial,
                                          cfg=cfg, record=arm in banks, suffix="trial")
                        outcomes[arm][trial] += [bool(e.success) for e in eps]
                        if arm in banks:
                            added[arm] += commit(banks[arm], eps)
                        if arm == "echo_corrections":
                            failed = [v for v, e in zip(variants, eps, strict=True) if not e.success]
                            demos = correction_demos(policy, task, failed, envs, trial, cfg)
                            added[arm] += commit(banks[arm], demos)
                            fixes += len(demos)
                for name, b in banks.items():
                    b.consolidate()  # idle time between rounds
                    committed[name].append(added[name])
                if "echo_corrections" in banks:
                    corrected.append(fixes)
        finally:
            for envs in envs_by_task.values():
                for env in envs:
                    env.close()
        final_entries = {name: len(b.tree) for name, b in banks.items()}
    finally:
        for b in banks.values():
            b.close()
    write_json(out / "outcomes.json", {"configs": configs, "arms": outcomes})
    return {"arms": list(arms), "configs": configs, "outcomes": outcomes, "committed_per_trial": committed,
            "corrections_per_trial": corrected, "start_entries": start_entries, "final_entries": final_entries}


def lifelong_summary(parts: Sequence[dict[str, Any]], cfg: MemoryMattersConfig) -> dict[str, Any]:
    """The ``lifelong`` summary from the parts of :func:`lifelong_part` that together ran every arm: success
    by trial with Wilson intervals, each memory arm's last-minus-first rise and its paired comparison with
    the flat arms over trials 2 on (McNemar on the same configurations and noise)."""
    outcomes: dict[str, list[list[bool]]] = {}
    merged: dict[str, dict[str, Any]] = {"committed_per_trial": {}, "start_entries": {}, "final_entries": {}}
    configs = parts[0]["configs"]
    for part in parts:
        if part["configs"] != configs:
            raise ValueError("lifelong parts ran different configurations: they cannot be paired")
        outcomes.update(part["outcomes"])
        for key in merged:
            merged[key].update(part[key])
    missing = [a for a in lifelong_arms(cfg) if a not in outcomes]
    if missing:
        raise ValueError(f"lifelong parts lack the arms {missing}")
    outcomes = {a: outcomes[a] for a in lifelong_arms(cfg)}
    summary: dict[str, Any] = {"arms": {}, "trials": cfg.lifelong_trials, "configs": len(configs),
                               "start_entries": merged["start_entries"]["echo"],
                               "final_entries": merged["final_entries"]["echo"],
                               "committed_per_trial": merged["committed_per_trial"]["echo"]}
    if "echo_corrections" in outcomes:
        fixes = next(p["corrections_per_trial"] for p in parts if "echo_corrections" in p["outcomes"])
        summary["corrections"] = {"verified_demos_per_trial": fixes,
                                  "committed_per_trial": merged["committed_per_trial"]["echo_corrections"],
                                  "final_entries": merged["final_entries"]["echo_corrections"]}
    for arm, rows in outcomes.items():
        rates = [rate_summary(r) for r in rows]
        summary["arms"][arm] = {"success_by_trial": [r["success_rate"] for r in rates],
                                "ci95_by_trial": [r["ci95"] for r in rates], "episodes": sum(len(r) for r in rows),
                                "episodes_per_trial": len(rows[0])}
    pooled = {a: [x for r in rows[1:] for x in r] for a, rows in outcomes.items()}
    for name in (a for a in outcomes if a in LIFELONG_MEMORY_ARMS):
        rise = paired_summary(outcomes[name][-1], outcomes[name][0], configs)
        summary[f"{name}_last_minus_first"] = {"diff": rise["diff"], "ci95": rise["diff_ci95"],
                                               **{k: rise[k] for k in ("wins", "losses", "p_value")}}
        key = "paired_trials_2_on" if name == "echo" else f"paired_trials_2_on_{name}"
        summary[key] = {f"{name}_vs_{a}": paired_summary(pooled[name], pooled[a]) for a in LIFELONG_FLAT_ARMS}
    return summary


def correction_demos(policy: Any, task: str, variants: Sequence[int], envs: Sequence[Any], trial: int,
                     cfg: MemoryMattersConfig) -> list[Any]:
    """One noisy scripted-expert demonstration of each lifelong configuration in ``variants`` (the operator's
    correction after a failed attempt), with the policy's hidden states along it; only verified successes."""
    from echo_vla.envs import expert_for
    from echo_vla.rollout import rollout

    out = []
    for v in variants:
        env = envs[v]
        actor = NoisyExpert(expert_for(env), cfg.demo_noise,
                            seed=zlib.crc32(f"correction/{task}/{v}/{trial}/{cfg.seed}".encode()))
        ep = rollout(env, actor, seed=7919 * (trial + 1) + v, init_state=v, max_steps=cfg.max_steps)
        ep.episode_id = f"{config_id('lifelong', task, v)}{SEP}fix{trial}"
        out.append(ep)
    return with_policy_hidden(policy, out)


def summary_markdown(mm: dict[str, Any]) -> str:
    """The result table of the memory-matters protocol, printed first by ``make demo``."""
    m = mm["memory_matters"]
    lines = [f"Memory that matters ({', '.join(m['tasks'])}; goal hidden; {m['configs_per_task']} unseen "
             f"configurations x {m['draws']} noise draws per task; alpha_0 = {m['alpha_0']:g}):", "",
             "| arm | success (%) | 95% CI | episodes | vs echo: wins / losses | p (McNemar) |",
             "|---|---|---|---|---|---|"]
    for arm, r in m["arms"].items():
        p = m["paired"].get(f"echo_vs_{arm}")
        cmp = f"{p['wins']} / {p['losses']} | {p['p_value']:.2g}" if p else "- | -"
        lines.append(f"| {arm} | {100 * r['success_rate']:.1f} | [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}] "
                     f"| {r['episodes']} | {cmp} |")
    if m.get("per_task"):
        arms = list(m["arms"])
        lines += ["", "Per task, success (%):", "", "| task | " + " | ".join(arms) + " |",
                  "|---|" + "---|" * len(arms)]
        for task, rows in m["per_task"].items():
            lines.append(f"| {task} | " + " | ".join(f"{100 * rows[a]['success_rate']:.1f}" for a in arms) + " |")
    life = mm["lifelong"]
    lines += ["", f"Lifelong ({life['configs']} configurations, {life['trials']} trials each, memory committed and "
                  "consolidated between trials): success by trial (%)", "",
              "| arm | " + " | ".join(f"trial {i + 1}" for i in range(life["trials"])) + " |",
              "|---|" + "---|" * life["trials"]]
    for arm, r in life["arms"].items():
        lines.append(f"| {arm} | " + " | ".join(f"{100 * x:.1f}" for x in r["success_by_trial"]) + " |")
    lines.append("")
    for arm, label in (("echo", "ECHO (its own successes)"),
                       ("echo_corrections", "ECHO with an operator's correction after each failure")):
        d = life.get(f"{arm}_last_minus_first")
        if d:
            lines.append(f"{label}, last - first trial: {100 * d['diff']:+.1f} points, 95% CI "
                         f"[{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], McNemar p = {d['p_value']:.2g}.")
    return "\n".join(lines) + "\n"


def load_outcomes(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


__all__ = ["MemoryMattersConfig", "run_memory_matters", "retrieval_precision", "information_gap", "run_lifelong",
           "summary_markdown", "NoisyExpert", "lifelong_part", "lifelong_summary", "config_id", "config_of_episode",
           "MM_TASKS", "ARMS", "ROLE_SEEDS"]
