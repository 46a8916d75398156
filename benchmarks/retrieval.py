"""Retrieval quality and single-query latency: ECHO's cone tree vs the engines a user would pick instead.

Hierarchical synthetic memories (``echo_vla.memory.synthetic``, 513-d Lorentz vectors, float32) and held-out
queries from the same hierarchy. Ground truth: exact Lorentz kNN (checked against ``geometry.dist``).
Exact Lorentz kNN is maximum-inner-product search with the query's time coordinate negated,
``q' = (-q0, q1..qn)``: the flat, FAISS, hnswlib and usearch-IP engines index the raw vectors and search
with ``q'``; usearch-Lorentz uses a numba-compiled ``acosh(-<x, y>_L)`` metric.

Every search runs on one thread, one query at a time (the control-loop case); builds may use two threads
(``--build-threads``: FAISS's OpenMP threads, hnswlib's and usearch's build threads, the cone tree's BLAS).
Writes rows ``{method, n, param, recall_at_10, p50_ms, p99_ms, build_s, dataset, run, load_1m, ...}`` to --out
(``run``: when the row was measured; ``--merge`` keeps the rows of other sizes/datasets with their own ``run``).
The cone tree's ``build_s`` includes its int8 leaf codes (``codes_s``), which the numba search scans; its
hits are mapped to ids through ``EntryList.rows`` (``hits_via``), as the peers return integer keys.

Two data generators (``--datasets``): ``echo`` (``SyntheticConfig()``: 4 levels, branching 8/8/8/16, radius 3)
and ``alt`` (an independently parameterised hierarchy: 3 levels, branching 6/10/12, other spreads, noise,
latent factors, radius 2.5 +- 0.3, another hierarchy seed). Cone-tree rows: ``cone_tree`` (the default
ranking, ``rank="cone"``), ``cone_tree_phi`` (App. C.1's phi ranking), ``cone_tree_dist`` (distance only);
``cone_tree_insert`` rows grow a tree built on the first 90% by single-entry insertion (Eq. 4), in four quarters:
one ``LiveConeTree.insert`` call per entry alone (``inserts_per_s``), ``insert_arrays`` batches of
``--insert-batch`` entries alone (``inserts_per_s_batched``; each entry still placed and published on its own),
then each of the two from a writer thread while the main thread searches the growing tree
(``inserts_per_s_with_reader`` with ``p50_ms_during_inserts`` / ``p99_ms_during_inserts``;
``inserts_per_s_batched_with_reader`` with ``p50_ms_during_batched_inserts`` / ``p99_...``); then the grown
tree's recall beside the fresh build's (``fresh_recall_at_10``).
``faiss_ivf_hyp`` assigns vectors to their nearest centroid by the Lorentz inner product and probes the lists
nearest the query in the same sense (``search_preassigned``); ``faiss_ivf`` is plain FAISS on the raw vectors.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/retrieval.py --sizes 1000 10000 100000 1000000
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import platform
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from echo_vla import geometry as G
from echo_vla.memory import (
    ConeTree,
    ConeTreeConfig,
    ConeTreeRetriever,
    EntryTable,
    LiveConeTree,
    MemoryBank,
    MemoryEntry,
)
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

K = 10

# (config, hierarchy seed) of each generator; "alt" differs in depth, branching, spreads, noise and radius
DATASETS = {
    "echo": (lambda dim: SyntheticConfig(dim=dim), 0),
    "alt": (lambda dim: SyntheticConfig(dim=dim, branching=(6, 10, 12), spread=(0.8, 0.4, 0.25), instance_spread=0.08,
                                        latent_dims=4, latent_spread=0.2, instance_radius=2.5, radius_jitter=0.3), 7),
}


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


def parse_budgets(items: list[str]) -> list[tuple[int, int]]:
    """``["16:12", ...]`` -> ``[(beam 16, max_leaves 12), ...]`` (``ConeTreeRetriever(max_leaves=...)``)."""
    out = []
    for item in items:
        beam, sep, leaves = item.partition(":")
        if not sep or not beam.isdigit() or not leaves.isdigit() or int(beam) < 1 or int(leaves) < 1:
            raise SystemExit(f"leaf budget {item!r} is not BEAM:LEAVES with two positive integers")
        out.append((int(beam), int(leaves)))
    return out


def cone_settings(beams: list[int], budgets: list[str]) -> list[tuple[int, int | None, str]]:
    """The cone-tree search settings of a run: ``(beam, max_leaves, param)`` for every beam (no budget) and
    every ``BEAM:LEAVES`` budget, ``param`` as the rows name it (``beam_width=16,max_leaves=12``)."""
    return [(bw, leaves, f"beam_width={bw}" + (f",max_leaves={leaves}" if leaves else ""))
            for bw, leaves in [(int(b), None) for b in beams] + parse_budgets(budgets)]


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


def one_thread() -> None:
    """Searches run on one thread: torch's and BLAS's pools to one (builds raise BLAS's with build_threads)."""
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), for the rows' machine."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def build_threads(n: int):
    """A context in which BLAS may use ``n`` threads (searches run with one: see ``main``)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(n)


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


def run_size(n: int, args, rows: list, dataset: str = "echo") -> None:
    make_cfg, hseed = DATASETS[dataset]
    cfg = make_cfg(args.dim)
    log(f"N={n} ({dataset}): generating data")
    z, _ = synthetic_memories(n, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(args.queries, cfg, seed=1, hierarchy_seed=hseed)
    gt = ground_truth(z, q)
    slow_q = q[: min(len(q), args.slow_queries)] if n >= 1_000_000 else q
    slow_gt = gt[: len(slow_q)]

    def add_batch(method, param, search, **extra):
        """Queries/s over batches of 64 (one thread) and the recall of the batch results."""
        search(q[:64])
        t0 = time.perf_counter()
        hits = []
        for a in range(0, len(q) - len(q) % 64, 64):
            hits.extend(search(q[a: a + 64]))
        dt = time.perf_counter() - t0
        rec = float(np.mean([len(set(np.asarray(h).tolist()) & set(g.tolist())) / K
                             for h, g in zip(hits, gt, strict=False)]))
        row = {"method": method, "n": n, "param": param, "recall_at_10": round(rec, 4), "p50_ms": None,
               "p99_ms": None, "build_s": None, "dataset": dataset, "batch": 64, "load_1m": round(os.getloadavg()[0], 2),
               "queries_per_s": round(len(hits) / dt, 1), **extra}
        rows.append(row)
        log(f"  {method:16s} {param:22s} recall {rec:.3f}  {row['queries_per_s']:,.0f} queries/s at batch 64")

    def add(method, param, res, build_s=None, **extra):
        row = {"method": method, "n": n, "param": param, **res, "build_s": build_s, "dataset": dataset,
               "load_1m": round(os.getloadavg()[0], 2), **extra}
        rows.append(row)
        log(f"  {method:16s} {param:22s} recall {res['recall_at_10']:.3f}  p50 {res['p50_ms']:.3f} ms  "
            f"p99 {res['p99_ms']:.3f} ms" + (f"  build {build_s:.1f} s" if build_s is not None else ""))

    # exact flat scan, torch matmul
    zt = torch.from_numpy(z)
    add("flat", "torch matmul", measure(lambda x, zt=zt: torch.topk(torch.mv(zt, torch.from_numpy(flip(x))), K).indices.numpy(),
                                        slow_q, slow_gt))

    # ECHO cone tree
    t0 = time.perf_counter()
    with build_threads(args.build_threads):  # as the peers' builds: --build-threads BLAS threads
        tree = ConeTree.build(EntryTable.from_arrays(z, ids=[str(i) for i in range(n)]), ConeTreeConfig(seed=0))
    build_s = time.perf_counter() - t0  # includes the int8 leaf codes the numba search scans
    t1 = time.perf_counter()
    codes = tree.search_codes()
    if codes is not None:  # time the codes alone (once more) to report their share of build_s
        from echo_vla.memory.beam import leaf_codes

        leaf_codes(tree.table.z, tree.is_leaf, tree.entry_start, tree.entry_count)
    codes_s = round(time.perf_counter() - t1, 2)
    stats = tree.stats()
    log(f"  cone tree built in {build_s:.1f} s (leaf codes {codes_s} s of it): {stats}")
    # rows of the tree's table -> the benchmark's integer ids, as the peers return them (keys / labels)
    id_of_row = np.array([int(s) for s in tree.table.ids], np.int64)
    fresh: dict[tuple[str, int], float] = {}
    for method, rank in (("cone_tree", "cone"), ("cone_tree_phi", "phi"), ("cone_tree_dist", "distance")):
        if rank not in args.ranks:
            continue
        for bw, leaves, param in cone_settings(args.beams, args.leaf_budgets):
            r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False, rank=rank, max_leaves=leaves)
            res = measure(lambda x, r=r: id_of_row[r.search(x, K).entries[0].rows], q, gt)
            if leaves is None:
                fresh[(rank, bw)] = res["recall_at_10"]
            add(method, param, res, build_s,
                beam_width=bw, max_leaves=leaves, backend=r.backend, rank=rank, codes_s=codes_s,
                hits_via="EntryList.rows",
                **({"tree": stats, "config": tree.config.to_dict()} if method == "cone_tree" else {}))
    for bw in args.batch_beams:  # many robots at once: batches of 64 queries, one thread
        r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False, trace=False)
        add_batch("cone_tree_batch64", f"beam_width={bw}", lambda xb, r=r: [id_of_row[e.rows]
                                                                            for e in r.search(xb, K).entries],
                  beam_width=bw, rank="cone")
    if n <= args.bank_max_n:
        d = Path(tempfile.mkdtemp(prefix="echo-bench-bank-", dir=args.tmp))
        try:
            t0 = time.perf_counter()
            MemoryBank.from_tree(d / "bank", tree).close()
            save_s = time.perf_counter() - t0
            times, first = [], []
            for _ in range(2):
                t0 = time.perf_counter()
                b = MemoryBank.open(d / "bank")
                times.append(time.perf_counter() - t0)
                assert len(b) == len(tree)
                t0 = time.perf_counter()  # the first search of the opened tree (its leaf codes come with it)
                ConeTreeRetriever(b, beam_width=4, count_hits=False).search(q[0], K)
                first.append(time.perf_counter() - t0)
                b.close()
            rows.append({"method": "bank_open", "n": n, "param": "MemoryBank.open, sha256 verified",
                         "recall_at_10": None, "p50_ms": round(min(times) * 1e3, 1), "p99_ms": None,
                         "open_s": round(min(times), 2), "save_s": round(save_s, 2),
                         "first_search_s": round(min(first), 3),
                         "bank_bytes": sum(f.stat().st_size for f in (d / "bank").rglob("*") if f.is_file())})
            log(f"  bank save {save_s:.1f} s, open {min(times):.2f} s, first search {min(first):.3f} s")
        finally:
            shutil.rmtree(d, ignore_errors=True)
    del tree
    gc.collect()
    if args.insert and n >= 1000:  # after the fresh tree is gone: at 1e6 both would not fit beside the peers
        grow(n, z, q, gt, args, rows, fresh, dataset)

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
    del ivf, quant
    gc.collect()

    # FAISS IVF with hyperbolic assignment: k-means centroids lifted onto L^n, every vector in the list of
    # its nearest centroid by <x, mu>_L (the quantizer stores the time-flipped centroids), and the lists probed
    # in order of <q, mu>_L; the lists are then scanned with the time-flipped query
    faiss.omp_set_num_threads(args.build_threads)
    t0 = time.perf_counter()
    km = faiss.Kmeans(args.dim, nlist, niter=10, seed=0, spherical=False)
    km.train(train)
    mu = km.centroids.astype(np.float64)
    mu[:, 0] = np.sqrt(1.0 + (mu[:, 1:] ** 2).sum(1))
    quant = faiss.IndexFlatIP(args.dim)
    quant.add(flip(mu.astype(np.float32)))
    ivf = faiss.IndexIVFFlat(quant, args.dim, nlist, faiss.METRIC_INNER_PRODUCT)
    ivf.is_trained = True
    ivf.add(z)
    build_s = time.perf_counter() - t0
    faiss.omp_set_num_threads(1)

    def ivf_hyp(x, nprobe, ivf=ivf, quant=quant):
        dq, iq = quant.search(x[None], nprobe)
        return ivf.search_preassigned(flip(x)[None], K, iq, dq)[1][0]

    for nprobe in (1, 2, 4, 8, 16):
        if nprobe > nlist:
            break
        ivf.nprobe = nprobe
        add("faiss_ivf_hyp", f"nlist={nlist},nprobe={nprobe}", measure(lambda x, p=nprobe: ivf_hyp(x, p), q, gt),
            build_s, nlist=nlist, nprobe=nprobe)

    def ivf_hyp_batch(xb, nprobe, ivf=ivf, quant=quant):
        dq, iq = quant.search(xb, nprobe)
        return list(ivf.search_preassigned(flip(xb), K, iq, dq)[1])

    for nprobe in args.batch_nprobes:
        if nprobe <= nlist:
            ivf.nprobe = nprobe
            add_batch("faiss_ivf_hyp_batch64", f"nlist={nlist},nprobe={nprobe}",
                      lambda xb, p=nprobe: ivf_hyp_batch(xb, p), nprobe=nprobe)
    del ivf, quant, train, km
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


def write_json(path: str, doc) -> None:
    """``doc`` as indented JSON at ``path`` (its folder made), logged."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=1)
    log(f"wrote {path}")


