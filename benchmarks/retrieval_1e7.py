"""Retrieval at 1e7 memories in 24 GB (issue 17, goal 4): a bank too big to build in memory twice.

``z`` alone is 1e7 x 513 float32 = 20.5 GB, so every step works from files:

1. the memories (``benchmarks/retrieval.py``'s generators, the same seeds) are generated into ``WORK/input.npy``
   chunk by chunk (kept for reruns; ``--regenerate`` makes them again);
2. ``ConeTree.build_partitioned`` builds the tree: its top fitted on a sample, rows routed to partitions of
   ``--part-rows``, each split in memory, the entries written in leaf order to ``WORK/build/z.npy``, then the int8
   leaf codes (5.1 GB) the search scans;
3. the exact top-10 of every query by the time-flipped inner product (exact Lorentz kNN), one pass over the
   tree's ``z`` in chunks;
4. ``MemoryBank.from_tree`` writes the bank (``WORK/bank``: ~26 GB, streamed), the build's ``z.npy`` is deleted;
5. the bank is opened with ``verify="quick"`` (after the page cache is dropped where this process may) and
   with the full SHA-256 check, and searched on one thread, one query at a time: a first pass over the queries
   (their rows of ``z`` and codes read from disk as they are touched) and a repeat pass.

Rows (``method`` ``cone_tree``, ``n`` 1e7, with ``pass`` ``first`` / ``repeat``) are merged into --out, replacing
earlier 1e7 rows of the same dataset. Takes ~12 min on 2 cores (7-10 more to generate the memories the first
time); needs ~70 GB free in WORK, and leaves the input (20.5 GB) and the bank (27 GB) there: ``--search-only``
searches that bank again (its exact top-K is kept in ``WORK/gt.npy``, what the build measured in
``WORK/build.json``).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/retrieval_1e7.py --work /var/tmp/echo-1e7
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from retrieval import (  # noqa: E402
    DATASETS,
    K,
    build_threads,
    cone_settings,
    cpu_name,
    flip,
    log,
    one_thread,
    parse_budgets,
)

from echo_vla import geometry as G  # noqa: E402
from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable, MemoryBank  # noqa: E402
from echo_vla.memory.synthetic import synthetic_memories  # noqa: E402


def rss_gb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20, 2)


def drop_page_cache() -> bool:
    """Drop the page cache (root only), so that an open and a first search read from disk."""
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def generate(path: Path, n: int, dataset: str, dim: int) -> float:
    meta = path.with_suffix(".json")
    want = {"n": n, "dataset": dataset, "dim": dim, "seed": 0}
    if path.exists() and meta.exists() and json.loads(meta.read_text()) == want:
        log(f"reusing {path}")
        return 0.0
    make_cfg, hseed = DATASETS[dataset]
    t0 = time.perf_counter()
    tmp = path.with_name(path.name + ".tmp.npy")
    z = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(n, dim))
    synthetic_memories(n, make_cfg(dim), seed=0, hierarchy_seed=hseed, out=z)
    z.flush()
    del z
    os.replace(tmp, path)
    meta.write_text(json.dumps(want))
    secs = time.perf_counter() - t0
    log(f"generated {n} memories in {secs:.0f} s")
    return secs


def ground_truth(z: np.ndarray, q: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """Exact top-K rows of ``z`` for every query (time-flipped inner product), one pass over ``z``."""
    qf = torch.from_numpy(flip(q)).T.contiguous()
    best_v = torch.full((len(q), K), -np.inf, dtype=torch.float32)
    best_i = torch.zeros((len(q), K), dtype=torch.int64)
    for a in range(0, len(z), chunk):
        block = torch.from_numpy(np.array(z[a: a + chunk]))
        v, i = torch.topk(block @ qf, K, dim=0)
        cand_v = torch.cat([best_v, v.T], 1)
        cand_i = torch.cat([best_i, i.T + a], 1)
        top = torch.topk(cand_v, K, dim=1)
        best_v, best_i = top.values, torch.gather(cand_i, 1, top.indices)
    gt = best_i.numpy()
    for j in range(min(3, len(q))):  # the flipped product ranks as the geodesic distance does
        rows = np.sort(gt[j])
        d = G.dist(torch.from_numpy(np.array(z[rows])), torch.from_numpy(q[j]).expand(len(rows), -1))
        far = float(d.max())
        others = np.setdiff1d(np.random.default_rng(j).choice(len(z), min(2000, len(z)), replace=False), rows)
        sample = np.array(z[np.sort(others)])  # rows outside the top-K are no nearer than its farthest
        d_other = G.dist(torch.from_numpy(sample), torch.from_numpy(q[j]).expand(len(sample), -1))
        assert float(d_other.min()) >= far - 1e-4, "time-flipped MIPS disagrees with exact Lorentz kNN"
    return gt


def measure(retr: ConeTreeRetriever, queries: np.ndarray, gt: np.ndarray) -> dict:
    times, rec, scanned = [], [], []
    for q, g in zip(queries, gt, strict=True):
        t0 = time.perf_counter_ns()
        res = retr.search(q, K)
        rows = res.entries[0].rows
        times.append((time.perf_counter_ns() - t0) / 1e6)
        rec.append(len(set(rows.tolist()) & set(g.tolist())) / K)
        scanned.append(res.trace[0]["candidates"])
    return {"recall_at_10": round(float(np.mean(rec)), 4), "p50_ms": round(float(np.percentile(times, 50)), 4),
            "p99_ms": round(float(np.percentile(times, 99)), 4), "queries": len(queries),
            "scanned": round(float(np.mean(scanned)), 1)}


def build_phase(args, work: Path, q: np.ndarray) -> dict:
    """Generate (or reuse) the memories, build the tree, the exact top-K and the bank; returns what was
    measured (also written to ``WORK/build.json``, with the exact top-K rows in ``WORK/gt.npy``)."""
    inp = work / f"input-{args.dataset}-{args.n}.npy"
    if args.regenerate and inp.exists():
        inp.unlink()
    gen_s = generate(inp, args.n, args.dataset, args.dim)
    for d in (work / "build", work / "bank"):
        if d.exists():
            shutil.rmtree(d)
    t0 = time.perf_counter()
    table = EntryTable.from_arrays(np.load(inp, mmap_mode="r"))
    table_s = time.perf_counter() - t0
    log(f"entry table over the mapped input: {table_s:.1f} s (ids made)")
    config = ConeTreeConfig()
    t0 = time.perf_counter()
    with build_threads(args.build_threads):
        tree = ConeTree.build_partitioned(table, config, workdir=work / "build", part_rows=args.part_rows,
                                          progress=log)
    build_s = time.perf_counter() - t0
    del table
    gc.collect()
    stats = tree.stats()
    log(f"built in {build_s:.0f} s: {stats}; peak RSS {rss_gb()} GB")
    t0 = time.perf_counter()
    gt = ground_truth(tree.table.z, q)
    gt_s = time.perf_counter() - t0
    log(f"exact top-{K} of {len(q)} queries in {gt_s:.0f} s")
    gt_ids = [tree.table.ids[int(r)] for r in gt[0]]
    t0 = time.perf_counter()
    MemoryBank.from_tree(work / "bank", tree).close()
    save_s = time.perf_counter() - t0
    del tree
    gc.collect()
    shutil.rmtree(work / "build")
    bank_bytes = sum(f.stat().st_size for f in (work / "bank").rglob("*") if f.is_file())
    log(f"bank written in {save_s:.0f} s ({bank_bytes / 1e9:.1f} GB)")
    np.save(work / "gt.npy", gt)
    info = {"n": args.n, "dataset": args.dataset, "queries": len(q), "build_s": round(build_s, 1),
            "build": "ConeTree.build_partitioned", "part_rows": args.part_rows, "build_threads": args.build_threads,
            "tree": stats, "config": config.to_dict(), "bank_bytes": bank_bytes, "bank_save_s": round(save_s, 1),
            "generate_s": round(gen_s, 1), "table_s": round(table_s, 1), "ground_truth_s": round(gt_s, 1),
            "build_peak_rss_gb": rss_gb(), "gt0_ids": gt_ids, "query_seed": args.query_seed, "built": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (work / "build.json").write_text(json.dumps(info, indent=1))
    return info


def search_phase(args, work: Path, q: np.ndarray, info: dict) -> list[dict]:
    """Open the bank (quick and full check, page cache dropped before each) and search it: per beam, a first
    pass over the queries after the page cache is dropped, then a repeat pass. Queries of another
    ``--query-seed`` than the build's (held out, to choose settings on) get their exact top-K here, one pass
    over the bank's ``z`` (``WORK/gt-seed{S}.npy``, kept)."""
    held_out = args.query_seed != info.get("query_seed", 1)
    gt_path = work / (f"gt-seed{args.query_seed}.npy" if held_out else "gt.npy")
    gt = np.load(gt_path) if gt_path.exists() else None
    opens = {}
    for mode in ("quick", True):
        cold = drop_page_cache()
        t0 = time.perf_counter()
        bank = MemoryBank.open(work / "bank", verify=mode)
        opens["quick" if mode == "quick" else "full"] = {"s": round(time.perf_counter() - t0, 2), "cold": cold}
        if mode == "quick":
            bank.close()
    log(f"bank open: {opens}")
    tree = bank.tree
    if gt is None:  # held-out queries met for the first time
        t0 = time.perf_counter()
        gt = ground_truth(tree.table.z, q)
        np.save(gt_path, gt)
        log(f"exact top-{K} of {len(q)} held-out queries (seed {args.query_seed}) in {time.perf_counter() - t0:.0f} s")
    elif not held_out:
        assert [tree.table.ids[int(r)] for r in gt[0]] == info["gt0_ids"]  # the bank keeps the tree's row order
    run = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    base = {k: v for k, v in info.items() if k != "gt0_ids"}
    base.update({"method": "cone_tree", "rank": "cone", "run": run, "bank_open_s": opens, "hits_via": "EntryList.rows",
                 "query_seed": args.query_seed})
    rows = []
    for beam, leaves, setting in cone_settings(args.beams, args.leaf_budgets):
        retr = ConeTreeRetriever(tree, beam_width=beam, count_hits=False, max_leaves=leaves)
        for pas in ("first", "repeat"):
            cold = drop_page_cache() if pas == "first" else False
            retr.warmup()  # the kernel (compiled once), one search of row 0
            m = measure(retr, q, gt)
            rows.append({**base, "param": f"{setting},{pas}", "beam_width": beam, "max_leaves": leaves, "pass": pas,
                         "page_cache_dropped_before": cold, **m})
            log(f"{setting} {pas}: recall {m['recall_at_10']} p50 {m['p50_ms']} ms p99 {m['p99_ms']} ms "
                f"({m['scanned']:.0f} entries scanned)")
    bank.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--dataset", choices=sorted(DATASETS), default="echo")
    ap.add_argument("--dim", type=int, default=513)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--query-seed", type=int, default=1, help="seed of the queries (1: the benchmark's; another, with "
                    "--search-only and an --out of its own, for held-out queries to choose settings on)")
    ap.add_argument("--beams", type=int, nargs="+", default=[4, 6, 8, 12, 16])
    ap.add_argument("--leaf-budgets", nargs="*", default=["16:16", "16:24", "20:20", "20:24", "24:24", "24:28", "28:28", "24:32", "32:24"],
                    help="BEAM:LEAVES settings searched after --beams (ConeTreeRetriever max_leaves)")
    ap.add_argument("--part-rows", type=int, default=1 << 20)
    ap.add_argument("--build-threads", type=int, default=2)
    ap.add_argument("--work", required=True, help="working directory (~70 GB free)")
    ap.add_argument("--regenerate", action="store_true", help="generate the memories even if WORK has them")
    ap.add_argument("--search-only", action="store_true", help="search the bank an earlier run left in WORK")
    ap.add_argument("--out", default="benchmarks/results/retrieval.json")
    args = ap.parse_args()
    parse_budgets(args.leaf_budgets)  # a bad setting stops here, not after the build
    one_thread()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    load0 = [round(x, 2) for x in os.getloadavg()]
    t_all = time.perf_counter()
    make_cfg, hseed = DATASETS[args.dataset]
    if args.query_seed == 0:
        raise SystemExit("--query-seed 0 is the memories' own seed: the queries would be stored rows")
    q, _ = synthetic_memories(args.queries, make_cfg(args.dim), seed=args.query_seed, hierarchy_seed=hseed)
    if args.search_only:
        if not (work / "build.json").exists() or not (work / "bank" / "bank.json").exists():
            raise SystemExit(f"--search-only: no bank and build.json in {work} (run without it first)")
        info = json.loads((work / "build.json").read_text())
        if args.query_seed != info.get("query_seed", 1) and Path(args.out).resolve() == (
                Path(__file__).resolve().parent / "results" / "retrieval.json"):
            raise SystemExit("--query-seed other than the build's: give --out a file of its own (the held-out rows "
                             "must not replace the benchmark's)")
        if (info["n"], info["dataset"], info["queries"]) != (args.n, args.dataset, len(q)):
            raise SystemExit(f"--search-only: {work} holds n={info['n']} {info['dataset']} ({info['queries']} queries)")
    else:
        if args.query_seed != 1:
            raise SystemExit("--query-seed other than 1 only with --search-only (the build measures the benchmark's "
                             "queries)")
        info = build_phase(args, work, q)
    rows = search_phase(args, work, q, info)
    cpu = cpu_name()
    meta = {"peak_rss_gb": rss_gb(), "load_1m": [load0[0], round(os.getloadavg()[0], 2)],
            "seconds": round(time.perf_counter() - t_all, 1), "cpu": cpu, "cores": os.cpu_count()}
    for r in rows:
        r.update(meta)
    out = Path(args.out)
    kept = [r for r in json.loads(out.read_text())
            if not (r["n"] == args.n and r.get("dataset", "echo") == args.dataset)] if out.exists() else []
    out.write_text(json.dumps(kept + rows, indent=1))  # appended: the other rows keep their order
    log(f"done in {meta['seconds']:.0f} s; peak RSS {meta['peak_rss_gb']} GB; rows merged into {out}")


if __name__ == "__main__":
    main()
