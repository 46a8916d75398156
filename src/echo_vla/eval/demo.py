"""The main job: the whole ECHO pipeline end to end on a CPU (``echo-vla demo`` / ``make demo``).

Stages (each cached under ``run_dir/<stage>/`` and re-run only when its settings or an upstream stage change):

1. ``demos``      scripted-expert demonstrations on the source tasks (goal variants 0-24)
2. ``policy``     TinyPi0 trained on them by behaviour cloning (flow matching)
3. ``rollouts``   the policy rolled out on goal variants 25-34, with hidden states, sub-goal events from the
                  simulator oracle and its consistency check
4. ``hae``        the hyperbolic autoencoder trained on (instruction, sub-goal transition) pairs of the
                  verified successful rollouts
5. ``memory``     the memory banks built from those rollouts: one through insertion only (cone tree
                  ablation) and one consolidated (full ECHO)
6. ``pathway``    the memory pathway (alignment, gate, proj) trained per variant with the policy frozen
7. ``ablation``   the six variants of Table 3 evaluated on held-out goal variants 35-49 of the source tasks
8. ``cross_task`` vanilla vs ECHO on unseen target tasks with source-task memories only (Fig. 3 protocol)
9. ``figures``    the memory-tree figures of the consolidated bank

``summary.json`` holds per variant ``success_rate``, ``std``, ``episodes`` and the stage timings.

``DemoConfig(env="libero")`` (``echo-vla demo --env libero``) runs the same stages on LIBERO: LIBERO-Object
source tasks, the LIBERO-10 tasks the privileged controller solves as cross-task targets, physics-only
observations with the goal objects' positions appended to the state (``LiberoEnv(object_state=True)``), and
init states 0-24 / 25-34 / 35-49 in the roles of Meta-World's goal variants. See :data:`ENV_PROFILES`.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from echo_vla.fusion.config import VARIANTS

from .protocols import (
    MW_DEMO_VARIANTS,
    MW_EVAL_VARIANTS,
    MW_MEMORY_VARIANTS,
    ProtocolConfig,
    VariantSpec,
    evaluate_all,
)
from .results import markdown_table, write_json
from .stages import StageRunner

SOURCE_TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
                "button-press-topdown-v3", "window-open-v3")
TARGET_TASKS = ("drawer-open-v3", "door-close-v3", "lever-pull-v3")  # from ML10's test split
# LIBERO-Object tasks whose objects reappear in LIBERO-10 (alphabet soup, tomato sauce, butter) and that the
# privileged controller finishes in ~145 steps (salad dressing, bbq sauce, milk, orange juice take 190-215,
# ketchup over 200, cream cheese fails 2/3); the targets are the two LIBERO-10 tasks it solves 3/3: "put both the
# alphabet soup and the {tomato sauce, cream cheese box} in the basket", two picks in a scene never seen.
LIBERO_SOURCE_TASKS = ("libero_object:0", "libero_object:5", "libero_object:6")
LIBERO_TARGET_TASKS = ("libero_10:0", "libero_10:7")
LIBERO_OBJECT_SLOTS = 3  # LIBERO-10 tasks 0/7 name 3 goal objects (two items + the basket); Object tasks 2


@dataclass(frozen=True)
class EnvProfile:
    """What the demo needs to know about one simulator: task specs, disjoint init-state/goal-variant ranges
    for demos, memory rollouts and evaluation, observation options and the policy's dimensions."""

    name: str
    demo_states: range  # expert demonstrations (and behaviour cloning)
    memory_states: range  # policy rollouts that build memory
    eval_states: range  # held-out evaluation (never in memory)
    state_dim: int
    action_dim: int
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    batch: int = 32  # environments open at a time per task (LIBERO: ~0.5 GB each)

    def spec(self, task: str) -> str:
        return f"{self.name}:{task}"

    def protocol(self, tasks: list[str], seeds: Any, episodes: int, max_steps: int | None,
                 replan_every: int) -> ProtocolConfig:
        """The standard protocol on this profile's held-out states."""
        if self.name == "libero":
            return ProtocolConfig(tasks=tasks, seeds=seeds, episodes=episodes, max_steps=max_steps,
                                  replan_every=replan_every, batch=self.batch, init_offset=self.eval_states.start,
                                  env_kwargs=dict(self.env_kwargs))
        return ProtocolConfig(tasks=tasks, seeds=seeds, episodes=episodes, max_steps=max_steps,
                              replan_every=replan_every)


ENV_PROFILES: dict[str, EnvProfile] = {
    "metaworld": EnvProfile("metaworld", MW_DEMO_VARIANTS, MW_MEMORY_VARIANTS, MW_EVAL_VARIANTS, 39, 4),
    # LIBERO has 50 official init states per task: the same 0-24 / 25-34 / 35-49 split
    "libero": EnvProfile("libero", range(0, 25), range(25, 35), range(35, 50), 8 + 3 * LIBERO_OBJECT_SLOTS, 7,
                         {"object_state": True, "object_slots": LIBERO_OBJECT_SLOTS}, batch=3),
}

