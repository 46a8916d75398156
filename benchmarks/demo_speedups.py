"""Side-by-side timings of the two bit-identical speed-ups of the demo (BENCHMARKS.md "The demo pipeline"):

* Meta-World steps with ``MetaWorldEnv(fast_contacts=False / True)`` and, with the fast contact test on,
  ``fast_obs=False / True`` (eight tasks x 3 variants x 150 noisy expert steps each, the same actions for
  both), and whether the trajectories are identical;
* memory-pathway training with ``PathwayTrainConfig(cache_prefix=False / True)`` on a memory-matters run
  folder (its policy, HAE and training bank; 150 steps on 200 pathway demos), alternating the two twice, and
  whether the validation losses are identical.

    python benchmarks/demo_speedups.py --run runs/demo/memory_matters
    python benchmarks/demo_speedups.py --env-only     # the two Meta-World flags alone (no run folder needed)
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TASKS = ["reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3", "button-press-topdown-v3",
         "window-open-v3", "drawer-open-v3"]


def time_env_flag(flag: str, steps: int = 150, variants: int = 3, **fixed: bool) -> dict:
    """Meta-World steps with ``MetaWorldEnv(**{flag: False / True}, **fixed)``, the same actions for both."""
    from echo_vla.envs.metaworld import MetaWorldEnv, MetaWorldExpert

    seconds, identical = {False: 0.0, True: 0.0}, True
    for task in TASKS:
        runs = {}
        for fast in (False, True):
            env, expert, rng, states = MetaWorldEnv(task, max_steps=steps, **{flag: fast}, **fixed), \
                MetaWorldExpert(task), np.random.default_rng(0), []
            t0 = time.perf_counter()
            for v in range(variants):
                obs = env.reset(seed=v, init_state=v)
                for _ in range(steps):
                    obs, reward, _, _ = env.step(expert(obs) + rng.normal(0.0, 0.3, 4))
                    states.append((env._last_raw.copy(), reward))
            seconds[fast] += time.perf_counter() - t0
            env.close()
            runs[fast] = states
        identical &= all(np.array_equal(a[0], b[0]) and a[1] == b[1] for a, b in zip(runs[False], runs[True], strict=True))
    return {"slow_s": round(seconds[False], 2), "fast_s": round(seconds[True], 2),
            "speedup": round(seconds[False] / seconds[True], 2), "identical": bool(identical),
            "steps": len(TASKS) * variants * steps}


def time_pathway(run: Path, steps: int = 150, demos: int = 200) -> dict:
    from echo_vla.envs import read_episodes
    from echo_vla.eval import memory_matters as mm
    from echo_vla.hae import load_hae
    from echo_vla.memory.store import MemoryBank
    from echo_vla.policies.tiny_pi0 import TinyPi0
    from echo_vla.training import PathwayTrainConfig, train_memory_pathway

    cfg = mm.MemoryMattersConfig()
    policy = TinyPi0.load(run / "policy" / "policy").eval()
    hae = load_hae(run / "hae" / "first_frame")

    def hidden(role: str) -> list:
        return mm.with_policy_hidden(policy, list(read_episodes(mm.role_demo_dir(run, role))))

    train, val = hidden("pathway")[:demos], hidden("val")
    tmp = Path(tempfile.mkdtemp())
    shutil.copytree(run / "memory" / "first_frame_train", tmp / "bank", ignore=shutil.ignore_patterns(".lock"))
    bank = MemoryBank.open(tmp / "bank")
    rows = []
    try:
        for cache in (False, True, False, True):
            torch.manual_seed(0)
            echo = mm._echo(hae, policy, bank, "echo", 1.0, cfg)
            t0 = time.perf_counter()
            hist = train_memory_pathway(echo, policy, train, PathwayTrainConfig(
                steps=steps, batch_size=64, lr=3e-4, eval_every=steps, cache_prefix=cache), val_episodes=val)
            rows.append({"cache_prefix": cache, "seconds": round(time.perf_counter() - t0, 2),
                         "val_loss": hist["val_loss"][-1]})
    finally:
        bank.close()
        shutil.rmtree(tmp, ignore_errors=True)
    slow = [r["seconds"] for r in rows if not r["cache_prefix"]]
    fast = [r["seconds"] for r in rows if r["cache_prefix"]]
    return {"rows": rows, "speedup": round(sum(slow) / sum(fast), 2),
            "identical": len({r["val_loss"] for r in rows}) == 1}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=Path("runs/demo/memory_matters"),
                    help="a memory-matters run folder (make demo)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/demo_speedups.json"))
    ap.add_argument("--env-only", action="store_true", help="time the Meta-World flags only")
    args = ap.parse_args()
    if not args.env_only:
        for stage in ("policy", "hae", "memory", "role_demos"):
            if not (args.run / stage / "stage.json").is_file():
                raise SystemExit(f"{args.run} has no finished {stage!r} stage: run the benchmark (make demo) first")
    torch.set_num_threads(1)
    out = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "contacts": time_env_flag("fast_contacts", fast_obs=False),
           "obs": time_env_flag("fast_obs", fast_contacts=True)}
    if args.env_only:  # printed only: the results file keeps the run with the pathway rows
        print(json.dumps(out, indent=1))
        return
    out["pathway"] = time_pathway(args.run)
    print(json.dumps(out, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))

if __name__ == "__main__":
    main()