def insert_rate(work, reader, queries: np.ndarray, lat: list[float]) -> float:
    """Entries per second of ``work()`` (which inserts and returns how many it inserted): alone when ``reader``
    is None, else from a writer thread while this thread searches with ``reader`` back to back (each search's
    latency in ms appended to ``lat``)."""
    if reader is None:
        t0 = time.perf_counter()
        count = work()
        return count / (time.perf_counter() - t0)
    done = threading.Event()
    out: list[float] = []

    def writer() -> None:
        t1 = time.perf_counter()
        count = work()
        out.append(count / (time.perf_counter() - t1))
        done.set()

    th = threading.Thread(target=writer)
    th.start()
    while not done.is_set():
        for x in queries:
            t1 = time.perf_counter_ns()
            reader.search(x, K)
            lat.append((time.perf_counter_ns() - t1) / 1e6)
            if done.is_set():
                break
    th.join()
    return out[0]


def grow(n: int, z: np.ndarray, q: np.ndarray, gt: np.ndarray, args, rows: list, fresh: dict,
         dataset: str) -> None:
    """Build on the first 90%, insert the last 10% by single-entry insertion (Eq. 4; per-entry calls and
    batched calls, alone and beside a reader), then search the grown tree; ``fresh_recall_at_10`` is the tree
    built over all N at the same beam width."""
    n0 = int(round(0.9 * n))
    with build_threads(args.build_threads):
        base = ConeTree.build(EntryTable.from_arrays(z[:n0], ids=[str(i) for i in range(n0)]), ConeTreeConfig(seed=0))
    live = LiveConeTree.from_tree(base, reserve=n - n0)
    del base
    # the 10% in four quarters: one insert(MemoryEntry) call per entry, then insert_arrays batches of
    # --insert-batch entries (each still placed and published on its own by Eq. 4), each alone and then from a
    # writer thread while this thread searches the growing tree back to back (beam 4, default ranking)
    bounds = [int(x) for x in np.linspace(n0, n, 5).round()]
    live.insert(MemoryEntry(z=torch.from_numpy(z[n0]), id=str(n0)))  # the kernels are loaded before timing
    live.insert_arrays(z[n0 + 1: n0 + 2], ids=[str(n0 + 1)])
    reader = ConeTreeRetriever(live, beam_width=4, count_hits=False)
    for x in q[:5]:
        reader.search(x, K)
    batch = int(args.insert_batch)
    # the entries and id lists exist before the clock starts: the rates are the tree's, not MemoryEntry's

    def prepared(a: int, b: int, batched: bool) -> list:
        if batched:
            return [(z[s0: min(b, s0 + batch)], [str(i) for i in range(s0, min(b, s0 + batch))])
                    for s0 in range(a, b, batch)]
        return [MemoryEntry(z=torch.from_numpy(z[i]), id=str(i)) for i in range(a, b)]

    def insert_range(work: list, batched: bool) -> None:
        if batched:
            for zb, ids in work:
                live.insert_arrays(zb, ids=ids)
        else:
            for e in work:
                live.insert(e)

    def timed(a: int, b: int, batched: bool, with_reader: bool) -> tuple[float, list[float]]:
        a = max(a, n0 + 2)
        work = prepared(a, b, batched)
        lat: list[float] = []

        def go() -> int:
            insert_range(work, batched)
            return b - a
        return insert_rate(go, reader if with_reader else None, q, lat), lat

    rate, _ = timed(bounds[0], bounds[1], False, False)
    rate_b, _ = timed(bounds[1], bounds[2], True, False)
    rate_r, lat = timed(bounds[2], bounds[3], False, True)
    rate_br, lat_b = timed(bounds[3], bounds[4], True, True)
    during = {"p50_ms_during_inserts": round(float(np.percentile(lat, 50)), 4),
              "p99_ms_during_inserts": round(float(np.percentile(lat, 99)), 4), "searches_during_inserts": len(lat),
              "inserts_per_s_with_reader": round(rate_r, 1),
              "insert_batch": batch, "inserts_per_s_batched": round(rate_b, 1),
              "inserts_per_s_batched_with_reader": round(rate_br, 1),
              "p50_ms_during_batched_inserts": round(float(np.percentile(lat_b, 50)), 4),
              "p99_ms_during_batched_inserts": round(float(np.percentile(lat_b, 99)), 4)}
    live.check()
    stats = live.stats()
    log(f"  grew {n0} -> {n} by single inserts at {rate:,.0f} entries/s alone (insert) / {rate_b:,.0f}/s (insert_arrays "
        f"of {batch}); with a reader searching: {during}")
    log(f"  grown tree: {stats}")
    for rank in args.ranks:
        for bw in args.beams:
            if (rank, bw) not in fresh:
                continue
            r = ConeTreeRetriever(live, beam_width=bw, count_hits=False, rank=rank)
            res = measure(lambda x, r=r: [int(i) for i in r.search(x, K).entries[0].ids], q, gt)
            rows.append({"method": "cone_tree_insert", "n": n, "param": f"beam_width={bw},rank={rank}", **res,
                         "build_s": None, "dataset": dataset, "beam_width": bw, "rank": rank, "n_base": n0,
                         "n_inserted": n - n0, "inserts_per_s": round(rate, 1),
                         "fresh_recall_at_10": fresh[(rank, bw)], "backend": live.backend, "tree": stats, **during})
            log(f"  cone_tree_insert beam {bw} {rank:8s} recall {res['recall_at_10']:.3f} (fresh "
                f"{fresh[(rank, bw)]:.3f})  p50 {res['p50_ms']:.3f} ms  p99 {res['p99_ms']:.3f} ms")
    gc.collect()


