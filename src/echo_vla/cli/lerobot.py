"""`echo-vla lerobot rollouts | hae-pairs | build-memory | train-pathway`: ECHO for a LeRobot pi0 / pi0.5 /
SmolVLA checkpoint, from its own rollouts to a trained pathway (docs/lerobot.md). Needs LeRobot (Python 3.12)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

lerobot_app = typer.Typer(help="ECHO on LeRobot pi0 / pi0.5 / SmolVLA (docs/lerobot.md).",
                          no_args_is_help=True, rich_markup_mode=None)


def register(app: typer.Typer) -> None:
    app.add_typer(lerobot_app, name="lerobot")


def _fail(command: str, exc: Exception) -> None:
    typer.echo(f"echo-vla lerobot {command}: error: {exc}", err=True)
    raise typer.Exit(code=1)


def _load(policy: str, device: str | None):
    from echo_vla.policies.lerobot import load_lerobot_policy

    if not policy.startswith("lerobot:"):
        raise typer.BadParameter(f"--policy {policy!r}: expected lerobot:<repo-or-path>")
    try:
        return load_lerobot_policy(policy, device=device)
    except (ValueError, ImportError) as exc:  # ImportError: LeRobot missing (it needs Python >= 3.12)
        raise typer.BadParameter(str(exc)) from None


@lerobot_app.command("rollouts")
def rollouts_cmd(
    policy: str = typer.Option(..., "--policy", help="lerobot:<repo-or-path>."),
    tasks: str = typer.Option(..., "--tasks", help="Comma-separated env specs, e.g. libero:libero_object:0,..."),
    out: Path = typer.Option(..., "--out", help="Episode folder to write (hidden states, events, verdicts)."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Episodes per task (init states OFFSET..)."),
    init_offset: int = typer.Option(0, "--init-offset", min=0, help="LIBERO: episode i uses init state OFFSET + i."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Step limit (default: the suite's official)."),
    replan_every: int = typer.Option(5, "--replan-every", min=1, help="Actions executed per chunk."),
    judge: str = typer.Option("oracle", "--judge", help="oracle | gripper | vlm: marks the sub-goal transitions."),
    seed: int = typer.Option(0, "--seed", help="Seed of the policy noise."),
    camera: list[str] = typer.Option([], "--camera", metavar="CHECKPOINT_KEY=ENV_CAMERA",
                               help="Map a checkpoint camera to an env camera (see `eval --help`)."),
    device: str | None = typer.Option(None, "--device", help="Torch device (default: the checkpoint's)."),
) -> None:
    """Roll a LeRobot policy out and record its hidden states.

    h at every step, with the judge's sub-goal transitions and its verdict on each episode."""
    from echo_vla.cli.eval import parse_camera_map
    from echo_vla.envs import EpisodeWriter
    from echo_vla.eval.lerobot import CollectConfig, LeRobotBatchPolicy, record_rollouts

    cfg = CollectConfig(tasks=[t.strip() for t in tasks.split(",") if t.strip()], episodes=episodes,
                        init_offset=init_offset, max_steps=max_steps, replan_every=replan_every, judge=judge,
                        seed=seed)
    lp = _load(policy, device)
    try:
        batch_policy = LeRobotBatchPolicy(lp, seed=seed, cameras=parse_camera_map(camera))
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    try:
        eps = record_rollouts(batch_policy, cfg)
    finally:
        batch_policy.close()
    writer = EpisodeWriter(out)
    for ep in eps:
        writer.write(ep)
    typer.echo(json.dumps({"episodes": len(eps), "successes": sum(e.success for e in eps),
                           "verified": sum(bool(e.verified) for e in eps), "out": str(out)}))


@lerobot_app.command("hae-pairs")
def hae_pairs_cmd(
    episodes: Path = typer.Argument(..., help="Episode folder written by `echo-vla lerobot rollouts`."),
    out: Path = typer.Option(..., "--out", help="safetensors file for `echo-vla train-hae --data`."),
    recon_stride: int = typer.Option(5, "--recon-stride", min=1, help="Every N-th step's state also goes into the "
                                     "reconstruction set ('recon')."),
) -> None:
    """Write the HAE's parent-child training pairs from rollouts.

    Instruction state -> sub-goal transition states, from the verified successful episodes only."""
    from safetensors.torch import save_file

    from echo_vla.envs import read_episodes
    from echo_vla.eval.lerobot import hae_pairs

    try:
        pairs = hae_pairs(read_episodes(episodes), recon_stride)
    except ValueError as exc:
        _fail("hae-pairs", exc)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in pairs.items()}, str(out))
    typer.echo(json.dumps({k: list(v.shape) for k, v in pairs.items()} | {"out": str(out)}))


