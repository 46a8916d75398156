"""Single-entry insertion rate into a live cone tree, alone and beside a searching thread (issue 17, goal 2:
">= 10,000 entries/s at 1e6 with readers never blocked").

``benchmarks/retrieval.py`` measures each way of inserting once, on one quarter of the last 10%; in this VM one
such number moves by up to 2x between runs (the writer and a reader share two vCPUs and the GIL). Here the
tree built over the first 90% grows by the last 10% in blocks of ``--block`` entries, the ways of inserting
alternating block by block (their order reversed every round), so that every way meets the same growing tree
and the same machine state; per way the median, the minimum and every block's rate are reported:

* ``insert``: one ``LiveConeTree.insert(MemoryEntry)`` call per entry (each call lifts, places and writes the
  entry in one GIL-free kernel call, ``_live_nb.lift_place_and_write``);
* ``insert_arrays``: ``insert_arrays`` of ``--batch`` entries (each still placed by Eq. 4 and published on
  its own);
* with ``--previous``, also ``insert_previous``: the ``insert`` path before 2026-12-24 (the lift in numpy, the
  entry's tensor through ``detach().cpu().numpy()``, then ``_live_nb.place_and_write``; its split checks are
  the live tree's own, so kernels since the split kernels came), for a paired A/B;
* with ``--python-split``, also ``insert_python_split``: ``insert`` with the Eq. 5 split checks on the numpy
  path (``builder.violation_ratio``, ``two_means_np``, the rows moved by numpy; the live tree's splits before
  the split kernels of ``_live_nb.split_mask`` / ``split_write``), for a paired A/B of those.

Each way is timed alone and from a writer thread while the main thread searches the growing tree back to
back (beam 4, default ranking); the reader's p50 / p99 are reported too. The entries exist before the clock
starts (the rates are the tree's, not ``MemoryEntry``'s).

    .venv/bin/python benchmarks/insert_rate.py --n 1000000 --datasets echo alt --previous \
        --out benchmarks/results/insert_rate_1e6.json
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from retrieval import DATASETS, K, build_threads, cpu_name, insert_rate, log, one_thread, write_json  # noqa: E402

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable, MemoryEntry  # noqa: E402
from echo_vla.memory.live import LiveConeTree  # noqa: E402
from echo_vla.memory.synthetic import synthetic_memories  # noqa: E402


def insert_previous(live: LiveConeTree, entry: MemoryEntry) -> int:
    """``LiveConeTree.insert`` as it was before 2026-12-24 (code a02ebc0), on the numba backend: the entry's
    vector through torch and numpy (each call on a 513-d array gives the GIL up), then one
    ``place_and_write`` kernel call; the rest is the live tree's own Python."""
    from echo_vla.memory import _live_nb as nb

    z = np.array(entry.z.detach().cpu().numpy(), dtype=np.float64).reshape(-1)
    n2 = float(z[1:] @ z[1:])
    if not (math.isfinite(n2) and math.isfinite(z[0])):
        raise ValueError("z is not finite")
    z[0] = math.sqrt(1.0 / live.c + n2)
    with live._write:
        v = live._view
        zf = z.astype(np.float32)
        zf[0] = -zf[0]
        tol = live.config.dedup_dist
        row = len(live.table)
        ln, branch_at, dslot, dd, leaf = nb.place_and_write(
            v.centroid, v.c_c0, v.snorm, v.omega, v.cos_omega, v.sums, v.child_start, v.child_count, v.is_leaf,
            v.depth, v.entry_start, v.entry_count, v.entry_cap, v.zbuf, v.slot_row, zf, z, live.c, float(v.K),
            int(v.W) if live.new_branches else 1, int(live.config.max_depth), live._path_buffer(v), tol,
            live._x0_slack, live._dup_screen() if tol > 0 else 0.0, row, float(entry.count))
        if leaf >= 0:
            live.table.append(entry)
            live._publish(int(leaf))
            return row
        return live._insert_entry_slow(entry, z, (ln, branch_at, dslot, dd))


