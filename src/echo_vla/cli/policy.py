"""``echo-vla train-policy``: behaviour cloning of the built-in TinyPi0 on recorded episodes."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("train-policy")
    def train_policy_cmd(
        episodes: Path = typer.Argument(..., help="episode directory (echo-vla collect; see docs/episodes.md)"),
        out: Path = typer.Option(Path("runs/tiny_pi0"), "--out", "-o", help="checkpoint folder to write"),
        steps: int = typer.Option(2000, help="optimiser steps"),
        batch_size: int = typer.Option(64, help="samples per step"),
        lr: float = typer.Option(3e-4, help="AdamW learning rate"),
        chunk_size: int = typer.Option(10, help="action chunk length H"),
        width: int = typer.Option(128, help="prefix width D (what ECHO's HAE encodes)"),
        expert_width: int = typer.Option(64, help="action-expert width D_expert"),
        val_fraction: float = typer.Option(0.1, help="fraction of episodes held out for the validation loss"),
        successful_only: bool = typer.Option(True, help="train on successful episodes only"),
        threads: int = typer.Option(1, help="torch CPU threads (1 is fastest on a shared machine)"),
        seed: int = typer.Option(0, help="random seed"),
    ) -> None:
        """Train TinyPi0 by behaviour cloning.

        pi0's flow-matching loss; writes model.safetensors, config.json and history.json under --out."""
        import torch

        from echo_vla.envs.episodes import read_episodes
        from echo_vla.policies import PolicyTrainConfig, TinyPi0, TinyPi0Config, train_policy

        torch.set_num_threads(max(1, threads))
        eps = list(read_episodes(episodes, successful_only=successful_only))
        if not eps:
            raise typer.BadParameter(f"no {'successful ' if successful_only else ''}episodes in {episodes}")
        cfg = TinyPi0Config(state_dim=int(eps[0].state.shape[1]), action_dim=int(eps[0].action.shape[1]),
                            chunk_size=chunk_size, width=width, expert_width=expert_width)
        policy = TinyPi0(cfg)
        typer.echo(f"{len(eps)} episodes, {sum(e.num_steps for e in eps)} steps; state {cfg.state_dim}-d, "
                   f"actions {cfg.action_dim}-d, {sum(p.numel() for p in policy.parameters()):,} parameters")
        hist = train_policy(policy, eps, PolicyTrainConfig(steps=steps, batch_size=batch_size, lr=lr,
                                                            val_fraction=val_fraction, seed=seed, progress=True,
                                                            eval_every=max(1, min(200, steps))))
        policy.save(out)
        (out / "history.json").write_text(json.dumps(hist, indent=2))
        typer.echo(json.dumps({"out": str(out), "train_loss": hist["train_loss"][-1],
                               "val_loss": hist["val_loss"][-1], "train_episodes": hist["train_episodes"],
                               "val_episodes": hist["val_episodes"]}))