# Fields whose default depends on the environment (None in the signature = "this environment's default").
ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    # the fully observed negative control beside the memory-matters benchmark: sized so both finish in < 15 min
    # on 2 cores (it was 2,000 BC / 400 pathway steps and 3 seeds until 2026-12-22: 86.7% vanilla success, no
    # variant beyond noise; BENCHMARKS.md "The demo pipeline")
    "metaworld": {"source_tasks": SOURCE_TASKS, "target_tasks": TARGET_TASKS, "demos_per_task": 25,
                  "bc_steps": 1000, "rollouts_per_task": 10, "pathway_steps": 200, "eval_seeds": (0, 1),
                  "eval_episodes": 5, "cross_episodes": 5, "max_steps": 150, "memory_source": "rollouts",
                  "demo_noise": 0.0},
    # sized for < 30 min on 2 shared cores: LIBERO physics runs ~40-50 steps/s, a solved Object task takes
    # ~145 steps and a two-object LIBERO-10 task ~280 under the privileged controller
    "libero": {"source_tasks": LIBERO_SOURCE_TASKS, "target_tasks": LIBERO_TARGET_TASKS, "demos_per_task": 20,
               "bc_steps": 1500, "rollouts_per_task": 10, "pathway_steps": 300, "eval_seeds": (0, 1),
               "eval_episodes": 3, "cross_episodes": 2, "max_steps": 200, "cross_max_steps": 320,
               # an Object task has one goal predicate, so a rollout gives one memory: the verified expert
               # demos (re-encoded through the policy) join the verified successful rollouts
               "memory_source": "rollouts+demos",
               # 0.1 action units (~5 mm per step) keeps the controller's success >90% (0.2: ~67%)
               "demo_noise": 0.1},
}
MEMORY_SOURCES = ("rollouts", "rollouts+demos")


