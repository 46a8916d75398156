"""Per-step overhead of ``EchoMemory.step`` (encode, retrieve, attend, gate, decode, inject).

A memory of ``--n`` entries is built from hierarchical synthetic hidden states (suite -> task -> sub-goal
clusters) encoded by the HAE; queries are fresh hidden states from the same hierarchy. Each timed call is
one full ``EchoMemory.step`` on a ``[1, L, D]`` prefix and a ``[1, 1 + H, D_expert]`` suffix, as in a control
loop (one lookup per action chunk). Reported numbers are medians over ``--repeats`` repetitions. Writes
``benchmarks/results/step_overhead.json``.

    .venv/bin/python benchmarks/step_overhead.py --n 100000 --cache /tmp/echo-step-cache
    .venv/bin/python benchmarks/step_overhead.py --n 100000 --cache /tmp/echo-step-cache --compare 4270c3a

``--compare REV`` times ``echo_vla.fusion`` at git revision REV in the same run (same inputs, interleaved)
and records the before/after ratio and the largest difference between their outputs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.numpy
import safetensors.torch
import torch
from tqdm import tqdm

from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable

# the trace's timings of the three stages; "other" is the rest of the call (trace, suffix + residual)
PARTS = ("encode", "retrieve", "fuse", "other")


def hierarchical_states(n: int, dim: int, branching=(8, 8, 16), spreads=(4.0, 2.0, 1.0), noise=0.3, seed=0,
                        hierarchy_seed=0) -> np.ndarray:
    """``[n, dim]`` hidden states around the leaves of a random suite/task/sub-goal hierarchy."""
    h = np.random.default_rng(hierarchy_seed)
    centers = np.zeros((1, dim))
    for b, s in zip(branching, spreads, strict=True):
        centers = np.repeat(centers, b, axis=0) + s * h.standard_normal((len(centers) * b, dim)) / np.sqrt(dim) * 4
    rng = np.random.default_rng(seed)
    leaf = rng.integers(len(centers), size=n)
    return (centers[leaf] + noise * rng.standard_normal((n, dim))).astype(np.float32)


def build_world(args: argparse.Namespace) -> tuple[HyperbolicAutoencoder, ConeTree, float, float]:
    """The HAE and the cone tree over ``args.n`` encoded states; from ``--cache`` when it holds them.

    The cache stores the HAE weights next to the tree, so a cached tree always matches the encoder that
    queries it (the HAE code may change between runs).
    """
    hae = HyperbolicAutoencoder(args.d, latent_dim=512, hidden_dim=args.hidden_dim, dropout=0.0).eval()
    with torch.no_grad():
        hae.log_alpha.fill_(0.0)  # alpha = 1: points spread over the manifold as a trained HAE's do
    width = "" if args.hidden_dim == 1024 else f"-hidden{args.hidden_dim}"
    cache = Path(args.cache) / f"n{args.n}-d{args.d}{width}-seed{args.seed}" if args.cache else None
    if cache is not None and (cache / "tree.safetensors").is_file() and (cache / "hae.safetensors").is_file():
        hae.load_state_dict(safetensors.torch.load_file(str(cache / "hae.safetensors")))
        meta = json.loads((cache / "meta.json").read_text())
        tree = ConeTree.from_arrays(safetensors.numpy.load_file(str(cache / "tree.safetensors")), ConeTreeConfig())
        return hae, tree, float(meta["encode_s"]), float(meta["build_s"])
    t0 = time.perf_counter()
    states = torch.from_numpy(hierarchical_states(args.n, args.d, seed=args.seed))
    hae.fit_normalizer(states[:10000])
    with torch.no_grad():
        z = torch.cat([hae.encode(states[i : i + 8192]) for i in range(0, args.n, 8192)]).numpy()
    t_encode = time.perf_counter() - t0
    t0 = time.perf_counter()
    tree = ConeTree.build(EntryTable.from_arrays(z))
    t_build = time.perf_counter() - t0
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        safetensors.torch.save_file({k: v.contiguous() for k, v in hae.state_dict().items()}, str(cache / "hae.safetensors"))
        safetensors.numpy.save_file(tree.to_arrays(), str(cache / "tree.safetensors"))
        (cache / "meta.json").write_text(json.dumps({"encode_s": t_encode, "build_s": t_build}))
    return hae, tree, t_encode, t_build


def fusion_at(rev: str) -> Any:
    """``echo_vla.fusion`` as it was at git revision ``rev``, imported under a private name.

    For ``--compare``: the old and the current pathway then run in one process on the same HAE, tree,
    weights and inputs, interleaved step by step, so machine load hits both alike.
    """
    root = Path(__file__).resolve().parents[1]
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=root, check=True, capture_output=True,
                         text=True).stdout.strip()
    files = subprocess.run(["git", "ls-tree", "--name-only", sha, "src/echo_vla/fusion/"], cwd=root, check=True,
                           capture_output=True, text=True).stdout.split()
    name = f"_echo_fusion_{sha}"
    pkg = Path(tempfile.mkdtemp(prefix="fusion-")) / name
    pkg.mkdir()
    for f in files:
        if f.endswith(".py"):
            text = subprocess.run(["git", "show", f"{sha}:{f}"], cwd=root, check=True, capture_output=True,
                                  text=True).stdout
            (pkg / Path(f).name).write_text(text.replace("echo_vla.fusion", name))
    sys.path.insert(0, str(pkg.parent))
    return importlib.import_module(name)


STATS = ("p50_ms", "p90_ms", "p99_ms", "mean_ms", "cpu_p50_ms", "cpu_p99_ms")


def summarise(times: list[float], parts: dict[str, list[float]], cpu: list[float]) -> dict[str, Any]:
    """Wall-clock percentiles of one repetition, the stages' medians, and the thread's CPU time per step
    (what the step costs when nothing else competes for the core)."""
    ms, cms = np.asarray(times), np.asarray(cpu)
    return {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()),
            "cpu_p50_ms": float(np.percentile(cms, 50)), "cpu_p99_ms": float(np.percentile(cms, 99)),
            "parts_p50_ms": {k: float(np.percentile(v, 50)) for k, v in parts.items()}}


def median_of(reps: list[dict[str, Any]]) -> dict[str, Any]:
    """Median over repetitions of every number in :func:`summarise`'s output."""
    out: dict[str, Any] = {k: float(np.median([r[k] for r in reps])) for k in STATS}
    out["parts_p50_ms"] = {k: float(np.median([r["parts_p50_ms"][k] for r in reps])) for k in reps[0]["parts_p50_ms"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="memories in the bank")
    ap.add_argument("--variant", default="echo", choices=["vanilla", "short_term", "flat_knn", "hyperbolic_knn",
                                                          "cone_tree", "echo"])
    ap.add_argument("--d", type=int, default=128, help="prefix width D (TinyPi0 default 128)")
    ap.add_argument("--hidden-dim", type=int, default=1024,
                    help="HAE hidden width (1024: the HAE's default; the demo pipeline uses 256)")
    ap.add_argument("--d-expert", type=int, default=64, help="suffix width D_expert (TinyPi0 default 64)")
    ap.add_argument("--prefix-len", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per repetition")
    ap.add_argument("--repeats", type=int, default=5, help="repetitions; the reported numbers are their medians")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="", help="folder to keep the encoded tree in between runs (rebuilt when absent)")
    ap.add_argument("--compare", default="", metavar="REV",
                    help="also time echo_vla.fusion at git revision REV, interleaved with the current one")
    ap.add_argument("--out", default="", help="result file (default benchmarks/results/step_overhead.json, "
                    "step_overhead_hidden{W}.json for another --hidden-dim)")
    args = ap.parse_args()
    if not args.out:
        name = "step_overhead.json" if args.hidden_dim == 1024 else f"step_overhead_hidden{args.hidden_dim}.json"
        args.out = str(Path(__file__).parent / "results" / name)
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit("--steps and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    hae, tree, t_encode, t_build = build_world(args)
    needs_memory = args.variant not in ("vanilla", "short_term")
    memory = tree if needs_memory else None
    echo = EchoMemory(hae, args.d_expert, memory=memory, config=EchoConfig(variant=args.variant))
    echo.eval()
    with torch.no_grad():
        echo.injector.proj.weight.normal_(0, 0.02)  # a trained pathway: the injection does real work
    runs = {"after": echo}
    if args.compare:
        old = fusion_at(args.compare)
        before = old.EchoMemory(hae, args.d_expert, memory=memory, config=old.EchoConfig(variant=args.variant)).eval()
        before.load_state_dict(echo.state_dict())
        runs = {"before": before, "after": echo}

    n_total = args.steps + args.warmup
    queries = torch.from_numpy(hierarchical_states(n_total, args.d, seed=args.seed + 1))
    gen = torch.Generator().manual_seed(args.seed + 2)
    hs = []
    for i in range(n_total):
        h = torch.randn(1, args.prefix_len, args.d, generator=gen) * 0.1
        h[0, -1] = queries[i]
        hs.append(h)
    mask = torch.ones(1, args.prefix_len, dtype=torch.bool)
    suffix = torch.randn(1, 1 + args.chunk, args.d_expert, generator=gen)
    reps: dict[str, list[dict[str, Any]]] = {k: [] for k in runs}
    max_diff = 0.0
    for _ in tqdm(range(args.repeats), desc="repetitions"):
        for e in runs.values():
            e.reset("benchmark")
        times: dict[str, list[float]] = {k: [] for k in runs}
        cpu: dict[str, list[float]] = {k: [] for k in runs}
        parts: dict[str, dict[str, list[float]]] = {k: {p: [] for p in PARTS} for k in runs}
        order = list(runs)
        with torch.no_grad():
            for i in range(n_total):
                outs = {}
                for k in order:
                    e = runs[k]
                    t, tc = time.perf_counter(), time.thread_time()
                    outs[k] = e.step(hs[i], mask, suffix)
                    dt, dtc = time.perf_counter() - t, time.thread_time() - tc
                    if i >= args.warmup:
                        ms = e.last_trace.get("ms", {})
                        times[k].append(dt * 1e3)
                        cpu[k].append(dtc * 1e3)
                        for p in PARTS[:3]:
                            parts[k][p].append(ms.get(p, 0.0))
                        parts[k]["other"].append(dt * 1e3 - sum(ms.get(p, 0.0) for p in PARTS[:3]))
                    if len(e.traces) > 256:
                        e.traces.clear()
                order.reverse()  # neither implementation always runs first (caches, frequency ramps)
                if "before" in outs:
                    max_diff = max(max_diff, float((outs["before"] - outs["after"]).abs().max()))
        for k in runs:
            reps[k].append(summarise(times[k], parts[k], cpu[k]))
    assert outs["after"].shape == suffix.shape
    res = median_of(reps["after"])
    result = {
        "benchmark": "step_overhead",
        "variant": args.variant,
        "n_memories": len(tree),
        **res,
        "repeats": args.repeats,
        "p50_ms_per_repeat": [r["p50_ms"] for r in reps["after"]],
        "budget_ms": 1000.0 / 15 * 0.03,
        "steps": args.steps,
        "D": args.d,
        "D_expert": args.d_expert,
        "hae_hidden_dim": args.hidden_dim,
        "latent_dim": 512,
        "k_ret": echo.config.k_ret,
        "beam_width": echo.config.beam_width,
        "tree": {"nodes": tree.num_nodes, "max_depth": tree.max_depth, "build_s": t_build, "encode_s": t_encode},
        "threads": args.threads,
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs".strip(),
        "load_avg_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }
    if args.compare:
        b = median_of(reps["before"])
        result["compare"] = {
            "before_rev": args.compare,
            "before": b,
            "after": res,
            "before_p50_ms_per_repeat": [r["p50_ms"] for r in reps["before"]],
            "speedup_p50": b["p50_ms"] / res["p50_ms"],
            "speedup_p99": b["p99_ms"] / res["p99_ms"],
            "max_abs_diff_suffix": max_diff,
        }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    show = ("variant", "n_memories", "p50_ms", "p99_ms", "cpu_p50_ms", "parts_p50_ms", "load_avg_1min", "compare")
    print(json.dumps({k: result[k] for k in show if k in result}, indent=1))


if __name__ == "__main__":
    main()