def markdown(rows: list) -> str:
    lines = ["| dataset | method | N | param | recall@10 | p50 ms | p99 ms | build s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["method"] == "bank_open" or r.get("p50_ms") is None:
            continue
        b = "" if r.get("build_s") is None else f"{r['build_s']:.1f}"
        if r["method"] == "cone_tree_insert":
            b = f"{r['inserts_per_s']:,.0f}/s (fresh {r['fresh_recall_at_10']:.3f})"
        lines.append(f"| {r.get('dataset', 'echo')} | {r['method']} | {r['n']:,} | {r['param']} | "
                     f"{r['recall_at_10']:.3f} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | {b} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--slow-queries", type=int, default=50, help="queries for the exact scans at N >= 1e6")
    ap.add_argument("--dim", type=int, default=513)
    ap.add_argument("--beams", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8, 12, 16])
    ap.add_argument("--leaf-budgets", nargs="*", default=["5:7", "6:7", "6:8", "8:8", "12:12", "16:16", "16:24", "24:24"],
                    help="BEAM:LEAVES settings of the cone tree searched after --beams (max_leaves)")
    ap.add_argument("--batch-beams", type=int, nargs="*", default=[4, 6], help="beams of the batch-64 rows")
    ap.add_argument("--batch-nprobes", type=int, nargs="*", default=[2, 4], help="nprobes of the batch-64 rows")
    ap.add_argument("--datasets", nargs="+", choices=sorted(DATASETS), default=["echo", "alt"])
    ap.add_argument("--ranks", nargs="+", choices=["cone", "phi", "distance"], default=["cone", "phi", "distance"])
    ap.add_argument("--no-insert", dest="insert", action="store_false", help="skip the cone_tree_insert rows")
    ap.add_argument("--nlist-max", type=int, default=1000)
    ap.add_argument("--graph-max-n", type=int, default=100_000, help="largest N for hnswlib/usearch-IP/FAISS-HNSW")
    ap.add_argument("--usearch-lorentz-max-n", type=int, default=1_000_000)
    ap.add_argument("--bank-max-n", type=int, default=1_000_000, help="largest N for the bank save/open timing")
    ap.add_argument("--build-threads", type=int, default=2)
    ap.add_argument("--insert-batch", type=int, default=64, help="entries per insert_arrays call in the batched "
                    "quarters of the growth (each still inserted and published on its own)")
    ap.add_argument("--tmp", default=None, help="directory for the temporary bank")
    ap.add_argument("--out", default="benchmarks/results/retrieval.json")
    ap.add_argument("--merge", action="store_true", help="keep the rows of other sizes already in --out")
    args = ap.parse_args()
    parse_budgets(args.leaf_budgets)  # a bad setting stops here, before any data is made
    one_thread()
    kept: list = []
    if args.merge and Path(args.out).exists():
        kept = [r for r in json.loads(Path(args.out).read_text())
                if not (r["n"] in args.sizes and r.get("dataset", "echo") in args.datasets)]
    rows: list = []
    load0 = [round(x, 2) for x in os.getloadavg()]
    run = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t_all = time.perf_counter()
    for n in args.sizes:
        for dataset in args.datasets:
            run_size(n, args, rows, dataset)
            for r in rows:
                r.setdefault("run", run)  # which run measured the row (--merge keeps older runs' rows)
                r.setdefault("dataset", dataset)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(sorted(kept + rows, key=lambda r: r["n"]), indent=1))
    cpu = cpu_name()
    meta = {"cpu": cpu, "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "seconds": round(time.perf_counter() - t_all, 1), "load_avg_start": load0,
            "load_avg_end": [round(x, 2) for x in os.getloadavg()]}
    log(f"done in {meta['seconds']} s on {cpu} ({os.cpu_count()} cores)")
    print(markdown(sorted(kept + rows, key=lambda r: r["n"])))
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
