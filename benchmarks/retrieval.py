"""Retrieval quality and single-query latency: ECHO's cone tree vs the engines a user would pick instead.

Hierarchical synthetic memories (``echo_vla.memory.synthetic``, 513-d Lorentz vectors, float32) and held-out
queries from the same hierarchy. Ground truth: exact Lorentz kNN (checked against ``geometry.dist``).
Exact Lorentz kNN is maximum-inner-product search with the query's time coordinate negated,
``q' = (-q0, q1..qn)``: the flat, FAISS, hnswlib and usearch-IP engines index the raw vectors and search
with ``q'``; usearch-Lorentz uses a numba-compiled ``acosh(-<x, y>_L)`` metric.

Every search runs on one thread, one query at a time (the control-loop case); builds may use two threads.
Writes rows ``{method, n, param, recall_at_10, p50_ms, p99_ms, build_s, ...}`` to --out.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/retrieval.py --sizes 1000 10000 100000 1000000
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from echo_vla import geometry as G
from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable, MemoryBank
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

K = 10


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def flip(x: np.ndarray) -> np.ndarray:
    y = np.array(x, dtype=np.float32, copy=True)
    y[..., 0] = -y[..., 0]
    return y


def ground_truth(z: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Exact top-K by the time-flipped inner product, verified against geometry.dist on a few queries."""
    zt = torch.from_numpy(z)
    qf = torch.from_numpy(flip(q))
    out = []
    for a in range(0, len(q), 50):
        out.append(torch.topk(zt @ qf[a: a + 50].T, K, dim=0).indices.T.numpy())
    gt = np.concatenate(out)
    for i in range(min(3, len(q))):
        d = G.dist(zt, torch.from_numpy(q[i]).expand_as(zt))
        ref = torch.topk(-d, K).indices.numpy()
        assert set(ref.tolist()) == set(gt[i].tolist()), "time-flipped MIPS disagrees with exact Lorentz kNN"
    return gt


def measure(search, queries: np.ndarray, gt: np.ndarray, warmup: int = 5) -> dict:
    for q in queries[:warmup]:
        search(q)
    times, hits = [], []
    for q in queries:
        t0 = time.perf_counter_ns()
        ids = search(q)
        times.append((time.perf_counter_ns() - t0) / 1e6)
        hits.append(ids)
    rec = [len(set(np.asarray(h).tolist()) & set(g.tolist())) / K for h, g in zip(hits, gt, strict=True)]
    return {"recall_at_10": round(float(np.mean(rec)), 4), "p50_ms": round(float(np.percentile(times, 50)), 4),
            "p99_ms": round(float(np.percentile(times, 99)), 4), "queries": len(queries)}


def lorentz_metric(ndim: int):
    """usearch CompiledMetric computing acosh(-<x, y>_L) with numba."""
    from numba import carray, cfunc, types
    from usearch.index import CompiledMetric, MetricKind, MetricSignature

    sig = types.float32(types.CPointer(types.float32), types.CPointer(types.float32))

    @cfunc(sig)
    def lorentz(a, b):
        x = carray(a, ndim)
        y = carray(b, ndim)
        s = x[0] * y[0]
        for i in range(1, ndim):
            s -= x[i] * y[i]
        if s < 1.0:
            s = 1.0
        return math.acosh(s)

    return CompiledMetric(pointer=lorentz.address, kind=MetricKind.Unknown, signature=MetricSignature.ArrayArray)


