"""The cone tree and usearch-Lorentz at one N, measured interleaved: one process, the same queries in
alternating rounds (BENCHMARKS.md's "Interleaved at 1e6" table; ``retrieval.py`` measures engine after
engine). Data, ground truth and the usearch metric as in ``retrieval.py``; rows go to OUT (JSON) with
``,interleaved`` in ``param``, to be merged into ``benchmarks/results/retrieval.json`` by hand.

    BEAMS="8 12 16" BUDGETS="16:12 16:16" EFS="16 32 64" OPENBLAS_NUM_THREADS=1 \\
        .venv/bin/python benchmarks/retrieval_interleaved.py echo 1000000 2 /tmp/interleaved_1e6.json
        # dataset, N, usearch build threads, OUT; BUDGETS: BEAM:LEAVES (ConeTreeRetriever max_leaves)
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import retrieval as B  # noqa: E402
from usearch.index import Index  # noqa: E402

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable  # noqa: E402
from echo_vla.memory.synthetic import synthetic_memories  # noqa: E402


def recall(hits: list, gt: np.ndarray) -> float:
    return float(np.mean([len(set(np.asarray(h).tolist()) & set(g.tolist())) / B.K
                          for h, g in zip(hits, gt, strict=True)]))


def main() -> None:
    ds, n, threads, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    run = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    make_cfg, hseed = B.DATASETS[ds]
    cfg = make_cfg(513)
    z, _ = synthetic_memories(n, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(200, cfg, seed=1, hierarchy_seed=hseed)
    gt = B.ground_truth(z, q)
    t0 = time.perf_counter()
    tree = ConeTree.build(EntryTable.from_arrays(z, ids=[str(i) for i in range(n)]), ConeTreeConfig(seed=0))
    tree_build = round(time.perf_counter() - t0, 1)
    B.log(f"tree build+codes {tree_build} s, load {os.getloadavg()}")
    id_of_row = np.array([int(s) for s in tree.table.ids])
    metric = B.lorentz_metric(513)
    u = Index(ndim=513, metric=metric, dtype="f32", connectivity=16, expansion_add=128)
    t0 = time.perf_counter()
    u.add(np.arange(n), z, threads=threads)
    us_build = round(time.perf_counter() - t0, 1)
    B.log(f"usearch build {us_build} s ({threads} threads), load {os.getloadavg()}")
    searches = {}
    settings = B.cone_settings(os.environ.get("BEAMS", "4 6 8 12").split(), os.environ.get("BUDGETS", "").split())
    for bw, leaves, param in settings:
        r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False, max_leaves=leaves)
        searches[("cone_tree", param)] = lambda x, r=r: id_of_row[r.search(x, B.K).entries[0].rows]
    for ef in [int(e) for e in os.environ.get("EFS", "16 32 64").split()]:
        def search_u(x, ef=ef):
            u.expansion_search = ef
            return u.search(x, B.K, threads=1).keys
        searches[("usearch_lorentz", f"M=16,ef={ef}")] = search_u
    times: dict = {k: [] for k in searches}
    hits: dict = {k: [] for k in searches}
    for f in searches.values():
        for x in q[:5]:
            f(x)
    load0 = os.getloadavg()[0]
    for rnd in range(3):
        for key, f in searches.items():
            for x in q:
                t1 = time.perf_counter_ns()
                h = f(x)
                times[key].append((time.perf_counter_ns() - t1) / 1e6)
                if rnd == 0:
                    hits[key].append(h)
    load1 = os.getloadavg()[0]
    rows = []
    for (method, param), t in times.items():
        row = {"method": method, "n": n, "param": param + ",interleaved", "recall_at_10": round(recall(hits[(method, param)], gt), 4),
               "p50_ms": round(float(np.median(t)), 4), "p99_ms": round(float(np.percentile(t, 99)), 4),
               "build_s": tree_build if method == "cone_tree" else us_build, "dataset": ds, "queries": len(q),
               "run": run, "interleaved": "3 alternating rounds of the queries, cone tree and usearch in one process",
               "measured_beside": "usearch_lorentz" if method == "cone_tree" else "cone_tree",
               "load_1m": [round(load0, 2), round(load1, 2)], "build_threads": 1 if method == "cone_tree" else threads}
        if method == "cone_tree":
            bw, leaves = next((bw, leaves) for bw, leaves, name in settings if name == param)
            row.update(rank="cone", hits_via="EntryList.rows", beam_width=bw, max_leaves=leaves)
        rows.append(row)
        B.log(f"{method:16s} {param:27s} recall {row['recall_at_10']:.3f} p50 {row['p50_ms']:.3f} p99 {row['p99_ms']:.3f}")
    Path(out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