@dataclass
class DemoConfig:
    """Sizes of the embedded-default demo; every field can be overridden from the CLI (``--set key=value``).

    Fields left at None take the environment's default (:data:`ENV_DEFAULTS`); Meta-World's are the
    embedded default.
    """

    env: str = "metaworld"
    source_tasks: tuple[str, ...] | None = None
    target_tasks: tuple[str, ...] | None = None
    demos_per_task: int | None = None
    bc_steps: int | None = None
    bc_batch: int = 64
    rollouts_per_task: int | None = None
    hae_steps: int = 600
    latent_dim: int = 512
    hae_hidden: int = 256
    # keep latents out of the apex region r < asinh(2K) where every cone is a half-space (docs/hae.md)
    hae_min_radius: float = 0.5
    hae_norm_weight: float = 1.0
    pathway_steps: int | None = None
    # a demo bank holds ~100 memories: smaller leaves than the library default (512 / 64) give it a hierarchy
    tree_leaf_capacity: int = 32
    tree_min_split: int = 8
    k_ret: int = 4
    alpha_0: float = 0.03
    eval_seeds: tuple[int, ...] | None = None
    eval_episodes: int | None = None  # per task and seed
    cross_episodes: int | None = None
    max_steps: int | None = None
    cross_max_steps: int | None = None  # Meta-World: max_steps; LIBERO-10 targets need longer than the sources
    memory_source: str | None = None  # "rollouts" | "rollouts+demos" (see ENV_DEFAULTS)
    demo_noise: float | None = None  # LIBERO: DART noise std on executed demo actions (CorrectiveExpert)
    replan_every: int = 5
    variants: tuple[str, ...] = VARIANTS
    seed: int = 0
    figures: bool = True
    # the memory-matters benchmark (Meta-World only) runs first; the stages above are its negative control
    memory_matters: bool | None = None  # None: on for Meta-World
    mm_small: bool = False  # the reduced memory-matters size (with DemoConfig.small)
    mm_overrides: tuple[str, ...] = ()  # "field=value" for MemoryMattersConfig (--set mm.field=value)
    # run the memory-matters benchmark in a second process while this one runs the negative control (the two
    # share nothing; each is single-threaded, so two cores finish both in the time of the longer one)
    parallel: bool = True

    def __post_init__(self) -> None:
        if self.env not in ENV_PROFILES:
            raise ValueError(f"unknown env {self.env!r}; the demo runs on {' or '.join(ENV_PROFILES)}")
        for key, value in ENV_DEFAULTS[self.env].items():
            if getattr(self, key) is None:
                setattr(self, key, value)
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
        if self.memory_source not in MEMORY_SOURCES:
            raise ValueError(f"memory_source must be one of {', '.join(MEMORY_SOURCES)}, got {self.memory_source!r}")
        if self.demo_noise < 0 or (self.demo_noise > 0 and self.env != "libero"):
            raise ValueError(f"demo_noise must be >= 0 and is LIBERO-only (Meta-World's experts collect clean "
                             f"demos), got {self.demo_noise} for env={self.env!r}")
        prof = self.profile
        if self.demos_per_task > len(prof.demo_states) or self.rollouts_per_task > len(prof.memory_states):
            raise ValueError(f"demos_per_task <= {len(prof.demo_states)} and rollouts_per_task <= "
                             f"{len(prof.memory_states)} keep demo, memory and evaluation goals disjoint")
        if self.memory_matters is None:
            self.memory_matters = self.env == "metaworld"
        if self.memory_matters and self.env != "metaworld":
            raise ValueError("memory_matters runs on Meta-World only (the LIBERO demo has no hidden-goal variant)")
        if self.memory_matters:
            self.mm_config()  # validate the overrides now, not after the first stages ran
        if self.env == "libero" and max(self.eval_episodes, self.cross_episodes) > len(prof.eval_states):
            raise ValueError(f"eval_episodes and cross_episodes <= {len(prof.eval_states)}: LIBERO evaluates on "
                             f"the held-out init states {prof.eval_states.start}-{prof.eval_states.stop - 1}")

    @property
    def profile(self) -> EnvProfile:
        return ENV_PROFILES[self.env]

    def mm_config(self) -> Any:
        """The memory-matters benchmark's configuration (``mm_small`` and ``mm_overrides`` applied)."""
        from .memory_matters import MemoryMattersConfig

        base = MemoryMattersConfig.small() if self.mm_small else MemoryMattersConfig()
        return base.override([*self.mm_overrides, f"seed={self.seed}"])

    @classmethod
    def small(cls, env: str = "metaworld") -> DemoConfig:
        """A reduced size for the end-to-end tests (a few episodes per stage)."""
        if env == "libero":
            # a solved Object task takes ~145 steps: shorter limits would leave no successful demo
            return cls(env="libero", source_tasks=("libero_object:0",), target_tasks=("libero_10:0",),
                       demos_per_task=4, bc_steps=100, rollouts_per_task=2, hae_steps=40, latent_dim=32,
                       hae_hidden=32, pathway_steps=10, eval_seeds=(0, 1), eval_episodes=1, cross_episodes=1,
                       max_steps=160, cross_max_steps=40, figures=True)
        return cls(env=env, source_tasks=("reach-v3", "drawer-close-v3"), target_tasks=("drawer-open-v3",),
                   demos_per_task=6, bc_steps=150, rollouts_per_task=4, hae_steps=60, latent_dim=64,
                   hae_hidden=64, pathway_steps=20, eval_seeds=(0, 1), eval_episodes=2, cross_episodes=2,
                   max_steps=60, figures=True, mm_small=True)

    def override(self, pairs: list[str]) -> DemoConfig:
        """``["bc_steps=500", "source_tasks=reach-v3,push-v3"]`` -> a new config.

        ``env=...`` naming another environment starts from that environment's defaults (task names and sizes
        do not carry over between simulators); the other pairs then apply on top.
        """
        types = {f.name: f.type for f in fields(self)}
        base = self
        for pair in pairs:
            key, sep, raw = pair.partition("=")
            if key.strip() == "env" and sep and raw.strip() != self.env:
                base = DemoConfig(env=raw.strip(), memory_matters=False if raw.strip() != "metaworld" else None)
        values = asdict(base)
        mm = list(values["mm_overrides"])
        for pair in pairs:
            key, sep, raw = pair.partition("=")
            key = key.strip().replace("-", "_")
            if key.startswith("mm.") and sep:  # a MemoryMattersConfig field, validated in __post_init__
                mm.append(f"{key[3:]}={raw}")
                continue
            if key == "memory_matters" and sep:
                values[key] = raw.strip().lower() in ("1", "true", "yes", "on")
                continue
            if not sep or key not in types:
                raise ValueError(f"bad override {pair!r}: expected key=value with key one of {', '.join(types)}")
            cur = values[key]
            if key == "cross_max_steps":  # optional: "none" -> the environment's default
                values[key] = None if raw.strip().lower() in ("", "none") else int(raw)
            elif isinstance(cur, tuple):
                items = [s.strip() for s in raw.split(",") if s.strip()]
                values[key] = tuple(int(s) for s in items) if cur and isinstance(cur[0], int) else tuple(items)
            elif isinstance(cur, bool):
                values[key] = raw.strip().lower() in ("1", "true", "yes", "on")
            elif isinstance(cur, int):
                values[key] = int(raw)
            elif isinstance(cur, float):
                values[key] = float(raw)
            else:
                values[key] = raw.strip() if key == "env" else raw
        values["mm_overrides"] = tuple(mm)
        return DemoConfig(**values)


def rotation_log(r: Any) -> Any:
    """Axis-angle vector of a rotation matrix (the SO(3) log map), ``theta * axis`` with
    ``theta = arccos((tr R - 1) / 2)`` and ``axis = vee(R - R^T) / (2 sin theta)``; zero for tiny angles.
    Meant for small corrections (``theta`` well below pi, where the axis is ill-conditioned)."""
    import numpy as np

    r = np.asarray(r, dtype=np.float64)
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-9:
        return np.zeros(3)
    vee = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return theta * vee / (2.0 * np.sin(theta))