def run_size(n: int, args, rows: list) -> None:
    cfg = SyntheticConfig(dim=args.dim)
    log(f"N={n}: generating data")
    z, _ = synthetic_memories(n, cfg, seed=0)
    q, _ = synthetic_memories(args.queries, cfg, seed=1)
    gt = ground_truth(z, q)
    slow_q = q[: min(len(q), args.slow_queries)] if n >= 1_000_000 else q
    slow_gt = gt[: len(slow_q)]

    def add(method, param, res, build_s=None, **extra):
        row = {"method": method, "n": n, "param": param, **res, "build_s": build_s, **extra}
        rows.append(row)
        log(f"  {method:16s} {param:22s} recall {res['recall_at_10']:.3f}  p50 {res['p50_ms']:.3f} ms  "
            f"p99 {res['p99_ms']:.3f} ms" + (f"  build {build_s:.1f} s" if build_s is not None else ""))

    # exact flat scan, torch matmul
    zt = torch.from_numpy(z)
    add("flat", "torch matmul", measure(lambda x, zt=zt: torch.topk(torch.mv(zt, torch.from_numpy(flip(x))), K).indices.numpy(),
                                        slow_q, slow_gt))

    # ECHO cone tree
    t0 = time.perf_counter()
    tree = ConeTree.build(EntryTable.from_arrays(z, ids=[str(i) for i in range(n)]), ConeTreeConfig(seed=0))
    build_s = time.perf_counter() - t0
    stats = tree.stats()
    log(f"  cone tree built in {build_s:.1f} s: {stats}")
    for bw in args.beams:
        r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False)
        add("cone_tree", f"beam_width={bw}", measure(lambda x, r=r: [int(i) for i in r.search(x, K).entries.ids], q, gt),
            build_s, beam_width=bw, backend=r.backend, rank="phi", tree=stats, config=tree.config.to_dict())
    for bw in args.beams:  # ablation: children ranked by distance to their centroid instead of by phi
        r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False, rank="distance")
        add("cone_tree_dist", f"beam_width={bw}",
            measure(lambda x, r=r: [int(i) for i in r.search(x, K).entries.ids], q, gt),
            build_s, beam_width=bw, backend=r.backend, rank="distance")

    if n <= args.bank_max_n:
        d = Path(tempfile.mkdtemp(prefix="echo-bench-bank-", dir=args.tmp))
        try:
            t0 = time.perf_counter()
            MemoryBank.from_tree(d / "bank", tree).close()
            save_s = time.perf_counter() - t0
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                b = MemoryBank.open(d / "bank")
                times.append(time.perf_counter() - t0)
                assert len(b) == len(tree)
                b.close()
            rows.append({"method": "bank_open", "n": n, "param": "MemoryBank.open, sha256 verified",
                         "recall_at_10": None, "p50_ms": round(min(times) * 1e3, 1), "p99_ms": None,
                         "open_s": round(min(times), 2), "save_s": round(save_s, 2)})
            log(f"  bank save {save_s:.1f} s, open {min(times):.2f} s")
        finally:
            shutil.rmtree(d, ignore_errors=True)
    del tree
    gc.collect()

    import faiss

    faiss.omp_set_num_threads(1)
    index = faiss.IndexFlatIP(args.dim)
    index.add(z)
    add("faiss_flat_ip", "IndexFlatIP", measure(lambda x, index=index: index.search(flip(x)[None], K)[1][0], slow_q, slow_gt))
    del index

    nlist = int(min(args.nlist_max, max(16, round(math.sqrt(n)))))
    faiss.omp_set_num_threads(args.build_threads)
    t0 = time.perf_counter()
    quant = faiss.IndexFlatIP(args.dim)
    ivf = faiss.IndexIVFFlat(quant, args.dim, nlist, faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(0)
    train = z[np.sort(rng.choice(n, min(n, 64 * nlist), replace=False))]
    ivf.train(train)
    ivf.add(z)
    build_s = time.perf_counter() - t0
    faiss.omp_set_num_threads(1)
    for nprobe in (1, 2, 4, 8, 16, 32):
        if nprobe > nlist:
            break
        ivf.nprobe = nprobe
        add("faiss_ivf", f"nlist={nlist},nprobe={nprobe}", measure(lambda x, ivf=ivf: ivf.search(flip(x)[None], K)[1][0], q, gt),
            build_s, nlist=nlist, nprobe=nprobe)
    del ivf, quant, train
    gc.collect()

    if n <= args.graph_max_n:
        import hnswlib

        t0 = time.perf_counter()
        h = hnswlib.Index(space="ip", dim=args.dim)
        h.init_index(max_elements=n, ef_construction=100, M=16, random_seed=0)
        h.add_items(z, np.arange(n), num_threads=args.build_threads)
        build_s = time.perf_counter() - t0
        for ef in (16, 64, 256):
            h.set_ef(ef)
            add("hnswlib_ip", f"M=16,ef={ef}", measure(lambda x, h=h: h.knn_query(flip(x)[None], k=K, num_threads=1)[0][0], q, gt),
                build_s, ef=ef)
        del h

        from usearch.index import Index

        t0 = time.perf_counter()
        u = Index(ndim=args.dim, metric="ip", dtype="f32", connectivity=16, expansion_add=128)
        u.add(np.arange(n), z, threads=args.build_threads)
        build_s = time.perf_counter() - t0
        for ef in (16, 64, 256):
            u.expansion_search = ef
            add("usearch_ip", f"M=16,ef={ef}", measure(lambda x, u=u: u.search(flip(x), K, threads=1).keys, q, gt), build_s, ef=ef)
        del u

        t0 = time.perf_counter()
        fh = faiss.IndexHNSWFlat(args.dim, 16, faiss.METRIC_INNER_PRODUCT)
        faiss.omp_set_num_threads(args.build_threads)
        fh.add(z)
        build_s = time.perf_counter() - t0
        faiss.omp_set_num_threads(1)
        for ef in (16, 64, 256):
            fh.hnsw.efSearch = ef
            add("faiss_hnsw_ip", f"M=16,ef={ef}", measure(lambda x, fh=fh: fh.search(flip(x)[None], K)[1][0], q, gt), build_s, ef=ef)
        del fh
        gc.collect()

    if n <= args.usearch_lorentz_max_n:
        from usearch.index import Index

        metric = lorentz_metric(args.dim)
        t0 = time.perf_counter()
        u = Index(ndim=args.dim, metric=metric, dtype="f32", connectivity=16, expansion_add=128)
        u.add(np.arange(n), z, threads=args.build_threads)
        build_s = time.perf_counter() - t0
        for ef in (16, 32, 64, 128):
            u.expansion_search = ef
            add("usearch_lorentz", f"M=16,ef={ef}", measure(lambda x, u=u: u.search(x, K, threads=1).keys, q, gt), build_s, ef=ef)
        del u
        gc.collect()
    del z, zt
    gc.collect()


def markdown(rows: list) -> str:
    lines = ["| method | N | param | recall@10 | p50 ms | p99 ms | build s |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["method"] == "bank_open":
            continue
        b = "" if r.get("build_s") is None else f"{r['build_s']:.1f}"
        lines.append(f"| {r['method']} | {r['n']:,} | {r['param']} | {r['recall_at_10']:.3f} | {r['p50_ms']:.3f} | "
                     f"{r['p99_ms']:.3f} | {b} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--slow-queries", type=int, default=50, help="queries for the exact scans at N >= 1e6")
    ap.add_argument("--dim", type=int, default=513)
    ap.add_argument("--beams", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8, 12, 16])
    ap.add_argument("--nlist-max", type=int, default=1000)
    ap.add_argument("--graph-max-n", type=int, default=100_000, help="largest N for hnswlib/usearch-IP/FAISS-HNSW")
    ap.add_argument("--usearch-lorentz-max-n", type=int, default=1_000_000)
    ap.add_argument("--bank-max-n", type=int, default=1_000_000, help="largest N for the bank save/open timing")
    ap.add_argument("--build-threads", type=int, default=2)
    ap.add_argument("--tmp", default=None, help="directory for the temporary bank")
    ap.add_argument("--out", default="benchmarks/results/retrieval.json")
    ap.add_argument("--merge", action="store_true", help="keep the rows of other sizes already in --out")
    args = ap.parse_args()
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass
    kept: list = []
    if args.merge and Path(args.out).exists():
        kept = [r for r in json.loads(Path(args.out).read_text()) if r["n"] not in args.sizes]
    rows: list = []
    t_all = time.perf_counter()
    for n in args.sizes:
        run_size(n, args, rows)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(sorted(kept + rows, key=lambda r: r["n"]), indent=1))
    cpu = platform.processor()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    meta = {"cpu": cpu, "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
            "seconds": round(time.perf_counter() - t_all, 1)}
    log(f"done in {meta['seconds']} s on {cpu} ({os.cpu_count()} cores)")
    print(markdown(sorted(kept + rows, key=lambda r: r["n"])))
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
