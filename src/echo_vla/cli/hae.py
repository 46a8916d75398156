"""``echo-vla train-hae``: train the hyperbolic autoencoder on paired parent / child hidden states."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(name="train-hae")(train_hae_cmd)


def _fmt(metrics: dict) -> str:
    return (
        f"R^2 {metrics['r2']:.3f}, cone violations {100 * metrics['violation_rate']:.1f}%, "
        f"mean d(o, parent) {metrics['parent_norm']:.3f} < d(o, child) {metrics['child_norm']:.3f} "
        f"in {100 * metrics['parent_closer_rate']:.0f}% of pairs"
    )


def train_hae_cmd(
    out: Path = typer.Option(
        ..., "--out", help="Checkpoint folder to write (model.safetensors, config.json, history.json)."
    ),
    data: Path | None = typer.Option(
        None,
        "--data",
        help="safetensors file with paired 'parents' and 'children' [N, in_dim] tensors (optional 'recon' [M, in_dim]).",
    ),
    synthetic: bool = typer.Option(
        False,
        "--synthetic",
        help="Train on a generated task / sub-goal hierarchy instead of --data (smoke runs, docs).",
    ),
    synthetic_in_dim: int = typer.Option(
        64, "--synthetic-in-dim", min=2, help="Width of the synthetic hidden states."
    ),
    synthetic_episodes: int = typer.Option(
        20, "--synthetic-episodes", min=1, help="Synthetic episodes per task (12 tasks x 4 sub-goals)."
    ),
    init: Path | None = typer.Option(
        None, "--init", help="Start from this HAE checkpoint (fine-tuning) instead of a fresh model."
    ),
    latent_dim: int = typer.Option(
        512, "--latent-dim", min=1, help="Hyperbolic dimension n (points have n+1 coordinates)."
    ),
    hidden_dim: int = typer.Option(
        1024, "--hidden-dim", min=1, help="Hidden width of encoder and decoder MLPs."
    ),
    dropout: float = typer.Option(
        0.1, "--dropout", min=0.0, max=0.99, help="Dropout after the hidden activation."
    ),
    curvature: float = typer.Option(
        1.0, "--c", help="Curvature magnitude c > 0 (the manifold is <x,x>_L = -1/c)."
    ),
    learn_curvature: bool = typer.Option(False, "--learn-curvature", help="Learn c (clamped to [0.1, 10])."),
    steps: int = typer.Option(3000, "--steps", min=1, help="Maximum optimiser steps."),
    batch_size: int = typer.Option(256, "--batch-size", min=1, help="Pairs per step (paper: 256)."),
    lr: float = typer.Option(1e-3, "--lr", help="AdamW learning rate (paper: 1e-3)."),
    weight_decay: float = typer.Option(1e-6, "--weight-decay", help="AdamW weight decay (paper: 1e-6)."),
    lambda_dist: float = typer.Option(0.1, "--lambda-dist", help="Weight of d_L(z_p, z_c) (lambda, Eq. 2)."),
    gamma_entail: float = typer.Option(
        1.0, "--gamma-entail", help="Weight of the entailment-cone penalty (gamma, Eq. 2)."
    ),
    norm_weight: float = typer.Option(0.1, "--norm-weight", help="Weight of the latent-norm regulariser."),
    norm_min_radius: float = typer.Option(
        0.0,
        "--norm-min-radius",
        help="Lower edge of the latent-norm band (0: off); e.g. 0.5 keeps parents out of the cone apex region.",
    ),
    val_fraction: float = typer.Option(
        0.1, "--val-fraction", help="Fraction of pairs held out for validation and early stopping."
    ),
    eval_every: int = typer.Option(100, "--eval-every", min=1, help="Steps between validation evaluations."),
    patience: int = typer.Option(
        10, "--patience", min=1, help="Evaluations without improvement before stopping."
    ),
    seed: int = typer.Option(
        0, "--seed", help="Seed for initialisation, split, batches, dropout (and synthetic data)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a checkpoint already in --out."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train the hyperbolic autoencoder and write a checkpoint.

    The HAE of Sec. 3.1 and App. A; the checkpoint folder also holds its training history.

    Prints the held-out reconstruction R^2, the fraction of held-out children outside their parent's
    entailment cone, and the mean distances of parents and children from the origin.
    """
    import torch

    from echo_vla.hae import (
        HAEConfig,
        HAETrainingError,
        HierarchyGenerator,
        HyperbolicAutoencoder,
        hierarchy_metrics,
        load_hae,
        load_pairs,
        save_hae,
        train_hae,
    )
    from echo_vla.hae.checkpoint import CONFIG_FILE

    if (data is None) == (not synthetic):
        raise typer.BadParameter("give exactly one of --data FILE or --synthetic", param_hint="--data")
    if (out / CONFIG_FILE).exists() and not overwrite:
        raise typer.BadParameter(
            f"{out} already holds an HAE checkpoint; pass --overwrite to replace it", param_hint="--out"
        )
    if out.exists() and not out.is_dir():
        raise typer.BadParameter(f"{out} exists and is not a folder", param_hint="--out")

    held_out = None
    if synthetic:
        gen = HierarchyGenerator(in_dim=synthetic_in_dim, seed=seed)
        train_set = gen.sample(synthetic_episodes, seed=seed + 1)
        test_set = gen.sample(max(1, synthetic_episodes // 4), seed=seed + 2)
        parents, children, recon = train_set.parents, train_set.children, None
        held_out = (test_set.parents, test_set.children)
        source = {
            "synthetic": {"in_dim": synthetic_in_dim, "episodes_per_task": synthetic_episodes, "seed": seed}
        }
    else:
        try:
            parents, children, recon = load_pairs(data)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--data") from exc
        source = {"data": str(data)}
    in_dim = parents.shape[1]

    try:
        config = HAEConfig(
            lambda_dist=lambda_dist, gamma_entail=gamma_entail, norm_weight=norm_weight,
            norm_min_radius=norm_min_radius, lr=lr,
            weight_decay=weight_decay, batch_size=batch_size, max_steps=steps, val_fraction=val_fraction,
            eval_every=eval_every, patience=patience, seed=seed, progress=not quiet,
        )  # fmt: skip
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            if init is not None:
                model = load_hae(init, in_dim=in_dim)
            else:
                model = HyperbolicAutoencoder(
                    in_dim, latent_dim=latent_dim, hidden_dim=hidden_dim, dropout=dropout, c=curvature,
                    learn_curvature=learn_curvature,
                )  # fmt: skip
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--init" if init else None) from exc

    typer.echo(
        f"train-hae: {parents.shape[0]} pairs of width {in_dim} ({'synthetic' if synthetic else data}), "
        f"latent L^{model.latent_dim}, c={model.c:g}, up to {steps} steps"
    )
    try:
        history = train_hae(model, parents, children, config, recon=recon)
    except HAETrainingError as exc:
        typer.echo(f"train-hae: failed: {exc}", err=True)
        raise typer.Exit(code=1) from exc

    val_rows = torch.tensor(history.val_indices, dtype=torch.long)
    summary = {
        "steps": history.steps,
        "best_step": history.best_step,
        "nonfinite_steps": history.nonfinite_steps,
    }
    if len(val_rows) > 0:
        summary["validation"] = hierarchy_metrics(model, parents[val_rows], children[val_rows], K=config.K)
    if held_out is not None:
        summary["held_out"] = hierarchy_metrics(model, *held_out, K=config.K)
    save_hae(model, out, extra={"train_config": config.to_dict(), "source": source, "summary": summary})
    (out / "history.json").write_text(json.dumps({**history.to_dict(), "summary": summary}, indent=2) + "\n")

    typer.echo(
        f"train-hae: {history.steps} steps ({'early stop, ' if history.stopped_early else ''}best at step "
        f"{history.best_step}), {history.nonfinite_steps} non-finite steps skipped, {history.seconds:.1f} s"
    )
    for name in ("validation", "held_out"):
        if name in summary:
            typer.echo(f"  {name.replace('_', '-')}: {_fmt(summary[name])}")
    typer.echo(f"train-hae: wrote {out}/model.safetensors, {out}/config.json, {out}/history.json")
