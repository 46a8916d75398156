"""Grown vs fresh recall across build seeds (issue 17, goal 2: "recall after growing the last 10% within 0.005
of a fresh build").

One fresh build and one grown tree give one number each, and a fresh build's recall moves between 2-means seeds
(docs/memory.md). This script compares them paired by seed: for each seed ``s`` the tree built over all N with
``ConeTreeConfig(seed=s)`` and the tree built with the same seed over the first 90%, grown by single-entry
insertion (Eq. 4, ``LiveConeTree.insert_arrays``) by the last 10%, both searched with the same queries (seed 1,
not among the memories) at the same beam widths (default ranking). Printed and written per beam: each
tree's recall@10 per seed and its mean, the spread of the fresh builds (min-max), and grown - fresh with a 95%
t-interval over the seeds. Timings are not measured here.

    .venv/bin/python benchmarks/grown_vs_fresh.py --n 1000000 --datasets echo alt --seeds $(seq 0 19) \
        --queries 1000 --out benchmarks/results/grown_vs_fresh_1e6.json      # ~40 min on 2 cores
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from retrieval import DATASETS, K, build_threads, ground_truth, log, one_thread, write_json  # noqa: E402

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable  # noqa: E402
from echo_vla.memory.live import LiveConeTree  # noqa: E402

# 97.5% quantiles of Student's t for 1..30 degrees of freedom (scipy is an optional extra); 1.96 beyond
_T975 = dict(enumerate((12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
                        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
                        2.060, 2.056, 2.052, 2.048, 2.045, 2.042), start=1))


def per_query_recall(tree, q: np.ndarray, gt: np.ndarray, beam: int) -> np.ndarray:
    r = ConeTreeRetriever(tree, beam_width=beam, count_hits=False)
    out = np.zeros(len(q))
    for i, x in enumerate(q):
        hits = [int(h) for h in r.search(x, K).entries[0].ids]
        out[i] = len(set(hits) & set(gt[i].tolist())) / K
    return out


def t_interval(d: np.ndarray) -> tuple[float, float, float]:
    """Mean and 95% t-interval of ``d`` (one value per seed)."""
    m = float(d.mean())
    if d.size < 2:
        return m, float("nan"), float("nan")
    h = _T975.get(d.size - 1, 1.96) * float(d.std(ddof=1)) / math.sqrt(d.size)
    return m, m - h, m + h


def run(dataset: str, args) -> list[dict]:
    make_cfg, hseed = DATASETS[dataset]
    cfg = make_cfg(args.dim)
    from echo_vla.memory.synthetic import synthetic_memories

    n = args.n
    n0 = int(round(0.9 * n))
    log(f"{dataset}: generating {n} memories and {args.queries} queries")
    z, _ = synthetic_memories(n, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(args.queries, cfg, seed=1, hierarchy_seed=hseed)
    gt = ground_truth(z, q)
    ids = [str(i) for i in range(n)]
    rec = {("fresh", b): [] for b in args.beams} | {("grown", b): [] for b in args.beams}
    for s in args.seeds:
        t0 = time.perf_counter()
        with build_threads(args.build_threads):
            fresh = ConeTree.build(EntryTable.from_arrays(z, ids=ids), ConeTreeConfig(seed=s))
        for b in args.beams:
            rec[("fresh", b)].append(per_query_recall(fresh, q, gt, b))
        del fresh
        gc.collect()  # the fresh tree's buffers go before the base is built (peak ~12 GB at 1e6)
        with build_threads(args.build_threads):
            base = ConeTree.build(EntryTable.from_arrays(z[:n0], ids=ids[:n0]), ConeTreeConfig(seed=s))
        live = LiveConeTree.from_tree(base, reserve=n - n0)
        del base
        for a in range(n0, n, 64):
            live.insert_arrays(z[a: min(n, a + 64)], ids=ids[a: min(n, a + 64)])
        for b in args.beams:
            rec[("grown", b)].append(per_query_recall(live, q, gt, b))
        del live
        gc.collect()
        log(f"  seed {s}: " + "  ".join(
            f"beam {b} fresh {rec[('fresh', b)][-1].mean():.4f} grown {rec[('grown', b)][-1].mean():.4f}"
            for b in args.beams) + f"  ({time.perf_counter() - t0:.0f} s)")
    rows = []
    for b in args.beams:
        f = np.stack(rec[("fresh", b)])  # [seeds, queries]
        g = np.stack(rec[("grown", b)])
        fm, gm = f.mean(1), g.mean(1)
        m, lo, hi = t_interval(gm - fm)
        rows.append({"dataset": dataset, "n": n, "n_base": n0, "beam_width": b, "rank": "cone",
                     "seeds": list(args.seeds), "queries": len(q),
                     "fresh_recall_per_seed": [round(float(x), 4) for x in fm],
                     "grown_recall_per_seed": [round(float(x), 4) for x in gm],
                     "fresh_mean": round(float(fm.mean()), 4), "grown_mean": round(float(gm.mean()), 4),
                     "fresh_spread": [round(float(fm.min()), 4), round(float(fm.max()), 4)],
                     "grown_minus_fresh": round(m, 4), "ci95": [round(lo, 4), round(hi, 4)]})
        log(f"  beam {b}: fresh {fm.mean():.4f} (seeds {fm.min():.4f}-{fm.max():.4f}), grown {gm.mean():.4f} "
            f"(seeds {gm.min():.4f}-{gm.max():.4f}); grown - fresh {m:+.4f} [95% CI {lo:+.4f}, {hi:+.4f}]")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--datasets", nargs="+", default=["echo", "alt"], choices=sorted(DATASETS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--beams", type=int, nargs="+", default=[4, 8, 12])
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--dim", type=int, default=513)
    ap.add_argument("--build-threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/grown_vs_fresh_1e6.json")
    args = ap.parse_args()
    if args.n < 1000:
        raise SystemExit(f"--n must be >= 1000 (90% are built, 10% inserted), got {args.n}")
    if len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"--seeds must be distinct, got {args.seeds}")
    one_thread()
    rows = [r for d in args.datasets for r in run(d, args)]
    write_json(args.out, rows)


if __name__ == "__main__":
    main()
