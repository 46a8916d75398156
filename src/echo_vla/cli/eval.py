"""``echo-vla demo``, ``echo-vla eval`` and ``echo-vla ablate``: the paper's protocols from the command line."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(name="demo")(demo_cmd)
    app.command(name="eval")(eval_cmd)
    app.command(name="ablate")(ablate_cmd)
    app.command(name="compare")(compare_cmd)


def demo_cmd(
    out: Path | None = typer.Option(None, "--out", help="Run folder (stages are cached inside it); default "
                                    "runs/demo (Meta-World) or runs/demo_libero."),
    small: bool = typer.Option(False, "--small", help="A reduced size (a few episodes per stage) for smoke runs."),
    set_: list[str] = typer.Option([], "--set", metavar="FIELD=VALUE", help="Override a DemoConfig field: --set bc_steps=500 (repeatable)."),
    force: bool = typer.Option(False, "--force", help="Re-run every stage even if cached."),
    seed: int = typer.Option(0, "--seed", help="Seed of every stage."),
    env: str = typer.Option("metaworld", "--env", help="metaworld (the embedded default) or libero (LIBERO-Object "
                            "sources, LIBERO-10 targets, physics-only observations; docs/eval.md)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Run the whole ECHO pipeline end to end (the main job).

    demos -> BC policy -> rollouts -> HAE -> memory -> pathway -> ablation + cross-task, each stage cached
    in the run folder."""
    from echo_vla.eval.demo import DemoConfig, run_demo, summary_markdown

    try:
        base = DemoConfig.small(env) if small else DemoConfig(env=env)
        cfg = base.override([f"seed={seed}", *set_])
    except (ValueError, TypeError) as exc:
        raise typer.BadParameter(str(exc)) from None
    # one folder per simulator: a LIBERO run must not invalidate (and clear) the cached Meta-World stages
    out = out or Path("runs/demo" if cfg.env == "metaworld" else f"runs/demo_{cfg.env}")
    summary = run_demo(cfg, out, force=force, progress=not quiet, log=typer.echo)
    typer.echo("")
    typer.echo(summary_markdown(summary))
    typer.echo(f"Results: {out / 'summary.json'}, tables and figures under {out}/")


