"""``echo-vla serve``: an openpi-compatible websocket policy server, ECHO memory per connection."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(name="serve")(serve)


def _fail(message: str) -> None:
    """A user error: one line on stderr, exit code 1, no traceback."""
    typer.echo(f"echo-vla serve: error: {message}", err=True)
    raise typer.Exit(code=1)


def _load_service(policy: str, memory: Path | None, hae: Path | None, pathway: Path | None, variant: str,
                  judge: str, seed: int, commit_judge: str | None = None, admit_after_ms: float = 10.0):
    if policy == "linear":
        if commit_judge is not None:
            raise typer.BadParameter("the linear reference policy keeps no memory to commit", param_hint="--commit-judge")
        for flag, value in (("--memory", memory), ("--hae", hae), ("--pathway", pathway)):
            if value is not None:
                raise typer.BadParameter("the linear reference policy keeps no memory; drop it", param_hint=flag)
        from echo_vla.serve.reference import LinearPolicyService

        return LinearPolicyService(seed=seed)
    from echo_vla.fusion import VARIANTS
    from echo_vla.serve.echo import EchoPolicyService

    if variant not in VARIANTS:
        raise typer.BadParameter(f"choose one of {', '.join(VARIANTS)}", param_hint="--variant")
    try:
        return EchoPolicyService.from_paths(policy, memory=memory, hae=hae, echo=pathway, variant=variant, judge=judge,
                                            commit_judge=commit_judge, seed=seed, admit_after_ms=admit_after_ms)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def serve(
    policy: str = typer.Option(
        ..., "--policy", help="A TinyPi0 checkpoint folder (config.json + model.safetensors), or 'linear' for "
        "the deterministic NumPy reference policy (wiring checks, no weights)."),
    memory: Path | None = typer.Option(
        None, "--memory", help="Memory bank folder (created if missing); successful episodes are committed to it."),
    hae: Path | None = typer.Option(None, "--hae", help="HyperbolicAutoencoder checkpoint (echo-vla train-hae); "
                                    "needed by every variant except vanilla."),
    pathway: Path | None = typer.Option(None, "--pathway", help="Trained ECHO pathway folder (echo.json + "
                                     "echo.safetensors). Omitted: a fresh one, whose zero-initialised proj leaves "
                                     "the actions unchanged while it still records memories."),
    variant: str = typer.Option("echo", "--variant", help="ECHO variant: vanilla | short_term | flat_knn | "
                                "hyperbolic_knn | cone_tree | echo."),
    judge: str = typer.Option("gripper", "--judge", help="Sub-goal transitions: 'gripper' (grasp/release from the "
                              "LIBERO or Meta-World state, plus client marks) or 'client' (only observations the "
                              "client sends with \"subgoal\": name)."),
    commit_judge: str = typer.Option("none", "--commit-judge", help="Who decides an episode that ends without "
                                     "\"episode_end\" (a boundary, a disconnect): 'none' discards it; 'gripper' "
                                     "commits it when every grasp and release its instruction implies happened."),
    boundary_start_pose: bool = typer.Option(True, "--boundary-start-pose/--no-boundary-start-pose", help=
                                             "New episode when the hand jumps back to the episode's start pose "
                                             "(clients that never send reset/episode_id, e.g. openpi's LIBERO "
                                             "example)."),
    boundary_min_jump: float = typer.Option(0.05, "--boundary-min-jump", help="Start pose: the least jump of "
                                            "state[0:3] (metres) since the previous request."),
    boundary_start_tol: float = typer.Option(0.03, "--boundary-start-tol", help="Start pose: how close to the "
                                             "episode's first state[0:3] the jump must land."),
    boundary_idle_gap_s: float = typer.Option(30.0, "--boundary-idle-gap-s", help="New episode when a request "
                                              "comes this long after the previous reply (0 disables)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind. Loopback by default; "
                             "use 0.0.0.0 only on a trusted network, with an API key."),
    port: int = typer.Option(8000, "--port", help="TCP port (0 picks a free one; the chosen port is printed)."),
    api_key_env: str | None = typer.Option(
        None, "--api-key-env", help="Name of an environment variable holding the API key clients must send "
        "as 'Authorization: Api-Key <key>'."),
    max_message_mb: float = typer.Option(16.0, "--max-message-mb", help="Largest accepted message, in MiB."),
    max_connections: int = typer.Option(64, "--max-connections", min=1, help="Open connections allowed at once; "
                                        "further clients get HTTP 503 'too many connections (limit N)'."),
    idle_timeout_s: float = typer.Option(120.0, "--idle-timeout-s", help="Close a connection that sends no "
                                         "message for this many seconds (frees its slot); 0 disables."),
    workers: int = typer.Option(16, "--workers", min=1, help="Request worker threads (about one per robot)."),
    admit_after_ms: float = typer.Option(10.0, "--admit-after-ms", min=0.0, help="While chunks are being "
                                         "sampled, a new request joins them at the first denoising step after "
                                         "it (the oldest waiting) has waited this long; 0: at the next step."),
    torch_threads: int = typer.Option(
        1, "--torch-threads", min=1, help="Intra-op threads for the policy. One is fastest for small per-request "
        "batches and never spins against other processes."),
    seed: int = typer.Option(0, "--seed", help="Seed for the policy's sampling noise (and the linear policy's weights)."),
    log_level: str = typer.Option("info", "--log-level", help="debug | info | warning | error"),
) -> None:
    """Serve a policy to openpi clients over a websocket.

    Runs until SIGTERM or Ctrl-C. Each connection is one robot: a new episode starts on connect, on a changed prompt, or on
    "reset": true / a new "episode_id"; "episode_end": {"success": bool} commits or discards its memories.
    """
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    from echo_vla.serve.server import ListenError, PolicyServer, ServerConfig, check_port_free
    from echo_vla.serve.session import BoundaryConfig

    api_key = None
    if api_key_env:
        api_key = os.environ.get(api_key_env)
        if not api_key:
            raise typer.BadParameter(f"environment variable {api_key_env} is not set or empty", param_hint="--api-key-env")
    if idle_timeout_s < 0:
        raise typer.BadParameter("must be >= 0 (0 disables the idle timeout)", param_hint="--idle-timeout-s")
    if max_message_mb <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--max-message-mb")
    if host not in ("127.0.0.1", "localhost", "::1") and not api_key:
        typer.echo(f"warning: serving on {host} without an API key; anyone who can reach it can drive the policy",
                   err=True)
    if policy != "linear":
        import torch

        torch.set_num_threads(torch_threads)
    if judge not in ("gripper", "client"):
        raise typer.BadParameter("choose 'gripper' or 'client'", param_hint="--judge")
    try:  # before loading the model: a busy port is known in a millisecond
        check_port_free(host, port)
    except ListenError as exc:
        _fail(str(exc))
    if policy != "linear":
        typer.echo("echo-vla serve: loading and warming up (model, text encoder, memory kernels) before listening")
    if commit_judge not in ("none", "gripper"):
        raise typer.BadParameter("choose 'none' or 'gripper'", param_hint="--commit-judge")
    try:
        boundaries = BoundaryConfig(start_pose=boundary_start_pose, min_jump=boundary_min_jump,
                                    start_tol=boundary_start_tol, idle_gap_s=boundary_idle_gap_s or None)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--boundary-*") from None
    service = _load_service(policy, memory, hae, pathway, variant, judge, seed,
                            None if commit_judge == "none" else commit_judge, admit_after_ms)
    warm = getattr(service, "warm_report", None)
    if warm is not None:
        kernel = f", beam-search kernel {warm['beam_kernel']}" if "beam_kernel" in warm else ""
        typer.echo(f"echo-vla serve: warmed up in {warm['seconds']:.1f} s (one chunk through the full stack{kernel})")
    config = ServerConfig(host=host, port=port, api_key=api_key, max_message_bytes=int(max_message_mb * 2**20),
                          workers=workers, max_connections=max_connections,
                          idle_timeout_s=idle_timeout_s or None, boundaries=boundaries)
    server = PolicyServer(service, config)
    meta = service.metadata()

    bank = meta.get("memory") if isinstance(meta.get("memory"), dict) else None
    bank_text = f"{bank.get('entries')} committed entries" if bank else "none"

    def ready(bound: int) -> None:
        typer.echo(f"echo-vla serve: listening on ws://{host}:{bound} (policy {meta.get('policy')}, horizon "
                   f"{meta.get('action_horizon')}, action_dim {meta.get('action_dim')}, memory {bank_text})")

    try:
        server.run(on_ready=ready)
    except ListenError as exc:  # taken while the model loaded
        service.close()
        _fail(str(exc))
    typer.echo(f"echo-vla serve: stopped after {server.stats['requests']} requests "
               f"({server.stats['errors']} errors, {server.stats['connections']} connections)")
