"""`echo-vla collect`: roll out experts (or a plugged-in policy) and write episodes."""

from __future__ import annotations

import json

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def collect(
        env: str = typer.Option(..., "--env", help="Env specs and/or suites, comma-separated: metaworld:pick-place-v3, "
                                "libero:libero_10:0, mt10, ml10_train, ml10_test, libero_object, ..."),
        episodes: int = typer.Option(5, "--episodes", "-n", min=1, help="Episodes per task."),
        out: str = typer.Option("runs/collect", "--out", help="Episode directory (created; appended to if it exists)."),
        seed: int = typer.Option(0, "--seed", help="Episode i of each task uses seed+i (and init state (seed+i) mod n)."),
        policy: str = typer.Option("", "--policy", help="'module:factory' returning a policy for an env; default: the scripted expert."),
        judge: str = typer.Option("oracle", "--judge", help="Sub-goal judge: oracle | gripper | vlm."),
        vlm_url: str = typer.Option("http://127.0.0.1:8000/v1", "--vlm-url", help="OpenAI-compatible base URL (judge=vlm)."),
        vlm_model: str = typer.Option("Qwen/Qwen2-VL-7B-Instruct", "--vlm-model", help="Model name (judge=vlm)."),
        render: bool = typer.Option(False, "--render/--no-render", help="Record camera images (needed by the vlm judge)."),
        max_steps: int = typer.Option(0, "--max-steps", help="Override the per-task step limit (0: official)."),
    ) -> None:
        """Roll out episodes in a simulator and write them.

        N episodes per task, each with its sub-goal events and the judge's verdict."""
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
        from echo_vla.envs import expand_env_specs
        from echo_vla.rollout import EnvSpecError, load_policy_factory
        from echo_vla.rollout import collect as run_collect

        try:
            specs = expand_env_specs(env)
            factory = load_policy_factory(policy) if policy else None
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        if judge == "vlm" and not render:
            raise typer.BadParameter("--judge vlm needs --render (the VLM judges camera frames)")
        kwargs = {"base_url": vlm_url, "model": vlm_model} if judge == "vlm" else None
        try:
            summary = run_collect(specs, episodes, out, seed=seed, policy_factory=factory, judge=judge,
                                  render=render, max_steps=max_steps or None, judge_kwargs=kwargs)
        except EnvSpecError as exc:  # a user error: one line, and no half-made output directory
            typer.echo(f"echo-vla collect: error: {exc}", err=True)
            raise typer.Exit(code=1) from None
        for spec, row in summary["tasks"].items():
            typer.echo(f"{spec:40s} success {row['success']}/{row['episodes']}  verified {row['verified']}  "
                       f"{row['steps_per_s']:.0f} steps/s")
        typer.echo(json.dumps({"out": out, "mean_success_rate": summary["mean_success_rate"]}))