class CorrectiveExpert:
    """The LIBERO scripted controller as a demonstrator for behaviour cloning (DART-style collection).

    * Orientation hold: the controller sends zero rotation deltas (OSC_POSE then keeps whatever orientation
      the hand has), so its demos never show how to undo a rotation. The label adds a proportional rotation
      command back to the hand's orientation at episode start, ``a_rot = clip(k * log(R_0 R_t^T) / 0.5)``
      (world-frame axis-angle; OSC maps a unit rotation action to 0.5 rad). On a clean run it is ~0.
    * Noise: the environment executes the label plus Gaussian noise (``std`` on the position deltas,
      ``rot_std`` on the rotation deltas), while ``labels`` keeps the clean actions that BC imitates.

    LIBERO's official init states differ by millimetres, so clean demos trace one thin tube of states; a
    cloned policy whose small errors (e.g. flow-matching noise on the rotation dimensions) drift it off that
    tube has never seen a correction. The noise shows it the controller's recoveries.
    """

    ROT_SCALE = 0.5  # rad per unit rotation action (robosuite OSC_POSE default output range)

    def __init__(self, expert: Any, std: float, seed: int, *, rot_std: float | None = None,
                 rot_gain: float = 0.5) -> None:
        import numpy as np

        if std < 0 or (rot_std is not None and rot_std < 0):
            raise ValueError(f"demo_noise must be >= 0, got {std}")
        self.expert, self.std = expert, float(std)
        self.rot_std = float(std / 2 if rot_std is None else rot_std)
        self.rot_gain = float(rot_gain)
        self.rng = np.random.default_rng(seed)
        self.labels: list[Any] = []
        self.name = getattr(expert, "name", "expert")
        self._r0: Any = None

    def _hand(self) -> Any:
        raw = self.expert.env.raw
        return raw.sim.data.site_xmat[raw.robots[0].eef_site_id].reshape(3, 3).copy()

    def reset(self, instruction: str) -> None:
        self.labels = []
        self.expert.reset(instruction)
        self._r0 = self._hand()

    def __call__(self, obs: dict[str, Any]) -> Any:
        import numpy as np

        label = np.asarray(self.expert(obs), dtype=np.float32).copy()
        err = rotation_log(self._r0 @ self._hand().T)
        label[3:6] = np.clip(self.rot_gain * err / self.ROT_SCALE, -1.0, 1.0)
        self.labels.append(label.copy())
        noisy = label.copy()
        noisy[:3] += self.rng.normal(0.0, self.std, 3).astype(np.float32)
        noisy[3:6] += self.rng.normal(0.0, self.rot_std, 3).astype(np.float32)
        return noisy


def _collect_demos(prof: EnvProfile, specs: list[str], n: int, out: Path, *, max_steps: int,
                   progress: bool, noise: float = 0.0, seed: int = 0) -> dict[str, Any]:
    """Scripted-expert demonstrations on ``prof.demo_states`` (LIBERO: init state i for demo i), written as
    episodes; for environments that need ``prof.env_kwargs`` (the generic collector builds plain ones).
    ``noise > 0`` executes noisy actions and stores the clean labels (:class:`CorrectiveExpert`)."""
    import numpy as np
    from tqdm import tqdm

    from echo_vla.envs import EpisodeWriter, expert_for, make_env
    from echo_vla.rollout import rollout

    writer = EpisodeWriter(out)
    tasks: dict[str, Any] = {}
    bar = tqdm(total=len(specs) * n, desc="collect", unit="ep", disable=not progress)
    for k, spec in enumerate(specs):
        env = make_env(spec, **prof.env_kwargs)
        try:
            expert = expert_for(env)
            actor = CorrectiveExpert(expert, noise, 1000 * seed + k) if noise > 0 else expert
            succ = 0
            for i in prof.demo_states[:n]:
                ep = rollout(env, actor, seed=i, init_state=i, max_steps=max_steps)
                if noise > 0:
                    ep.action = np.stack(actor.labels).astype(np.float32)
                    ep.meta["demo_noise"] = noise
                ep.episode_id = f"{spec.replace(':', '-')}-seed{i}"
                writer.write(ep)
                succ += ep.success
                bar.update(1)
                bar.set_postfix(task=spec.split(":", 1)[-1], success=f"{succ}/{i - prof.demo_states.start + 1}")
            tasks[spec] = {"success_rate": succ / max(n, 1)}
        finally:
            env.close()
    bar.close()
    return {"tasks": tasks}


