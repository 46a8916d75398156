"""Per-step overhead of ``EchoMemory.step`` (encode, retrieve, attend, gate, decode, inject).

A memory of ``--n`` entries is built from hierarchical synthetic hidden states (suite -> task -> sub-goal
clusters) encoded by the HAE; queries are fresh hidden states from the same hierarchy. Each timed call is
one full ``EchoMemory.step`` on a ``[1, L, D]`` prefix and a ``[1, 1 + H, D_expert]`` suffix, as in a control
loop (one lookup per action chunk). Writes ``benchmarks/results/step_overhead.json``.

    .venv/bin/python benchmarks/step_overhead.py --n 100000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, EntryTable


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="memories in the bank")
    ap.add_argument("--variant", default="echo", choices=["vanilla", "short_term", "flat_knn", "hyperbolic_knn",
                                                          "cone_tree", "echo"])
    ap.add_argument("--d", type=int, default=128, help="prefix width D (TinyPi0 default 128)")
    ap.add_argument("--d-expert", type=int, default=64, help="suffix width D_expert (TinyPi0 default 64)")
    ap.add_argument("--prefix-len", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "step_overhead.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    hae = HyperbolicAutoencoder(args.d, latent_dim=512, hidden_dim=1024, dropout=0.0).eval()
    with torch.no_grad():
        hae.log_alpha.fill_(0.0)  # alpha = 1: points spread over the manifold as a trained HAE's do
    t0 = time.perf_counter()
    states = torch.from_numpy(hierarchical_states(args.n, args.d, seed=args.seed))
    hae.fit_normalizer(states[:10000])
    with torch.no_grad():
        z = torch.cat([hae.encode(states[i : i + 8192]) for i in range(0, args.n, 8192)]).numpy()
    t_encode = time.perf_counter() - t0
    t0 = time.perf_counter()
    tree = ConeTree.build(EntryTable.from_arrays(z))
    t_build = time.perf_counter() - t0
    needs_memory = args.variant not in ("vanilla", "short_term")
    echo = EchoMemory(hae, args.d_expert, memory=tree if needs_memory else None, config=EchoConfig(variant=args.variant))
    echo.eval()
    with torch.no_grad():
        echo.injector.proj.weight.normal_(0, 0.02)  # a trained pathway: the injection does real work

    queries = torch.from_numpy(hierarchical_states(args.steps + args.warmup, args.d, seed=args.seed + 1))
    mask = torch.ones(1, args.prefix_len, dtype=torch.bool)
    suffix = torch.randn(1, 1 + args.chunk, args.d_expert)
    echo.reset("benchmark")
    times, parts = [], {"encode": [], "retrieve": [], "fuse": []}
    with torch.no_grad():
        for i in range(args.steps + args.warmup):
            h = torch.randn(1, args.prefix_len, args.d) * 0.1
            h[0, -1] = queries[i]
            t = time.perf_counter()
            out = echo.step(h, mask, suffix)
            dt = time.perf_counter() - t
            if i >= args.warmup:
                times.append(dt * 1e3)
                for k in parts:
                    parts[k].append(echo.last_trace.get("ms", {}).get(k, 0.0))
            if len(echo.traces) > 256:
                echo.traces.clear()
    assert out.shape == suffix.shape
    ms = np.asarray(times)
    result = {
        "benchmark": "step_overhead",
        "variant": args.variant,
        "n_memories": len(tree),
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "parts_p50_ms": {k: float(np.percentile(v, 50)) for k, v in parts.items()},
        "budget_ms": 1000.0 / 15 * 0.03,
        "steps": args.steps,
        "D": args.d,
        "D_expert": args.d_expert,
        "k_ret": echo.config.k_ret,
        "beam_width": echo.config.beam_width,
        "tree": {"nodes": tree.num_nodes, "max_depth": tree.max_depth, "build_s": t_build, "encode_s": t_encode},
        "threads": args.threads,
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs".strip(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("variant", "n_memories", "p50_ms", "p99_ms", "parts_p50_ms", "tree")},
                     indent=1))


if __name__ == "__main__":
    main()