def run(dataset: str, args) -> dict:
    make_cfg, hseed = DATASETS[dataset]
    cfg = make_cfg(args.dim)
    log(f"N={args.n} ({dataset}): generating data")
    z, _ = synthetic_memories(args.n, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(args.queries, cfg, seed=1, hierarchy_seed=hseed)
    n0 = int(round(0.9 * args.n))
    with build_threads(args.build_threads):
        base = ConeTree.build(EntryTable.from_arrays(z[:n0], ids=[str(i) for i in range(n0)]), ConeTreeConfig(seed=0))
    live = LiveConeTree.from_tree(base, reserve=args.n - n0)
    del base
    gc.collect()
    if live.backend != "numba" and (args.previous or args.python_split):
        raise SystemExit("--previous and --python-split need the numba backend (pip install echo-vla[fast])")
    ways = (["insert", "insert_arrays"] + (["insert_previous"] if args.previous else [])
            + (["insert_python_split"] if args.python_split else []))
    ents = [MemoryEntry(z=torch.from_numpy(z[i]), id=str(i)) for i in range(n0, args.n)]
    live.insert(ents[0])  # the kernels are loaded before timing
    live.insert_arrays(z[n0 + 1: n0 + 2], ids=[str(n0 + 1)])
    pos = n0 + 2
    if args.previous:
        insert_previous(live, ents[pos - n0])
        pos += 1
    reader = ConeTreeRetriever(live, beam_width=4, count_hits=False)
    for x in q[:5]:
        reader.search(x, K)

    def work_for(way: str, a: int, b: int):
        if way == "insert_arrays":
            chunks = [(z[s: min(b, s + args.batch)], [str(i) for i in range(s, min(b, s + args.batch))])
                      for s in range(a, b, args.batch)]

            def go() -> int:
                for zb, ids in chunks:
                    live.insert_arrays(zb, ids=ids)
                return b - a
            return go
        block = ents[a - n0: b - n0]
        one = (lambda e: insert_previous(live, e)) if way == "insert_previous" else live.insert
        kernels = live._split_kernels

        def go() -> int:
            if way == "insert_python_split":
                live._split_kernels = None
            try:
                for e in block:
                    one(e)
            finally:
                live._split_kernels = kernels
            return len(block)
        return go

    rates: dict[str, dict[str, list[float]]] = {w: {"alone": [], "with_reader": []} for w in ways}
    lat: dict[str, list[float]] = {w: [] for w in ways}
    per_round = 2 * len(ways) * args.block
    rounds = 0
    while pos + per_round <= args.n and (args.rounds is None or rounds < args.rounds):
        order = ways if rounds % 2 == 0 else ways[::-1]
        for with_reader in (False, True):
            for way in order:
                r = insert_rate(work_for(way, pos, pos + args.block), reader if with_reader else None, q, lat[way])
                rates[way]["with_reader" if with_reader else "alone"].append(round(r, 1))
                pos += args.block
        rounds += 1
    if rounds == 0:
        raise SystemExit(f"--block {args.block} is too large: a round of {per_round} entries does not fit in the "
                         f"last 10% ({args.n - pos} entries)")
    live.check()
    out = {"dataset": dataset, "n": args.n, "n_base": n0, "n_inserted": pos - n0, "block": args.block,
           "batch": args.batch, "rounds": rounds, "backend": live.backend, "tree": live.stats(), "ways": {}}
    for way in ways:
        row = {}
        for mode in ("alone", "with_reader"):
            v = np.array(rates[way][mode])
            row[mode] = {"median_per_s": round(float(np.median(v)), 1), "min_per_s": round(float(v.min()), 1),
                         "blocks_per_s": rates[way][mode]}
        row["reader_p50_ms"] = round(float(np.percentile(lat[way], 50)), 4)
        row["reader_p99_ms"] = round(float(np.percentile(lat[way], 99)), 4)
        row["searches"] = len(lat[way])
        out["ways"][way] = row
        log(f"  {way:15s} alone median {row['alone']['median_per_s']:9,.0f}/s (min {row['alone']['min_per_s']:,.0f})"
            f"  beside the reader median {row['with_reader']['median_per_s']:9,.0f}/s (min "
            f"{row['with_reader']['min_per_s']:,.0f}); reader p50 / p99 {row['reader_p50_ms']:.3f} / "
            f"{row['reader_p99_ms']:.3f} ms")
    for other, key in (("insert_previous", "previous"), ("insert_python_split", "python_split")):
        if other not in ways:
            continue
        for mode in ("alone", "with_reader"):
            ratio = np.array(rates["insert"][mode]) / np.array(rates[other][mode])
            out["ways"]["insert"][f"ratio_to_{key}_{mode}"] = {
                "median": round(float(np.median(ratio)), 3), "min": round(float(ratio.min()), 3),
                "max": round(float(ratio.max()), 3)}
            log(f"  insert / {other} {mode}: paired ratio median {np.median(ratio):.2f} (min "
                f"{ratio.min():.2f}, max {ratio.max():.2f}, {ratio.size} pairs)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--datasets", nargs="+", choices=sorted(DATASETS), default=["echo", "alt"])
    ap.add_argument("--dim", type=int, default=513)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--block", type=int, default=2500, help="entries per timed block")
    ap.add_argument("--batch", type=int, default=64, help="entries per insert_arrays call")
    ap.add_argument("--rounds", type=int, default=None, help="at most this many rounds (default: until the last "
                    "10%% is in)")
    ap.add_argument("--previous", action="store_true", help="also time the insert path before 2026-12-24")
    ap.add_argument("--python-split", action="store_true", help="also time insert with the numpy Eq. 5 split "
                    "path (before the split kernels)")
    ap.add_argument("--build-threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/insert_rate_1e6.json")
    args = ap.parse_args()
    if args.block < 1 or args.batch < 1:
        raise SystemExit("--block and --batch must be >= 1")
    if args.n < 100:
        raise SystemExit("--n must be >= 100 (the last 10% is grown in blocks)")
    one_thread()
    t0 = time.time()
    results = []
    for d in args.datasets:
        results.append(run(d, args))
        gc.collect()  # one tree and its data at a time
    doc = {"machine": cpu_name(), "cores": os.cpu_count(), "started": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                     time.gmtime(t0)),
           "seconds": round(time.time() - t0, 1), "results": results}
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
