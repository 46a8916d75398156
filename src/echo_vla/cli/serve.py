"""``echo-vla serve``: an openpi-compatible websocket policy server, ECHO memory per connection."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(name="serve")(serve)


def _fail(message: str, code: int = 1) -> None:
    """A user error: one line on stderr, no traceback; exit code 1 (2 for a flag or value that does not fit)."""
    typer.echo(f"echo-vla serve: error: {message}", err=True)
    raise typer.Exit(code=code)


def _usage(message: str) -> None:
    """A flag that is missing, wrong or does not apply: one line, exit code 2 (as a usage error)."""
    _fail(message, code=2)


def _not_for(kind: str, given: dict[str, object], why: str) -> None:
    extra = [flag for flag, value in given.items() if value is not None]
    if extra:
        _usage(f"{', '.join(extra)} do(es) not apply to {kind}: {why}")


def _check_flags(policy: str, memory: Path | None, hae: Path | None, pathway: Path | None, variant: str,
                 judge: str | None, commit_judge: str | None, admit_after_ms: float | None, camera: list[str],
                 device: str | None) -> dict[str, str]:
    """Before anything loads: every flag that ``--policy`` and ``--variant`` need but lack, or that does not
    apply to them, is a one-line error (exit code 2). Returns the ``--camera`` map."""
    camera_given = camera or None
    if policy == "linear":
        _not_for("the linear reference policy", {
            "--memory": memory, "--hae": hae, "--pathway": pathway, "--judge": judge, "--commit-judge": commit_judge,
            "--camera": camera_given, "--device": device, "--admit-after-ms": admit_after_ms},
            "it keeps no memory and has no model; drop them")
        return {}
    lerobot = policy.startswith("lerobot:")
    if lerobot:
        _not_for("lerobot: policies", {"--admit-after-ms": admit_after_ms},
                 "LeRobot samples a whole chunk inside the policy, so requests are batched by the chunk")
    else:
        _not_for("a TinyPi0 checkpoint", {"--camera": camera_given, "--device": device},
                 "they map the cameras of a lerobot: checkpoint and place its weights")
    from echo_vla.serve.echo import check_serve_inputs

    try:
        check_serve_inputs(variant, hae=hae, memory=memory, pathway=pathway)
    except ValueError as exc:
        _usage(str(exc))
    if judge is not None and hae is None:
        _usage(f"--judge decides which observations become memories; the {variant} variant without --hae and "
               "--memory records none: drop it")
    if commit_judge is not None and memory is None:
        _usage("--commit-judge decides which episodes reach the memory bank: it needs --memory (and --hae)")
    if not lerobot:
        return {}
    from echo_vla.cli.eval import parse_camera_map

    try:
        return parse_camera_map(camera)
    except typer.BadParameter as exc:
        _usage(str(exc.message))
    return {}


def _load_service(policy: str, memory: Path | None, hae: Path | None, pathway: Path | None, variant: str,
                  judge: str | None, seed: int, commit_judge: str | None = None, admit_after_ms: float | None = None,
                  cameras: dict[str, str] | None = None, device: str | None = None):
    """The policy service for ``--policy`` (flags already checked by :func:`_check_flags`)."""
    if policy == "linear":
        from echo_vla.serve.reference import LinearPolicyService

        return LinearPolicyService(seed=seed)
    if policy.startswith("lerobot:"):
        from echo_vla.serve.lerobot import LeRobotPolicyService

        try:
            return LeRobotPolicyService.from_spec(policy, memory=memory, hae=hae, pathway=pathway, variant=variant,
                                                  judge=judge or "gripper", commit_judge=commit_judge, seed=seed,
                                                  cameras=cameras, device=device)
        except (ValueError, ImportError) as exc:  # ImportError: LeRobot missing (it needs Python >= 3.12)
            _usage(" ".join(str(exc).split()) or type(exc).__name__)
    from echo_vla.serve.echo import EchoPolicyService

    try:
        return EchoPolicyService.from_paths(policy, memory=memory, hae=hae, echo=pathway, variant=variant,
                                            judge=judge or "gripper", commit_judge=commit_judge, seed=seed,
                                            admit_after_ms=10.0 if admit_after_ms is None else admit_after_ms)
    except ValueError as exc:
        _usage(" ".join(str(exc).split()))


def serve(
    policy: str = typer.Option(
        ..., "--policy", help="A TinyPi0 checkpoint folder (config.json + model.safetensors), "
        "lerobot:<repo-or-path> (a LeRobot pi0, pi0.5 or SmolVLA checkpoint; docs/lerobot.md), or 'linear' for "
        "the deterministic NumPy reference policy (wiring checks, no weights)."),
    memory: Path | None = typer.Option(
        None, "--memory", help="Memory bank folder (created if missing); successful episodes are committed to it."),
    hae: Path | None = typer.Option(None, "--hae", help="HyperbolicAutoencoder checkpoint (echo-vla train-hae); "
                                    "needed by every variant except vanilla (there only with --memory: the "
                                    "served policy's sub-goal states are recorded, nothing is steered)."),
    pathway: Path | None = typer.Option(None, "--pathway", help="Trained ECHO pathway folder (echo.json + "
                                     "echo.safetensors). Omitted: a fresh one, whose zero-initialised proj leaves "
                                     "the actions unchanged while it still records memories. Not for vanilla."),
    variant: str = typer.Option("echo", "--variant", help="ECHO variant: vanilla | short_term | flat_knn | "
                                "hyperbolic_knn | cone_tree | echo."),
    judge: str | None = typer.Option(None, "--judge", help="Sub-goal transitions: 'gripper' (the default: "
                                     "grasp/release from the LIBERO or Meta-World state, plus client marks) or "
                                     "'client' (only observations the client sends with \"subgoal\": name)."),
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
    admit_after_ms: float | None = typer.Option(None, "--admit-after-ms", min=0.0, help="TinyPi0: while chunks "
                                                "are being sampled, a new request joins them at the first denoising "
                                                "step after it (the oldest waiting) has waited this long (default "
                                                "10); 0: at the next step."),
    camera: list[str] = typer.Option([], "--camera", metavar="CHECKPOINT_KEY=ENV_CAMERA", help="lerobot: read a "
                                     "checkpoint camera from observation/image (=image) or observation/wrist_image "
                                     "(=wrist_image) where the names do not match, e.g. "
                                     "--camera observation.images.cam0=image (repeatable)."),
    device: str | None = typer.Option(None, "--device", help="lerobot: torch device of the policy (default: the "
                                      "checkpoint's); ECHO and the bank stay on the CPU."),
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
    if judge is not None and judge not in ("gripper", "client"):
        raise typer.BadParameter("choose 'gripper' or 'client'", param_hint="--judge")
    if commit_judge not in ("none", "gripper"):
        raise typer.BadParameter("choose 'none' or 'gripper'", param_hint="--commit-judge")
    cameras = _check_flags(policy, memory, hae, pathway, variant, judge,
                           None if commit_judge == "none" else commit_judge, admit_after_ms, camera, device)
    try:  # before loading the model: a busy port is known in a millisecond
        check_port_free(host, port)
    except ListenError as exc:
        _fail(str(exc))
    if policy != "linear":
        typer.echo("echo-vla serve: loading and warming up (model, text encoder, memory kernels) before listening")
    try:
        boundaries = BoundaryConfig(start_pose=boundary_start_pose, min_jump=boundary_min_jump,
                                    start_tol=boundary_start_tol, idle_gap_s=boundary_idle_gap_s or None)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--boundary-*") from None
    service = _load_service(policy, memory, hae, pathway, variant, judge, seed,
                            None if commit_judge == "none" else commit_judge, admit_after_ms, cameras, device)
    warm = getattr(service, "warm_report", None)
    if warm is not None:
        kernel = f", beam-search kernel {warm['beam_kernel']}" if "beam_kernel" in warm else ""
        typer.echo(f"echo-vla serve: warmed up in {warm['seconds']:.1f} s (one chunk through the full stack{kernel})")
    config = ServerConfig(host=host, port=port, api_key=api_key, max_message_bytes=int(max_message_mb * 2**20),
                          workers=workers, max_connections=max_connections,
                          idle_timeout_s=idle_timeout_s or None, boundaries=boundaries)
    server = PolicyServer(service, config)
    meta = service.metadata()
    if meta.get("cameras"):  # lerobot: which wire key feeds which checkpoint camera
        pairs = ", ".join(f"{wire} -> {key}" for wire, key in meta["cameras"].items())
        typer.echo(f"echo-vla serve: cameras {pairs}")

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
