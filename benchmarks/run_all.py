"""`make bench`: every benchmark, one after the other (they share 2 cores; never run them in parallel).

    python benchmarks/run_all.py                 # retrieval (1e3..1e6), the 1e5 interleaved comparison with
                                                 # usearch-Lorentz, grown vs fresh trees over 5 build seeds
                                                 # at 1e6, the insert rate at 1e6, step overhead, serving load
    python benchmarks/run_all.py --quick         # smaller sizes, for a smoke run (minutes)
    python benchmarks/run_all.py --only retrieval step_overhead
    python benchmarks/run_all.py --with-1e7 /var/tmp/echo-1e7   # also the 1e7 bank (~22 min the first time, ~70 GB free there)

Each benchmark writes its JSON under benchmarks/results/; BENCHMARKS.md shows the tables with the command,
the machine and the date.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# goal 1 of issue 17 (BENCHMARKS.md): the cone tree and usearch-Lorentz interleaved in one process at 1e5
_INTERLEAVED_ENV = {"BEAMS": "4 6", "BUDGETS": "5:7 6:7 6:8 8:8 8:10", "EFS": "16 32 64", "OPENBLAS_NUM_THREADS": "1"}

FULL = {
    "retrieval": ["retrieval.py", "--sizes", "1000", "10000", "100000", "1000000"],
    "interleaved_echo": ["retrieval_interleaved.py", "echo", "100000", "2",
                         str(HERE / "results" / "retrieval_interleaved_1e5_echo.json")],
    "interleaved_alt": ["retrieval_interleaved.py", "alt", "100000", "2",
                        str(HERE / "results" / "retrieval_interleaved_1e5_alt.json")],
    "grown_vs_fresh": ["grown_vs_fresh.py", "--n", "1000000", "--queries", "1000", "--seeds",
                       *[str(s) for s in range(20)]],
    "insert_rate": ["insert_rate.py", "--n", "1000000", "--previous", "--python-split"],
    "step_overhead": ["step_overhead.py", "--n", "100000"],
    "serve_load": ["serve_load.py", "--prepare", "/tmp/echo-vla-serve-bench", "--clients", "8", "--hz", "15",
                   "--seconds", "60"],
}
QUICK = {
    "retrieval": ["retrieval.py", "--sizes", "1000", "10000", "--out", "/tmp/echo-vla-retrieval-quick.json"],
    "interleaved_echo": ["retrieval_interleaved.py", "echo", "10000", "2", "/tmp/echo-vla-interleaved-quick-echo.json"],
    "interleaved_alt": ["retrieval_interleaved.py", "alt", "10000", "2", "/tmp/echo-vla-interleaved-quick-alt.json"],
    "grown_vs_fresh": ["grown_vs_fresh.py", "--n", "10000", "--seeds", "0", "1", "--out",
                       "/tmp/echo-vla-grown-quick.json"],
    "insert_rate": ["insert_rate.py", "--n", "20000", "--block", "200", "--previous", "--python-split", "--out",
                    "/tmp/echo-vla-insert-rate-quick.json"],
    "step_overhead": ["step_overhead.py", "--n", "10000", "--repeats", "2", "--steps", "200",
                      "--out", "/tmp/echo-vla-step-quick.json"],
    "serve_load": ["serve_load.py", "--prepare", "/tmp/echo-vla-serve-bench", "--seconds", "10",
                   "--single-seconds", "5", "--out", "/tmp/echo-vla-serve-quick.json"],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes; results go to /tmp, not benchmarks/results")
    ap.add_argument("--only", nargs="+", choices=sorted(FULL), default=sorted(FULL))
    ap.add_argument("--with-1e7", metavar="WORKDIR", default=None,
                    help="also build and search a bank of 1e7 memories (benchmarks/retrieval_1e7.py, ~22 min the "
                         "first time, ~70 GB free in WORKDIR; its rows are merged into results/retrieval.json)")
    args = ap.parse_args()
    plan = dict(QUICK if args.quick else FULL)
    names = list(args.only)
    if args.with_1e7:
        plan["retrieval_1e7"] = ["retrieval_1e7.py", "--work", args.with_1e7]
        names.append("retrieval_1e7")
    failed = []
    for name in names:
        cmd = [sys.executable, str(HERE / plan[name][0]), *plan[name][1:]]
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        env = dict(os.environ, **_INTERLEAVED_ENV) if name.startswith("interleaved") else None
        rc = subprocess.call(cmd, env=env)
        print(f"== {name}: exit {rc} after {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