@lerobot_app.command("build-memory")
def build_memory_cmd(
    episodes: Path = typer.Argument(..., help="Episode folder written by `echo-vla lerobot rollouts`."),
    hae: Path = typer.Option(..., "--hae", help="HAE checkpoint folder (in_dim = the policy's width D)."),
    out: Path = typer.Option(..., "--out", help="New bank folder."),
    horizon: int = typer.Option(..., "--horizon", min=1, help="Action-chunk length stored per memory "
                                "(the policy's chunk size)."),
    insertion_only: bool = typer.Option(False, "--insertion-only", help="The `cone_tree` ablation's bank "
                                        "(no consolidation)."),
) -> None:
    """Build a memory bank from rollouts.

    Commits the sub-goal transitions of the verified successful episodes to a new bank."""
    from echo_vla.envs import read_episodes
    from echo_vla.eval.lerobot import bank_from_episodes
    from echo_vla.hae import load_hae

    try:
        n = bank_from_episodes(read_episodes(episodes), load_hae(hae), out, horizon, consolidate=not insertion_only)
    except ValueError as exc:
        _fail("build-memory", exc)
    typer.echo(json.dumps({"entries": n, "bank": str(out)}))


@lerobot_app.command("train-pathway")
def train_pathway_cmd(
    policy: str = typer.Option(..., "--policy", help="lerobot:<repo-or-path> (frozen)."),
    dataset: Path = typer.Option(..., "--dataset", help="Local LeRobotDataset (v3) folder."),
    hae: Path = typer.Option(..., "--hae", help="HAE checkpoint folder (frozen)."),
    out: Path = typer.Option(..., "--out", help="Pathway folder to write (echo.safetensors, echo.json, history.json)."),
    variant: str = typer.Option("echo", "--variant", help="short_term | flat_knn | hyperbolic_knn | cone_tree | echo"),
    memory: Path | None = typer.Option(None, "--memory", help="Memory bank (retrieval variants)."),
    steps: int = typer.Option(500, "--steps", min=1, help="Optimiser steps."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Training samples per step."),
    lr: float = typer.Option(1e-3, "--lr", help="AdamW learning rate."),
    stride: int = typer.Option(5, "--stride", min=1, help="Frames between lookups (the eval's --replan-every)."),
    alpha_0: float = typer.Option(0.03, "--alpha-0", help="Injection strength (App. D.2)."),
    k_ret: int = typer.Option(4, "--k-ret", min=1, help="Memories retrieved per lookup."),
    heads: int = typer.Option(8, "--heads", min=1, help="Attention heads of the memory alignment (App. C.2)."),
    val_fraction: float = typer.Option(0.2, "--val-fraction", help="Fraction of episodes held out for the "
                                       "validation loss."),
    seed: int = typer.Option(0, "--seed", help="Seed of initialisation, batches and split."),
    device: str | None = typer.Option(None, "--device", help="Torch device (default: the checkpoint's)."),
) -> None:
    """Train ECHO's pathway on a LeRobotDataset.

    Alignment, gate, proj and null slot; the policy and the HAE stay frozen."""
    from echo_vla.eval.lerobot import check_variant_inputs
    from echo_vla.fusion import EchoConfig, EchoMemory
    from echo_vla.hae import load_hae
    from echo_vla.memory.store import MemoryBank
    from echo_vla.policies.lerobot import policy_widths
    from echo_vla.training import (
        LeRobotPathwayConfig,
        open_lerobot_dataset,
        train_lerobot_pathway,
    )

    try:
        if variant == "vanilla":
            raise ValueError("the vanilla variant has no pathway to train")
        check_variant_inputs(variant, hae=hae, memory=memory, pathway=out)
        h = load_hae(hae)
        config = EchoConfig(variant=variant, latent_dim=int(h.latent_dim), heads=heads, k_ret=k_ret, alpha_0=alpha_0)
        train_cfg = LeRobotPathwayConfig(steps=steps, batch_size=batch_size, lr=lr, stride=stride, seed=seed,
                                         val_fraction=val_fraction, eval_every=max(1, steps // 5), progress=True)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    lp = _load(policy, device)
    bank = MemoryBank.open(memory) if memory is not None else None
    try:
        echo = EchoMemory(h, policy_widths(lp.policy)[1], memory=bank, config=config)
        hist = train_lerobot_pathway(echo, lp, open_lerobot_dataset(dataset, lp.policy.config), train_cfg)
    except ValueError as exc:
        _fail("train-pathway", exc)
    finally:
        if bank is not None:
            bank.close()
    echo.save(out)
    (out / "history.json").write_text(json.dumps(hist, indent=2))
    typer.echo(json.dumps({"out": str(out), "base_val_loss": hist["base_val_loss"],
                           "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None,
                           "moved": len(hist["moved"])}))