def eval_cmd(
    tasks: str = typer.Option(..., "--tasks", help="Comma-separated env specs and/or suite names, e.g. "
                              "metaworld:reach-v3,metaworld:push-v3 or libero_object,libero_10 (no spaces)."),
    policy: str = typer.Option(..., "--policy", help="TinyPi0 checkpoint folder (e.g. runs/demo/policy/policy), "
                               "lerobot:<repo-or-path> (pi0, pi0.5, SmolVLA; docs/lerobot.md) or ws://host:port."),
    variant: str | None = typer.Option(None, "--variant", help="vanilla | short_term | flat_knn | "
                                       "hyperbolic_knn | cone_tree | echo (default echo; not for ws://)."),
    hae: Path | None = typer.Option(None, "--hae", help="HAE checkpoint folder."),
    memory: Path | None = typer.Option(None, "--memory", help="Memory bank folder."),
    pathway: Path | None = typer.Option(None, "--pathway", help="Trained ECHO pathway folder."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Trials per task and seed (LIBERO official: 50)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Evaluation seeds (std is over seeds)."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Step limit (default: the suite's official)."),
    replan_every: int | None = typer.Option(None, "--replan-every", min=1, help="Actions executed per chunk "
                                            "(default 5; at most the policy's chunk size; not for ws://)."),
    alpha_0: float | None = typer.Option(None, "--alpha-0", help="Override the injection strength alpha_0."),
    object_slots: int = typer.Option(0, "--object-slots", min=0, help="LIBERO: append the goal objects' positions "
                                     "(this many slots, privileged) to the state, as `demo --env libero` "
                                     "policies expect (3); 0: the default 8-d state. TinyPi0 only."),
    init_offset: int = typer.Option(0, "--init-offset", min=0, help="LIBERO: trial i uses init state "
                                    "OFFSET + i (the demo's held-out states start at 35)."),
    camera: list[str] = typer.Option([], "--camera", metavar="CHECKPOINT_KEY=ENV_CAMERA", help="lerobot: map a checkpoint camera to an env camera "
                                     "(image | wrist_image) where the names do not match, e.g. "
                                     "--camera observation.images.cam0=image (repeatable)."),
    device: str | None = typer.Option(None, "--device", help="lerobot: torch device (default: the checkpoint's)."),
    batch: int = typer.Option(32, "--batch", min=1, help="Trials of one task stepped together (one policy call)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Simulator workers (the policy stays in this process "
                                "and batches across all of them); 1: every simulator in this process."),
    backend: str = typer.Option("auto", "--backend", help="auto (ray if installed, else local processes) | ray | "
                                "process | local."),
    ray_address: str | None = typer.Option(None, "--ray-address", help="A Ray cluster to run the simulator workers "
                                           "on (default: ray.init() on this machine)."),
    out: Path = typer.Option(Path("runs/eval"), "--out", help="Folder for results.json / results.md."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Evaluate one policy and ECHO variant.

    The standard protocol (trials per task and seed, paired initial states and noise); writes results.json
    and results.md."""
    from echo_vla.envs import expand_env_specs
    from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate
    from echo_vla.eval.results import markdown_table, write_json

    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    try:  # suite names expand to their tasks: --tasks libero_spatial,libero_object,libero_goal,libero_10
        task_list = expand_env_specs(tasks)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if policy.startswith(("ws://", "wss://")):
        given = {"--variant": variant, "--hae": hae, "--memory": memory, "--pathway": pathway, "--alpha-0": alpha_0,
                 "--replan-every": replan_every, "--camera": camera or None, "--device": device,
                 "--object-slots": object_slots or None, "--workers": None if workers == 1 else workers,
                 "--ray-address": ray_address}
        extra = [k for k, v in given.items() if v is not None]
        if extra:
            raise typer.BadParameter(f"{', '.join(extra)} do(es) not apply to a remote server (ws://): the server "
                                     "owns its policy, its ECHO and its replanning")
        result = _eval_external(policy, ",".join(task_list), episodes, seeds, max_steps, quiet, init_offset)
    else:
        variant = variant or "echo"
        if policy.startswith("lerobot:"):
            stack, protocol = _lerobot_stack(policy, variant, hae, memory, pathway, alpha_0, camera, device,
                                             object_slots, task_list, seed_list, episodes, max_steps,
                                             replan_every or 5, init_offset, batch, workers, backend, ray_address)
        else:
            from echo_vla.eval.stack import load_stack

            if camera or device:
                raise typer.BadParameter("--camera and --device apply to lerobot: policies only")
            try:
                protocol = ProtocolConfig(tasks=task_list, seeds=seed_list, episodes=episodes, max_steps=max_steps,
                                          replan_every=replan_every or 5, init_offset=init_offset, batch=batch,
                                          env_kwargs={"object_state": True, "object_slots": object_slots}
                                          if object_slots else {}, workers=workers, backend=backend,
                                          ray_address=ray_address)
                stack = load_stack(policy, variant=variant, hae=hae, memory=memory, pathway=pathway)
            except ValueError as exc:
                raise typer.BadParameter(str(exc)) from None
            if stack.echo is not None and alpha_0 is not None:
                stack.echo.injector.alpha_0 = float(alpha_0)
        try:
            # every episode is appended to episodes.jsonl as its block ends: a rerun resumes from there
            result = evaluate(VariantSpec(variant, stack.batch_policy), protocol, progress=not quiet,
                              episode_log=out / "episodes.jsonl")
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        finally:
            stack.close()
    from echo_vla.eval.episode_log import paired_markdown, paired_tables

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", [result.to_json()])
    tables = paired_tables([result])
    write_json(out / "table.json", tables)
    (out / "results.md").write_text(markdown_table([result]) + "\n" + paired_markdown(tables))
    typer.echo(markdown_table([result]))
    typer.echo(paired_markdown(tables))
    typer.echo(f"Written: {out / 'results.json'}, {out / 'table.json'}, {out / 'results.md'}"
               + ("" if policy.startswith(("ws://", "wss://")) else f", {out / 'episodes.jsonl'}"))


def parse_camera_map(items: list[str]) -> dict[str, str]:
    """``["observation.images.cam0=image", ...]`` -> ``{"observation.images.cam0": "image", ...}``."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise typer.BadParameter(f"--camera {item!r}: expected CHECKPOINT_KEY=ENV_CAMERA, e.g. "
                                     "observation.images.cam0=image")
        out[key.strip()] = value.strip()
    return out


def _lerobot_stack(policy, variant, hae, memory, pathway, alpha_0, camera, device, object_slots, task_list,
                   seed_list, episodes, max_steps, replan_every, init_offset, batch, workers=1, backend="auto",
                   ray_address=None):
    """The LeRobot stack and its protocol for `eval`; every problem is a BadParameter naming it."""
    from echo_vla.eval.lerobot import check_variant_inputs, load_lerobot_stack
    from echo_vla.eval.protocols import ProtocolConfig

    if object_slots:
        raise typer.BadParameter("--object-slots does not apply to lerobot: policies (it appends privileged "
                                 "object positions to the state, which a VLA checkpoint was not trained on)")
    cameras = parse_camera_map(camera)
    try:
        check_variant_inputs(variant, hae=hae, memory=memory, pathway=pathway, alpha_0=alpha_0)
        protocol = ProtocolConfig(tasks=task_list, seeds=seed_list, episodes=episodes, max_steps=max_steps,
                                  replan_every=replan_every, init_offset=init_offset, batch=batch,
                                  env_kwargs={"render": True}, workers=workers, backend=backend,
                                  ray_address=ray_address)
        stack = load_lerobot_stack(policy, variant=variant, hae=hae, memory=memory, pathway=pathway,
                                   alpha_0=alpha_0, cameras=cameras, device=device)
    except (ValueError, ImportError) as exc:  # ImportError: LeRobot missing (it needs Python >= 3.12)
        raise typer.BadParameter(str(exc)) from None
    chunk = int(stack.lerobot_policy.policy.config.chunk_size)
    if replan_every > chunk:
        stack.close()
        raise typer.BadParameter(f"--replan-every {replan_every} is more than the policy's chunk of {chunk} actions")
    return stack, protocol


def ablate_cmd(
    run: Path = typer.Option(Path("runs/demo"), "--run", help="A demo run folder (policy, hae, memory, pathway)."),
    tasks: str | None = typer.Option(None, "--tasks", help="Env specs (default: the run's source tasks)."),
    episodes: int = typer.Option(5, "--episodes", min=1, help="Trials per task and seed for every variant."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Evaluation seeds (the std is over seeds)."),
    out: Path | None = typer.Option(None, "--out", help="Folder for the table (default: RUN/ablate)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
    policy: str | None = typer.Option(None, "--policy", help="lerobot:<repo-or-path>: ablate a LeRobot checkpoint "
                                      "instead of a demo run (needs --hae, --memory, --pathways)."),
    hae: Path | None = typer.Option(None, "--hae", help="lerobot: HAE checkpoint folder."),
    memory: Path | None = typer.Option(None, "--memory", help="lerobot: the consolidated bank (flat_knn, "
                                       "hyperbolic_knn, echo)."),
    memory_inserted: Path | None = typer.Option(None, "--memory-inserted", help="lerobot: the insertion-only bank "
                                                "of the cone_tree variant (default: --memory)."),
    pathways: Path | None = typer.Option(None, "--pathways", help="lerobot: folder with one trained pathway per "
                                         "variant (PATHWAYS/<variant>, from `echo-vla lerobot train-pathway`)."),
    replan_every: int = typer.Option(5, "--replan-every", min=1, help="lerobot: actions executed per chunk."),
    init_offset: int = typer.Option(0, "--init-offset", min=0, help="lerobot: trial i uses init state OFFSET + i."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="lerobot: step limit (default: the suite's)."),
    device: str | None = typer.Option(None, "--device", help="lerobot: torch device."),
    workers: int = typer.Option(1, "--workers", min=1, help="lerobot: simulator workers (see `eval --help`)."),
    backend: str = typer.Option("auto", "--backend", help="lerobot: auto | ray | process | local (see `eval --help`)."),
    ray_address: str | None = typer.Option(None, "--ray-address", help="lerobot: a Ray cluster for the workers."),
) -> None:
    """Evaluate the six variants of Table 3 on the same episodes.

    One memory bank, retrieval budget, fusion and injection for all of them, from a demo run (or a LeRobot
    checkpoint with --policy)."""
    if policy is not None:
        if tasks is None or out is None:
            raise typer.BadParameter("ablate --policy needs --tasks and --out")
        _ablate_lerobot(policy, tasks, episodes, seeds, out, quiet, hae, memory, memory_inserted, pathways,
                        replan_every, init_offset, max_steps, device, workers, backend, ray_address)
        return
    from echo_vla.eval.demo import DemoConfig, load_summary
    from echo_vla.eval.protocols import VariantSpec, evaluate_all
    from echo_vla.eval.results import markdown_table, write_json
    from echo_vla.eval.rollouts import TinyPi0BatchPolicy
    from echo_vla.fusion import VARIANTS, EchoMemory
    from echo_vla.hae import load_hae
    from echo_vla.memory.store import MemoryBank
    from echo_vla.policies.tiny_pi0 import TinyPi0

    summary_file = run / "summary.json"
    if not summary_file.is_file():
        raise typer.BadParameter(f"{run} holds no finished demo run (summary.json missing); run `echo-vla demo` first")
    cfg = DemoConfig(**{k: tuple(v) if isinstance(v, list) else v
                        for k, v in load_summary(run)["config"].items()})
    prof = cfg.profile
    task_list = [t.strip() for t in tasks.split(",")] if tasks else [prof.spec(t) for t in cfg.source_tasks]
    protocol = prof.protocol(task_list, [int(s) for s in seeds.split(",")], episodes, cfg.max_steps,
                             cfg.replan_every)
    policy = TinyPi0.load(run / "policy" / "policy").eval()
    hae = load_hae(run / "hae" / "hae")
    banks = {n: MemoryBank.open(run / "memory" / n) for n in ("inserted", "consolidated")}
    specs = []
    try:
        for v in VARIANTS:
            if v == "vanilla":
                specs.append(VariantSpec(v, lambda s: TinyPi0BatchPolicy(policy, None, seed=s)))
            else:
                bank = banks["inserted" if v == "cone_tree" else "consolidated"]
                echo = EchoMemory.load(run / "pathway" / v, hae, memory=bank, consolidate_on_end=False)
                specs.append(VariantSpec(v, lambda s, e=echo: TinyPi0BatchPolicy(policy, e, seed=s)))
        results = evaluate_all(specs, protocol, progress=not quiet, log=typer.echo)
    finally:
        for b in banks.values():
            b.close()
    out = out or run / "ablate"
    write_json(out / "results.json", [r.to_json() for r in results])
    (out / "results.md").write_text(markdown_table(results, title="Ablation (Table 3 protocol)"))
    typer.echo(markdown_table(results, title="Ablation (Table 3 protocol)"))


def _eval_external(policy: str, tasks: str, episodes: int, seeds: str, max_steps: int | None, quiet: bool,
                   init_offset: int = 0):
    """Evaluate a remote openpi-compatible server (``ws://``), one episode at a time, with the same protocol
    and seeds as the batched path. (LeRobot checkpoints go through the batched path: ``_lerobot_stack``.)"""
    from tqdm import tqdm

    from echo_vla.envs import make_env
    from echo_vla.eval.protocols import ProtocolConfig
    from echo_vla.eval.results import EpisodeOutcome, aggregate
    from echo_vla.rollout import rollout

    protocol = ProtocolConfig(tasks=[t.strip() for t in tasks.split(",") if t.strip()],
                              seeds=[int(s) for s in seeds.split(",") if s.strip()], episodes=episodes,
                              max_steps=max_steps, init_offset=init_offset)
    from echo_vla.serve.client import RemotePolicy

    actor = RemotePolicy(policy)
    name = "remote"
    outcomes = []
    bar = tqdm(total=len(protocol.tasks) * len(protocol.seeds) * episodes, desc=f"eval {name}", disable=quiet)
    try:
        for task in protocol.tasks:
            render = task.startswith("libero:")  # VLA checkpoints see the cameras
            env = make_env(task, render=render)
            try:
                for seed in protocol.seeds:
                    for trial, env_seed in enumerate(protocol.env_seeds(task, seed)):
                        init = env_seed if task.startswith("libero:") else None
                        ep = rollout(env, actor, seed=env_seed, init_state=init, max_steps=max_steps,
                                     policy_name=name, privileged=False)
                        end = getattr(actor, "end_episode", None)
                        if end is not None:  # a server commits memories only of verified successes
                            end(bool(ep.success and ep.verified))
                        outcomes.append(EpisodeOutcome(name, task, seed, trial, bool(ep.success), ep.num_steps))
                        bar.update(1)
            finally:
                env.close()
    finally:
        close = getattr(actor, "close", None)
        if close is not None:
            close()
        bar.close()
    return aggregate(name, outcomes)


def _ablate_lerobot(policy, tasks, episodes, seeds, out, quiet, hae, memory, memory_inserted, pathways,
                    replan_every, init_offset, max_steps, device, workers, backend, ray_address) -> None:
    """Table 3 for a LeRobot checkpoint: every variant on the same episodes (one set of environments per
    task serves them all), per-episode JSONL (resumable), paired tables against vanilla."""
    from echo_vla.envs import expand_env_specs
    from echo_vla.eval.episode_log import paired_markdown, paired_tables
    from echo_vla.eval.lerobot import load_lerobot_stack
    from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate_all
    from echo_vla.eval.results import markdown_table, write_json
    from echo_vla.fusion import VARIANTS
    from echo_vla.memory.store import MemoryBank
    from echo_vla.policies.lerobot import load_lerobot_policy

    missing = [n for n, v in (("--hae", hae), ("--memory", memory), ("--pathways", pathways)) if v is None]
    if missing:
        raise typer.BadParameter(f"ablate --policy needs {', '.join(missing)}")
    absent = [v for v in VARIANTS[1:] if not (pathways / v / "echo.json").is_file()]
    if absent:
        raise typer.BadParameter(f"{pathways} has no trained pathway for {', '.join(absent)} "
                                 f"(expected {pathways}/<variant>/echo.json)")
    try:
        protocol = ProtocolConfig(tasks=expand_env_specs(tasks), seeds=[int(x) for x in seeds.split(",") if x.strip()],
                                  episodes=episodes, max_steps=max_steps, replan_every=replan_every,
                                  init_offset=init_offset, env_kwargs={"render": True}, workers=workers,
                                  backend=backend, ray_address=ray_address)
        lp = load_lerobot_policy(policy, device=device)
    except (ValueError, ImportError) as exc:
        raise typer.BadParameter(str(exc)) from None
    banks = {"consolidated": MemoryBank.open(memory)}
    if memory_inserted is not None:
        banks["inserted"] = MemoryBank.open(memory_inserted)
    stacks = []
    try:
        specs = []
        for v in VARIANTS:
            bank = None if v in ("vanilla", "short_term") else banks.get("inserted" if v == "cone_tree" else
                                                                          "consolidated", banks["consolidated"])
            extra = {} if v == "vanilla" else {"hae": hae, "pathway": pathways / v, "memory": bank}
            stack = load_lerobot_stack(lp, variant=v, **extra)
            stacks.append(stack)
            specs.append(VariantSpec(v, stack.batch_policy))
        results = evaluate_all(specs, protocol, progress=not quiet, log=typer.echo,
                               episode_log=out / "episodes.jsonl")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    finally:
        for st in stacks:
            st.close()
        for b in banks.values():
            b.close()
    tables = paired_tables(results, baseline="vanilla")
    write_json(out / "results.json", [r.to_json() for r in results])
    write_json(out / "table.json", tables)
    md = markdown_table(results, title="Ablation (Table 3 protocol)") + "\n" + paired_markdown(tables)
    (out / "results.md").write_text(md)
    typer.echo(md)


def compare_cmd(
    runs: list[Path] = typer.Argument(..., help="`eval` output folders (each with its episodes.jsonl)."),
    baseline: str | None = typer.Option(None, "--baseline", help="Variant the others are paired against "
                                        "(default: the first run's)."),
    out: Path | None = typer.Option(None, "--out", help="Folder for comparison.json / comparison.md."),
) -> None:
    """Compare `eval` runs episode by episode.

    Success with 95% Wilson CIs, exact McNemar p and the paired difference with its bootstrap 95% CI
    against the baseline; the runs must share their episodes."""
    import json

    from echo_vla.eval.episode_log import paired_markdown, paired_tables
    from echo_vla.eval.results import EpisodeOutcome, aggregate, write_json

    by_variant: dict[str, list[EpisodeOutcome]] = {}
    for run in runs:
        log = run / "episodes.jsonl"
        if not log.is_file():
            raise typer.BadParameter(f"{run} has no episodes.jsonl (not an `echo-vla eval` output folder)")
        for line in log.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                by_variant.setdefault(r["variant"], []).append(EpisodeOutcome(
                    r["variant"], r["task"], int(r["seed"]), int(r["trial"]), bool(r["success"]), int(r["steps"]),
                    int(r.get("lookups", 0))))
    try:
        tables = paired_tables([aggregate(v, o) for v, o in by_variant.items()], baseline=baseline)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    md = paired_markdown(tables, title="Paired comparison")
    typer.echo(md)
    if out is not None:
        write_json(out / "comparison.json", tables)
        (out / "comparison.md").write_text(md)