def run_demo(config: DemoConfig | None = None, run_dir: str | Path = "runs/demo", *, force: bool = False,
             progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the demo pipeline; returns the summary also written to ``run_dir/summary.json``."""
    cfg = config or DemoConfig()
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(1)  # a tiny policy is overhead-bound: one thread is fastest and steadiest
    run_dir = Path(run_dir)
    runner = StageRunner(run_dir, force=force, log=log)
    t_start = time.perf_counter()

    # 0. memory that matters: the partially observable benchmark, first; everything below is its negative
    #    control (fully observed: memory is not expected to help there)
    mm_summary: dict[str, Any] | None = None
    mm_future = None
    pool = None
    if cfg.memory_matters:
        from .memory_matters import run_memory_matters

        if cfg.parallel:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            log("== memory that matters (goal hidden from the policy): in a second process ==")
            pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
            mm_future = pool.submit(_memory_matters_worker, cfg.mm_config(), str(run_dir / "memory_matters"), force)
        else:
            log("== memory that matters (goal hidden from the policy) ==")
            mm_summary = run_memory_matters(cfg.mm_config(), run_dir / "memory_matters", force=force,
                                            progress=progress, log=log)
        log("== negative control: the fully observed benchmark (Table 3 variants, cross-task) ==")
    try:
        summary = _run_control(_Control(cfg, runner, progress, log), t_start)
    finally:
        if mm_future is not None:
            if mm_future.exception() is None:
                mm_summary = mm_future.result()
            pool.shutdown()
    if mm_future is not None and mm_future.exception() is not None:
        raise RuntimeError("the memory-matters benchmark failed in its worker process") from mm_future.exception()
    if mm_summary is not None:
        for key in ("memory_matters", "lifelong", "retrieval_precision", "alpha_sweep"):
            summary[key] = mm_summary[key]
        summary["memory_matters_stages"] = mm_summary["stages"]
        summary["wall_s"] = round(time.perf_counter() - t_start, 1)
    write_json(run_dir / "summary.json", summary)
    (run_dir / "summary.md").write_text(summary_markdown(summary))
    if cfg.figures:  # the result figures (CIs, memory matters, lifelong, precision, alpha sweep) and report.html
        from echo_vla.viz.report import write_demo_figures

        write_demo_figures(run_dir, summary)
    return summary


def _memory_matters_worker(mm_cfg: Any, run_dir: str, force: bool) -> dict[str, Any]:
    """The memory-matters benchmark in a spawned process (one torch thread, prefixed log lines), its side stages
    in a third (``run_memory_matters(side_process=True)``)."""
    from .memory_matters import run_memory_matters

    torch.set_num_threads(1)
    return run_memory_matters(mm_cfg, run_dir, force=force, progress=False, side_process=True,
                              log=lambda line: print(f"[memory matters] {line}", flush=True))


# ----------------------------------------------------------------------------- the fully observed pipeline
@dataclass
class _Control:
    """What the stages of the fully observed pipeline share: the settings, the stage runner, the output."""

    cfg: DemoConfig
    runner: StageRunner
    progress: bool
    log: Callable[[str], None]

    @property
    def prof(self) -> EnvProfile:
        return self.cfg.profile

    @property
    def libero(self) -> bool:
        return self.cfg.env == "libero"

    @property
    def src(self) -> list[str]:
        return [self.prof.spec(t) for t in self.cfg.source_tasks]

    @property
    def tgt(self) -> list[str]:
        return [self.prof.spec(t) for t in self.cfg.target_tasks]

    @property
    def obs_key(self) -> dict[str, Any]:
        """LIBERO stages record their observation options so a change re-runs them (Meta-World keys unchanged)."""
        return {"env_kwargs": self.prof.env_kwargs} if self.libero else {}

    @property
    def mem_key(self) -> dict[str, Any]:
        return {"memory_source": self.cfg.memory_source} if self.cfg.memory_source != "rollouts" else {}

    def episodes(self, stage: str) -> list[Any]:
        from echo_vla.envs import read_episodes

        return list(read_episodes(self.runner.dir(stage) / "episodes"))

    def open_bank(self, variant: str) -> Any:
        """The bank a variant reads: insertion only for the cone-tree ablation, else the consolidated one."""
        from echo_vla.memory.store import MemoryBank

        return MemoryBank.open(self.runner.dir("memory") / ("inserted" if variant == "cone_tree" else "consolidated"))


def _run_control(c: _Control, t_start: float) -> dict[str, Any]:
    """The fully observed pipeline (stages 1-9), each stage cached by the runner; returns its summary."""
    cfg, runner = c.cfg, c.runner
    demo_key = ({**c.obs_key, "noise": cfg.demo_noise, "seed": cfg.seed, "labels": "orientation-hold"}
                if c.libero else {})
    runner.run("demos", {"tasks": c.src, "n": cfg.demos_per_task, "max_steps": cfg.max_steps, **demo_key},
               lambda d: _demos_stage(c, d))
    runner.run("policy", {"steps": cfg.bc_steps, "batch": cfg.bc_batch, "seed": cfg.seed},
               lambda d: _policy_stage(c, d), after=("demos",))
    policy = _load_policy(runner.dir("policy") / "policy")

    # LIBERO's oracle verifies from per-step signals, which rollouts record since this key was added
    roll_key = {"signals": True} if c.libero else {}
    runner.run("rollouts", {"n": cfg.rollouts_per_task, "replan": cfg.replan_every, "max_steps": cfg.max_steps,
                            **roll_key}, lambda d: _rollouts_stage(c, policy, d), after=("policy",))
    runner.run("hae", {"steps": cfg.hae_steps, "latent": cfg.latent_dim, "hidden": cfg.hae_hidden,
                       "min_radius": cfg.hae_min_radius, "norm_weight": cfg.hae_norm_weight, **c.mem_key},
               lambda d: _hae_stage(c, policy, d), after=("rollouts",))
    from echo_vla.hae import load_hae

    hae = load_hae(runner.dir("hae") / "hae")
    runner.run("memory", {"leaf_capacity": cfg.tree_leaf_capacity, "min_split": cfg.tree_min_split, **c.mem_key},
               lambda d: _memory_stage(c, policy, hae, d), after=("hae",))
    trained = [v for v in cfg.variants if v != "vanilla"]
    runner.run("pathway", {"steps": cfg.pathway_steps, "variants": trained, "k": cfg.k_ret, "alpha": cfg.alpha_0},
               lambda d: _pathway_stage(c, policy, hae, trained, d), after=("memory",))

    runner.run("ablation", {"tasks": c.src, "seeds": cfg.eval_seeds, "n": cfg.eval_episodes,
                            "variants": cfg.variants, "max_steps": cfg.max_steps, "replan": cfg.replan_every,
                            **c.obs_key},
               lambda d: _eval_stage(c, policy, hae, d, c.src, cfg.variants, cfg.eval_episodes, cfg.max_steps),
               after=("pathway",))
    cross_variants = tuple(v for v in ("vanilla", "echo") if v in cfg.variants)
    cross_steps = cfg.cross_max_steps or cfg.max_steps
    runner.run("cross_task", {"tasks": c.tgt, "seeds": cfg.eval_seeds, "n": cfg.cross_episodes,
                              "variants": cross_variants, "max_steps": cross_steps, **c.obs_key},
               lambda d: _eval_stage(c, policy, hae, d, c.tgt, cross_variants, cfg.cross_episodes, cross_steps),
               after=("pathway",))
    if cfg.figures:
        runner.run("figures", {"viz": 2}, lambda d: _figures_stage(c, d), after=("ablation",))
    return _summary(cfg, runner, time.perf_counter() - t_start)


def _demos_stage(c: _Control, d: Path) -> dict[str, Any]:
    """1. Scripted-expert demonstrations on the source tasks."""
    cfg = c.cfg
    if c.libero:
        return _collect_demos(c.prof, c.src, cfg.demos_per_task, d / "episodes", max_steps=cfg.max_steps,
                              progress=c.progress, noise=cfg.demo_noise, seed=cfg.seed)
    from echo_vla.rollout import collect

    s = collect(c.src, cfg.demos_per_task, d / "episodes", seed=MW_DEMO_VARIANTS.start, progress=c.progress,
                max_steps=cfg.max_steps)
    return {"tasks": {k: {"success_rate": v.get("success_rate")} for k, v in s["tasks"].items()}}


def _policy_stage(c: _Control, d: Path) -> dict[str, Any]:
    """2. TinyPi0 by behaviour cloning of the successful demonstrations."""
    from echo_vla.policies.tiny_pi0 import PolicyTrainConfig, TinyPi0, train_policy

    cfg = c.cfg
    eps = [e for e in c.episodes("demos") if e.success]
    if not eps:
        raise RuntimeError("no successful expert demonstration to train the policy on")
    policy = (TinyPi0.from_config(state_dim=c.prof.state_dim, action_dim=c.prof.action_dim) if c.libero
              else TinyPi0.from_config())
    hist = train_policy(policy, eps, PolicyTrainConfig(steps=cfg.bc_steps, batch_size=cfg.bc_batch,
                                                       seed=cfg.seed, progress=c.progress))
    policy.save(d / "policy")
    write_json(d / "history.json", hist)
    return {"episodes": len(eps), "final_val_loss": hist["val_loss"][-1] if hist["val_loss"] else None}


def _rollouts_stage(c: _Control, policy: Any, d: Path) -> dict[str, Any]:
    """3. Policy rollouts with hidden states, sub-goal events and the consistency check."""
    from echo_vla.envs import EpisodeWriter, make_env

    from .rollouts import TinyPi0BatchPolicy, run_batch

    cfg, prof = c.cfg, c.prof
    writer = EpisodeWriter(d / "episodes")
    bp = TinyPi0BatchPolicy(policy, seed=cfg.seed)
    per_task = {}
    for spec in c.src:
        seeds = list(range(prof.memory_states.start, prof.memory_states.start + cfg.rollouts_per_task))
        if c.libero:  # a few environments at a time (memory), reset for every block
            envs = [make_env(spec, **prof.env_kwargs) for _ in range(min(prof.batch, len(seeds)))]
            try:
                episodes = []
                for i in range(0, len(seeds), prof.batch):
                    block = seeds[i: i + prof.batch]
                    episodes += run_batch(spec, block, bp, replan_every=cfg.replan_every,
                                          max_steps=cfg.max_steps, record=True, policy_name="tiny_pi0",
                                          envs=envs[: len(block)], init_states=block).episodes
            finally:
                for env in envs:
                    env.close()
        else:
            episodes = run_batch(spec, seeds, bp, replan_every=cfg.replan_every, max_steps=cfg.max_steps,
                                 record=True, policy_name="tiny_pi0").episodes
        for ep, s in zip(episodes, seeds, strict=True):
            ep.episode_id = f"{spec.replace(':', '-')}-seed{s}"
            writer.write(ep)
        per_task[spec] = {"success_rate": sum(e.success for e in episodes) / len(episodes),
                          "verified": sum(bool(e.verified) for e in episodes)}
        c.log(f"  {spec:<38} success {per_task[spec]['success_rate']:.2f} verified {per_task[spec]['verified']}")
    return {"tasks": per_task}


def _memory_episodes(c: _Control, policy: Any) -> list[Any]:
    """The episodes memory is built from: the usable rollouts, plus the verified demos with
    ``memory_source="rollouts+demos"``."""
    from .memory_matters import with_policy_hidden
    from .pipeline import usable

    eps = usable(c.episodes("rollouts"))
    if c.cfg.memory_source == "rollouts+demos":
        eps += with_policy_hidden(policy, c.episodes("demos"))
    return eps


def _hae_stage(c: _Control, policy: Any, d: Path) -> dict[str, Any]:
    """4. The hyperbolic autoencoder on the (instruction, sub-goal transition) pairs of the memory episodes."""
    from echo_vla.hae import HAEConfig, PairDataset

    from .pipeline import fit_hae, hae_episodes

    cfg = c.cfg
    eps = _memory_episodes(c, policy)
    if not eps:
        raise RuntimeError("no verified successful rollouts: the policy solved nothing; raise bc_steps")
    pairs = PairDataset.from_episodes(hae_episodes(eps))
    hae_cfg = HAEConfig(max_steps=cfg.hae_steps, seed=cfg.seed, progress=c.progress,
                        norm_min_radius=cfg.hae_min_radius, norm_weight=cfg.hae_norm_weight)
    metrics = fit_hae(pairs, policy.config.width, hae_cfg, d / "hae", d / "history.json",
                      latent_dim=cfg.latent_dim, hidden_dim=cfg.hae_hidden)
    return {"pairs": len(pairs), "episodes": len(eps), "metrics": metrics}


def _memory_stage(c: _Control, policy: Any, hae: Any, d: Path) -> dict[str, Any]:
    """5. The banks: one through insertion only (cone-tree ablation), one consolidated (full ECHO)."""
    from echo_vla.memory import ConeTreeConfig

    from .pipeline import build_bank, memory_entries

    cfg = c.cfg
    entries = memory_entries(hae, _memory_episodes(c, policy), policy.config.chunk_size)
    tree_cfg = ConeTreeConfig(leaf_capacity=cfg.tree_leaf_capacity, min_split_size=cfg.tree_min_split, seed=cfg.seed)
    out = {}
    for name, consolidate in (("inserted", False), ("consolidated", True)):
        bank = build_bank(d / name, entries, consolidate=consolidate, config=tree_cfg)
        out[name] = {**bank.tree.stats(), "entries": len(bank.tree)}
        bank.close()
    return out


def _pathway_stage(c: _Control, policy: Any, hae: Any, trained: list[str], d: Path) -> dict[str, Any]:
    """6. The memory pathway (alignment, gate, proj) per variant, with the policy frozen."""
    from echo_vla.training import PathwayTrainConfig, train_memory_pathway

    cfg = c.cfg
    demos_eps = [e for e in c.episodes("demos") if e.success]
    out = {}
    for v in trained:
        bank = c.open_bank(v)
        try:
            echo = _make_echo(hae, policy, bank, v, cfg)
            hist = train_memory_pathway(echo, policy, demos_eps, PathwayTrainConfig(
                steps=cfg.pathway_steps, seed=cfg.seed, progress=c.progress, stride=cfg.replan_every))
            echo.save(d / v)
            write_json(d / v / "history.json", hist)
            out[v] = {"val_loss": hist["val_loss"][-1], "base_val_loss": hist["base_val_loss"]}
            c.log(f"  {v:<15} pathway val loss {out[v]['val_loss']:.4f} (frozen base {out[v]['base_val_loss']:.4f})")
        finally:
            bank.close()
    return out


def _variant_specs(c: _Control, policy: Any, hae: Any,
                   names: tuple[str, ...]) -> tuple[list[VariantSpec], dict[str, Any]]:
    """The evaluated variants with their trained pathways, and the banks they opened (close them after)."""
    from echo_vla.fusion import EchoMemory

    from .rollouts import TinyPi0BatchPolicy

    specs, banks = [], {}
    for v in names:
        if v == "vanilla":
            specs.append(VariantSpec(v, lambda s: TinyPi0BatchPolicy(policy, None, seed=s)))
            continue
        name = "inserted" if v == "cone_tree" else "consolidated"
        if name not in banks:  # a bank may be open once per process: the variants share it
            banks[name] = c.open_bank(v)
        echo = EchoMemory.load(c.runner.dir("pathway") / v, hae, memory=banks[name])
        echo.config.consolidate_on_end = False  # banks are read-only while evaluating
        specs.append(VariantSpec(v, lambda s, e=echo, v=v: TinyPi0BatchPolicy(policy, e, seed=s,
                                                                             record_traces=v == "echo")))
    return specs, banks


def _eval_stage(c: _Control, policy: Any, hae: Any, d: Path, tasks: list[str], names: tuple[str, ...],
                episodes: int, max_steps: int) -> dict[str, Any]:
    """7-8. The variants on ``tasks``: the ablation on held-out source goals, or cross-task on the targets."""
    from .traces import write_traces

    cfg = c.cfg
    protocol = c.prof.protocol(tasks, cfg.eval_seeds, episodes, max_steps, cfg.replan_every)
    specs, banks = _variant_specs(c, policy, hae, names)
    raw: dict[str, list[dict[str, Any]]] = {"echo": []}
    try:
        results = evaluate_all(specs, protocol, progress=c.progress, log=c.log, traces=raw)
        if raw["echo"]:
            write_traces(d / "traces.jsonl", raw["echo"], banks["consolidated"].tree)
    finally:
        for b in banks.values():
            b.close()
    write_json(d / "results.json", [r.to_json() for r in results])
    (d / "results.md").write_text(markdown_table(results))
    return {r.variant: {k: v for k, v in r.to_json(with_outcomes=False).items()} for r in results}


def _figures_stage(c: _Control, d: Path) -> dict[str, Any]:
    """9. The memory-tree figures of the consolidated bank."""
    from echo_vla.viz.adapter import snapshot_from_tree
    from echo_vla.viz.report import render_figures

    bank = c.open_bank("echo")
    try:
        info = render_figures(snapshot_from_tree(bank.tree), d, run=c.runner.dir("ablation"))
    finally:
        bank.close()
    return {"files": info.get("files", {}), "skipped": info.get("skipped", {})}


def _load_policy(path: Path):
    from echo_vla.policies.tiny_pi0 import TinyPi0

    return TinyPi0.load(path).eval()


def _make_echo(hae: Any, policy: Any, bank: Any, variant: str, cfg: DemoConfig):
    from echo_vla.fusion import EchoConfig, EchoMemory

    ec = EchoConfig(variant=variant, k_ret=cfg.k_ret, alpha_0=cfg.alpha_0, latent_dim=cfg.latent_dim,
                    consolidate_on_end=False)
    return EchoMemory(hae, policy.config.expert_width, memory=bank, config=ec)


def _summary(cfg: DemoConfig, runner: StageRunner, wall: float) -> dict[str, Any]:
    ab = runner.records["ablation"].summary
    cross = runner.records["cross_task"].summary
    return {
        "config": asdict(cfg),
        "variants": {v: _summary_row(ab[v]) for v in cfg.variants if v in ab},
        "cross_task": {v: _summary_row(cross[v]) for v in cross},
        "stages": runner.timings(),
        "rollouts": runner.records["rollouts"].summary,
        "memory": runner.records["memory"].summary,
        "pathway": runner.records["pathway"].summary,
        "hae": runner.records["hae"].summary,
        "wall_s": round(wall, 1),
        "machine": {"platform": platform.platform(), "processor": _cpu_name(), "torch": torch.__version__,
                    "threads": torch.get_num_threads()},
        "date": time.strftime("%Y-%m-%d"),
    }


def _summary_row(r: dict[str, Any]) -> dict[str, Any]:
    """A variant's evaluation record as ``summary.json`` keeps it, with its 95% interval."""
    keep = ("success_rate", "std", "episodes", "per_task", "mean_steps")
    return {**{k: r[k] for k in keep}, "ci95": list(_ci(r))}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def summary_markdown(summary: dict[str, Any]) -> str:
    """The tables ``make demo`` prints: the memory-matters arms and lifelong curve first (when run), then the
    fully observed negative control (every variant's success with its 95% CI, std and episode count)."""
    lines: list[str] = []
    if "memory_matters" in summary:
        from .memory_matters import summary_markdown as mm_markdown

        lines += [mm_markdown(summary).rstrip(), "",
                  "Negative control: the fully observed benchmark (the policy sees the goal; memory is not "
                  "expected to help):", ""]
    lines += _variant_table(summary["variants"])
    lines += ["", "Cross-task (memory from source tasks only, unseen target tasks):", ""]
    lines += _variant_table(summary["cross_task"])
    stages = ", ".join(f"{k} {v['seconds']:.0f}s{' (cached)' if v['cached'] else ''}" for k, v in summary["stages"].items())
    lines += ["", f"Stages: {stages}. Total {summary['wall_s']:.0f} s on {summary['machine']['processor']}."]
    return "\n".join(lines) + "\n"


def _variant_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown lines: per variant its success with the 95% CI, std and episode count."""
    lines = ["| variant | success (%) | 95% CI | std (%) | episodes |", "|---|---|---|---|---|"]
    for v, r in rows.items():
        lo, hi = _ci(r)
        lines.append(f"| {v} | {100 * r['success_rate']:.1f} | [{100 * lo:.1f}, {100 * hi:.1f}] | {100 * r['std']:.1f} "
                     f"| {r['episodes']} |")
    return lines


def _ci(r: dict[str, Any]) -> tuple[float, float]:
    """95% Wilson interval of a variant row (from its success rate and episode count)."""
    from .stats import wilson_interval

    n = int(r["episodes"])
    return wilson_interval(int(round(r["success_rate"] * n)), n)


def load_summary(run_dir: str | Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "summary.json").read_text())


__all__ = ["DemoConfig", "EnvProfile", "ENV_PROFILES", "run_demo", "summary_markdown", "load_summary"]
