"""Load test of ``echo-vla serve`` on loopback: N clients at a fixed control rate, then one client alone.

Starts the server as a subprocess (``echo-vla serve --port 0``), runs a single-client baseline and then
``--clients`` concurrent clients, each sending LIBERO-shaped observations (two 224x224x3 uint8 frames, an 8-d
state, a prompt) on a fixed ``--hz`` schedule for ``--seconds``, ending an episode every ``--episode-steps``
steps (alternately successful and failed, so commits and discards are exercised). Latency is the client-side
round trip of each request. Loopback only, bounded in clients and time.

    .venv/bin/python benchmarks/serve_load.py --policy linear                  # wiring run, no model
    .venv/bin/python benchmarks/serve_load.py --prepare /tmp/serve-bench      # TinyPi0 + full ECHO
    .venv/bin/python benchmarks/serve_load.py --policy P --hae H --pathway E --memory B   # your checkpoints

``--prepare DIR`` writes untrained stand-ins of the LIBERO-shaped stack (TinyPi0 at its default sizes with an
8-d state and 7-d actions, an HAE 128 -> L^512, a fresh pathway) and a memory bank of ``--bank-entries``
synthetic hierarchical memories, consolidated into a cone tree. Untrained weights cost exactly what trained
ones cost, so the latencies are the serving cost of TinyPi0 + ECHO, not a statement about task success.
Clients mark a sub-goal every ``--mark-every`` steps, so the run includes memory writes (durable SQLite
appends), commits and background consolidation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from echo_vla.serve.client import PolicyClient, ServerError

ROOT = Path(__file__).resolve().parents[1]
MAX_CLIENTS, MAX_SECONDS = 32, 300  # this is a loopback benchmark, not a stress tool


def prepare(root: Path, entries: int, seed: int) -> dict[str, Path]:
    """Untrained LIBERO-shaped TinyPi0 + HAE and a synthetic, consolidated memory bank under ``root``."""
    import torch

    from echo_vla.hae import save_hae
    from echo_vla.hae.model import HyperbolicAutoencoder
    from echo_vla.memory import MemoryEntry
    from echo_vla.memory.store import MemoryBank
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories
    from echo_vla.policies.tiny_pi0 import TinyPi0, TinyPi0Config

    paths = {"policy": root / "policy", "hae": root / "hae", "memory": root / "bank"}
    if all((p / n).exists() for p, n in ((paths["policy"], "config.json"), (paths["hae"], "config.json"),
                                          (paths["memory"], "bank.json"))):
        return paths
    torch.manual_seed(seed)
    policy = TinyPi0(TinyPi0Config(state_dim=8, action_dim=7))
    policy.save(paths["policy"])
    save_hae(HyperbolicAutoencoder(in_dim=policy.config.width, latent_dim=512), paths["hae"])
    z, path = synthetic_memories(entries, SyntheticConfig(dim=513), seed=seed)
    rng = np.random.default_rng(seed)
    with MemoryBank(paths["memory"], dim=513) as bank:
        batch = [MemoryEntry(z=torch.from_numpy(z[i]), instruction=f"task {path[i, 1]}", subgoal=f"sub-goal {path[i, 2]}",
                             actions=torch.from_numpy(rng.standard_normal((10, 7)).astype(np.float32)),
                             episode_id=f"synthetic-{i // 8}", step=i % 8, source="synthetic")
                 for i in range(entries)]
        bank.append_many(batch)
        for e in sorted({b.episode_id for b in batch}):
            bank.commit(e)
        bank.consolidate()
    return paths


def start_server(args: argparse.Namespace) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-c", "from echo_vla.cli import main; main()", "serve", "--policy", args.policy, "--port", "0",
           "--host", "127.0.0.1", "--seed", str(args.seed), "--workers", str(args.workers), "--log-level", "warning"]
    for flag in ("memory", "hae", "pathway", "variant"):
        if getattr(args, flag):
            cmd += [f"--{flag}", str(getattr(args, flag))]
    if args.policy != "linear":
        cmd += ["--judge", "client"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise RuntimeError(f"server exited: {proc.stderr.read() if proc.stderr else ''}")
        match = re.search(r"listening on (ws://\S+)", line)
        if match:
            print(line.strip(), file=sys.stderr)
            return proc, match.group(1)
    proc.kill()
    raise RuntimeError("server did not come up within 180 s")


def make_obs(rng: np.random.Generator, prompt: str, state_dim: int) -> dict:
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(state_dim).astype(np.float32),
        "prompt": prompt,
    }


def run_client(url: str, index: int, hz: float, seconds: float, episode_steps: int, mark_every: int, seed: int,
               start_at: float, out: dict) -> None:
    lat, infer, errors, kinds = [], [], 0, {}
    rng = np.random.default_rng(seed + index)
    client = PolicyClient(url, retry_s=10)
    state_dim = int(client.metadata.get("state_dim", 8))
    prompts = ["put the bowl on the plate", "open the top drawer and put the bowl inside"]
    obs = make_obs(rng, prompts[index % 2], state_dim)
    period = 1.0 / hz
    step, episode = 0, 0
    while time.perf_counter() < start_at:
        time.sleep(0.001)
    next_at, end_at = start_at, start_at + seconds
    while True:
        now = time.perf_counter()
        if now >= end_at:
            break
        if now < next_at:
            time.sleep(next_at - now)
        next_at += period
        obs["observation/state"] = rng.standard_normal(state_dim).astype(np.float32)
        msg = dict(obs, subgoal=f"mark {step}") if mark_every and step % mark_every == mark_every - 1 else obs
        t0 = time.perf_counter()
        try:
            reply = client.infer(msg)
            lat.append(1e3 * (time.perf_counter() - t0))
            infer.append(float(reply["server_timing"]["infer_ms"]))
        except (ServerError, OSError, Exception) as exc:  # counted, not fatal: the benchmark reports errors
            errors += 1
            kinds[type(exc).__name__] = kinds.get(type(exc).__name__, 0) + 1
            if not isinstance(exc, ServerError):
                client = PolicyClient(url, retry_s=5)
        step += 1
        if step % episode_steps == 0:
            try:
                client.end_episode(success=episode % 2 == 0)
            except Exception as exc:
                errors += 1
                kinds[type(exc).__name__] = kinds.get(type(exc).__name__, 0) + 1
            episode += 1
        # a late request is sent at once, without bursting to catch up on the missed slots
        next_at = max(next_at, time.perf_counter() - period)
    client.close()
    out[index] = {"latency_ms": lat, "infer_ms": infer, "errors": errors, "error_kinds": kinds, "episodes": episode}


def phase(url: str, clients: int, hz: float, seconds: float, episode_steps: int, mark_every: int, seed: int) -> dict:
    results: dict = {}
    start_at = time.perf_counter() + 1.0 + 0.1 * clients
    threads = [threading.Thread(target=run_client, args=(url, i, hz, seconds, episode_steps, mark_every, seed, start_at, results))
               for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 60)
    lat = np.concatenate([np.asarray(r["latency_ms"]) for r in results.values()]) if results else np.zeros(0)
    infer = np.concatenate([np.asarray(r["infer_ms"]) for r in results.values()]) if results else np.zeros(0)
    errors = sum(r["errors"] for r in results.values()) + (clients - len(results))
    kinds: dict = {}
    for r in results.values():
        for k, v in r["error_kinds"].items():
            kinds[k] = kinds.get(k, 0) + v

    def pct(x: np.ndarray, q: float) -> float | None:
        return round(float(np.percentile(x, q)), 3) if x.size else None

    return {
        "clients": clients, "hz": hz, "seconds": seconds, "requests": int(lat.size) + errors, "ok": int(lat.size),
        "errors": errors, "error_kinds": kinds,
        "achieved_hz_per_client": round(lat.size / seconds / clients, 3),
        "p50_ms": pct(lat, 50), "p90_ms": pct(lat, 90), "p99_ms": pct(lat, 99), "max_ms": pct(lat, 100),
        "mean_ms": round(float(lat.mean()), 3) if lat.size else None,
        "server_infer_p50_ms": pct(infer, 50), "server_infer_p99_ms": pct(infer, 99),
        "episodes_ended": sum(r["episodes"] for r in results.values()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="linear", help="TinyPi0 checkpoint folder, or 'linear'")
    p.add_argument("--memory", default=None, help="memory bank folder (ECHO)")
    p.add_argument("--hae", default=None)
    p.add_argument("--pathway", default=None)
    p.add_argument("--variant", default=None)
    p.add_argument("--prepare", type=Path, default=None, help="write untrained TinyPi0 + HAE + synthetic bank here")
    p.add_argument("--bank-entries", type=int, default=2000)
    p.add_argument("--mark-every", type=int, default=25, help="sub-goal mark every n steps (0: none)")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--hz", type=float, default=15.0)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--single-seconds", type=float, default=30.0, help="length of the single-client baseline")
    p.add_argument("--episode-steps", type=int, default=100)
    p.add_argument("--workers", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "serve_load.json")
    args = p.parse_args()
    if not 1 <= args.clients <= MAX_CLIENTS or not 0 < args.seconds <= MAX_SECONDS or not 0 < args.hz <= 100:
        p.error(f"clients must be 1..{MAX_CLIENTS}, seconds 0..{MAX_SECONDS}, hz 0..100")

    if args.prepare is not None:
        paths = prepare(args.prepare, args.bank_entries, args.seed)
        args.policy, args.hae, args.memory = str(paths["policy"]), str(paths["hae"]), str(paths["memory"])
        args.variant = args.variant or "echo"
    if args.policy == "linear":
        args.mark_every = 0
    load_before = os.getloadavg()
    proc, url = start_server(args)
    try:
        single = phase(url, 1, args.hz, args.single_seconds, args.episode_steps, args.mark_every, args.seed)
        print(f"single client: p50 {single['p50_ms']} ms, p99 {single['p99_ms']} ms, errors {single['errors']}",
              file=sys.stderr)
        load = phase(url, args.clients, args.hz, args.seconds, args.episode_steps, args.mark_every, args.seed)
        print(f"{args.clients} clients: p50 {load['p50_ms']} ms, p99 {load['p99_ms']} ms, errors {load['errors']}",
              file=sys.stderr)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            _, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, stderr = proc.communicate()
    result = {
        **{k: load[k] for k in ("clients", "hz", "seconds", "requests", "errors", "p50_ms", "p99_ms")},
        "single_client_p50_ms": single["p50_ms"],
        "single_client_p99_ms": single["p99_ms"],
        "p99_ratio_vs_single": round(load["p99_ms"] / single["p99_ms"], 3) if load["p99_ms"] and single["p99_ms"] else None,
        "target_met": bool(load["errors"] == 0 and single["p99_ms"] and load["p99_ms"] < 2 * single["p99_ms"]),
        "load": load,
        "single_client": single,
        "server_exit_code": proc.returncode,
        "policy": args.policy, "memory": args.memory, "hae": args.hae, "pathway": args.pathway,
        "variant": args.variant, "workers": args.workers, "mark_every": args.mark_every,
        "bank_entries": args.bank_entries if args.prepare else None, "untrained_stand_ins": args.prepare is not None,
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "processor": platform.processor(),
                    # the machine is shared: 1-minute load averages before and after tell how busy it was
                    "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("clients", "hz", "seconds", "requests", "errors", "p50_ms", "p99_ms",
                                             "single_client_p99_ms", "target_met")}))


if __name__ == "__main__":
    main()
