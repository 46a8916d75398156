"""`echo-vla memory build|consolidate|inspect|search`: work with a memory bank directory (docs/memory.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

memory_app = typer.Typer(help="Build, consolidate, inspect and search an ECHO memory bank.", no_args_is_help=True, rich_markup_mode=None)


def register(app: typer.Typer) -> None:
    app.add_typer(memory_app, name="memory")


def _fail(command: str, exc: Exception) -> None:
    """A bank problem is the user's to fix: one line on stderr, exit code 1, no traceback."""
    typer.echo(f"echo-vla memory {command}: error: {exc}", err=True)
    raise typer.Exit(code=1)


def _open_bank(command: str, bank_dir: Path, **kwargs):
    from echo_vla.memory import MemoryBank

    try:
        return MemoryBank.open(bank_dir, **kwargs)
    except ValueError as exc:
        _fail(command, exc)


_VERIFY = {"full": True, "quick": "quick", "none": False}
_VERIFY_HELP = ("How much of the tree file to check at open: full (its SHA-256), quick (only what is read into "
                "memory: a 1e7-entry bank opens in ~4 s instead of ~50), none.")


def _verify_mode(value: str):
    if value not in _VERIFY:
        raise typer.BadParameter(f"--verify must be one of {', '.join(_VERIFY)}, got {value!r}", param_hint="--verify")
    return _VERIFY[value]


def _load_vectors(path: Path, mapped: bool = False):
    import numpy as np

    if path.suffix == ".npy":
        z = np.load(path, allow_pickle=False, mmap_mode="r" if mapped else None)
        extra: dict = {}
    elif path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        arrays = load_file(str(path))
        if "z" not in arrays:
            raise typer.BadParameter(f"{path} has no tensor named 'z'")
        z = arrays["z"]
        extra = {}
    else:
        raise typer.BadParameter(f"--vectors must be a .npy or .safetensors file, got {path.name}")
    side = path.with_suffix(".json")
    if side.exists():  # optional per-row text: {"subgoal": [...], "instruction": [...], "source": [...]}
        extra = json.loads(side.read_text())
    return np.asarray(z, dtype=np.float32), extra


@memory_app.command("build")
def build(
    bank_dir: Path = typer.Argument(..., help="Bank directory (created if missing)."),
    synthetic: int = typer.Option(0, help="Add this many hierarchical synthetic memories."),
    vectors: Path | None = typer.Option(None, help="Add Lorentz vectors [N, n+1] from a .npy/.safetensors "
                                           "file ('z'); a sibling .json may hold subgoal/instruction/source lists."),
    dim: int = typer.Option(513, help="Vector dimension n+1 for a new bank (synthetic data)."),
    leaf_capacity: int = typer.Option(1024, help="Leaf capacity of the tree (new banks)."),
    min_split_size: int = typer.Option(256, help="Leaves smaller than this never split (new banks)."),
    seed: int = typer.Option(0, help="Seed of the synthetic memories and of the tree's 2-means splits."),
    partitioned: Path | None = typer.Option(
        None, "--partitioned", metavar="WORKDIR",
        help="Build a new bank's tree out of core in WORKDIR (for more memories than fit in memory twice, e.g. "
             "1e7: a .npy --vectors file is memory-mapped, the top of the tree is fitted on a sample and each "
             "partition of --part-rows is split in memory). Needs ~2x the vectors' size free in WORKDIR."),
    part_rows: int = typer.Option(1 << 20, min=2, help="Rows per partition of --partitioned (memory: ~2 x 4 x dim "
                                                       "bytes x this)."),
) -> None:
    """Create or extend a bank.

    The memories are consolidated straight into its tree."""
    import shutil

    import numpy as np
    from tqdm import tqdm

    from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable, MemoryBank
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    if (synthetic > 0) == (vectors is not None):
        raise typer.BadParameter("give exactly one of --synthetic N or --vectors FILE")
    if partitioned is not None:
        if (bank_dir / "bank.json").exists():
            _fail("build", ValueError(f"--partitioned builds a new bank, and {bank_dir} already holds one"))
        if partitioned.exists() and any(partitioned.iterdir()):
            _fail("build", ValueError(f"--partitioned needs an empty working directory, {partitioned} is not"))
    scratch: list[Path] = []
    if vectors is not None:
        z, extra = _load_vectors(vectors, mapped=partitioned is not None)
        dim = int(z.shape[1]) if z.ndim == 2 else dim
        table = EntryTable.from_arrays(z, subgoal=extra.get("subgoal"), instruction=extra.get("instruction"),
                                       source=extra.get("source"))
    else:
        cfg = SyntheticConfig(dim=dim)
        chunk = 50_000
        if partitioned is not None:  # generated into a file, chunk by chunk, not concatenated in memory
            partitioned.mkdir(parents=True, exist_ok=True)
            scratch.append(partitioned / "synthetic.npy")
            z = np.lib.format.open_memmap(scratch[0], mode="w+", dtype=np.float32, shape=(synthetic, dim))
        else:
            z = np.empty((synthetic, dim), np.float32)
        paths = []
        for a in tqdm(range(0, synthetic, chunk), desc="synthetic memories", unit="chunk"):
            zz, pp = synthetic_memories(min(chunk, synthetic - a), cfg, seed=seed * 1000 + a // chunk)
            z[a: a + len(zz)] = zz
            paths.append(pp)
        path = np.concatenate(paths)
        table = EntryTable.from_arrays(
            z, subgoal=[f"suite{p[0]}/task{p[1]}/subgoal{p[2]}" for p in path],
            instruction=[f"suite{p[0]} task{p[1]}" for p in path], source=[f"synthetic/suite{p[0]}" for p in path])
    config = ConeTreeConfig(leaf_capacity=leaf_capacity, min_split_size=min_split_size, seed=seed)
    if partitioned is not None:
        t0 = time.perf_counter()
        typer.echo(f"building the tree of {len(table)} memories in partitions of {part_rows} under {partitioned} ...")
        try:
            tree = ConeTree.build_partitioned(table, config, workdir=partitioned / "build", part_rows=part_rows,
                                              progress=lambda msg: typer.echo(f"  {msg}"))
            bank = MemoryBank.from_tree(bank_dir, tree)
        except ValueError as exc:
            _fail("build", exc)
        with bank:
            out = {"bank": str(bank_dir), "version": bank.version, "added": len(table), "entries": len(tree),
                   "nodes": tree.num_nodes, "depth": tree.max_depth, "seconds": round(time.perf_counter() - t0, 2)}
        del tree, table, z
        shutil.rmtree(partitioned / "build")  # the bank holds its own copy of the entries
        for f in scratch:
            f.unlink()
        typer.echo(json.dumps(out))
        return
    try:
        bank = MemoryBank(bank_dir, dim=dim, config=config)
    except ValueError as exc:
        _fail("build", exc)
    with bank:
        typer.echo(f"consolidating {len(table)} memories into {bank_dir} ...")
        rep = bank.add_to_tree(table)
        out = {"bank": str(bank_dir), "version": rep.version, "added": rep.drained, "entries": rep.entries_after,
               "nodes": rep.nodes, "depth": rep.depth, "seconds": round(rep.seconds, 2)}
    typer.echo(json.dumps(out))


@memory_app.command("consolidate")
def consolidate(
    bank_dir: Path = typer.Argument(..., help="Bank directory."),
    workdir: Path | None = typer.Option(
        None, "--workdir", help="Consolidate out of core in this directory (a tree too big to hold twice in "
                                "memory, e.g. 1e7 entries: rebuilt in partitions; up to ~3x its vectors' size of disk)."),
    part_rows: int = typer.Option(1 << 20, min=2, help="Rows per partition with --workdir."),
) -> None:
    """Consolidate the committed pool entries.

    They are drained into a new tree version (App. B.3)."""
    bank = _open_bank("consolidate", bank_dir)
    with bank:
        before = bank.counts()
        try:
            rep = bank.consolidate(workdir=workdir, part_rows=part_rows,
                                   progress=(lambda msg: typer.echo(f"  {msg}", err=True)) if workdir else None)
        except ValueError as exc:  # e.g. a pool row that went bad while the bank was open
            _fail("consolidate", exc)
        out = {"version": rep.version, "drained": rep.drained, "entries_before": rep.entries_before,
               "entries_after": rep.entries_after, "nodes": rep.nodes, "depth": rep.depth,
               "seconds": round(rep.seconds, 3), "pool_before": before, "pool_after": bank.counts()}
    typer.echo(json.dumps(out))


@memory_app.command("new-pool")
def new_pool(bank_dir: Path = typer.Argument(..., help="Bank directory whose pool.sqlite is missing.")) -> None:
    """Give a bank that lost its pool.sqlite a new, empty pool.

    The consolidated tree is kept. Only for a bank that `MemoryBank.open` refuses because its pool is missing, after a backup of the pool
    turned out not to exist: the lost pool's pending and committed entries cannot come back.
    """
    if (bank_dir / "pool.sqlite").exists():
        _fail("new-pool", ValueError(f"{bank_dir / 'pool.sqlite'} exists; this command only replaces a missing pool"))
    bank = _open_bank("new-pool", bank_dir, new_pool=True)
    with bank:
        typer.echo(f"{bank_dir}: new empty pool; tree version {bank.version} with {len(bank)} entries kept; "
                   f"counts {json.dumps(bank.counts())}")


@memory_app.command("inspect")
def inspect(
    bank_dir: Path = typer.Argument(..., help="Bank directory."),
    depth: int = typer.Option(1, help="Print the tree down to this depth."),
    as_json: bool = typer.Option(False, "--json", help="Print the whole tree as JSON (tree.to_dict())."),
    verify: str = typer.Option("full", help=_VERIFY_HELP),
) -> None:
    """Print a bank's counts, tree statistics and top levels.

    The top levels are shown with their sub-goal labels."""
    mode = _verify_mode(verify)
    t0 = time.perf_counter()
    bank = _open_bank("inspect", bank_dir, verify=mode)
    opened = time.perf_counter() - t0
    with bank:
        tree = bank.tree
        if as_json:
            typer.echo(json.dumps({"version": bank.version, "counts": bank.counts(), "tree": tree.to_dict()}))
            return
        typer.echo(f"bank {bank_dir}: version {bank.version}, dim {bank.dim}, c {bank.c}, opened in {opened:.2f} s")
        typer.echo(f"counts: {json.dumps(bank.counts())}")
        typer.echo(f"tree: {json.dumps(tree.stats())}")
        stack = [0]
        while stack:
            i = stack.pop()
            info = tree.node(i)
            if info.depth > depth:
                continue
            kind = "leaf" if info.is_leaf else f"{len(info.children)} children"
            typer.echo(f"{'  ' * info.depth}node {i}: {info.size} entries, {kind}, omega {info.omega:.3f}, "
                       f"label {info.label!r}")
            stack.extend(reversed(info.children))


@memory_app.command("search")
def search(
    bank_dir: Path = typer.Argument(..., help="Bank directory."),
    like: str | None = typer.Option(None, help="Use the stored vector of this entry id as the query."),
    synthetic: bool = typer.Option(False, help="Draw a fresh synthetic query (same hierarchy as `build`)."),
    k: int = typer.Option(10, help="Number of memories to return."),
    beam_width: int = typer.Option(3, help="Beam width of the cone-tree search (App. C.1: 3)."),
    max_leaves: int | None = typer.Option(None, min=1, help="Scan only this many of the beam's collected leaves, "
                                          "the nearest (default: all, as App. C.1)."),
    method: str = typer.Option("cone_tree", help="cone_tree | hyperbolic_knn"),
    seed: int = typer.Option(0, help="Seed of the synthetic query."),
    verify: str = typer.Option("full", help=_VERIFY_HELP),
) -> None:
    """Search a bank and print the hits.

    Each hit with its similarity, and the beam's path through the tree."""
    import torch

    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    if (like is None) == (not synthetic):
        raise typer.BadParameter("give exactly one of --like ID or --synthetic")
    bank = _open_bank("search", bank_dir, verify=_verify_mode(verify))
    with bank:
        if like is not None:
            e = bank.get(like)
            if e is None:
                raise typer.BadParameter(f"no entry with id {like!r} in {bank_dir}")
            q = e.z
        else:
            q = torch.from_numpy(synthetic_memories(1, SyntheticConfig(dim=bank.dim), seed=10_000 + seed)[0][0])
        if method == "cone_tree":
            r = bank.retriever("cone_tree", beam_width=beam_width, max_leaves=max_leaves)
        elif method == "hyperbolic_knn":
            r = bank.retriever("hyperbolic_knn")
        else:
            raise typer.BadParameter(f"unknown method {method!r}")
        t0 = time.perf_counter()
        r.search(q, k)  # the first call also loads (or compiles) the numba kernel
        first = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        res = r.search(q, k)
        ms = (time.perf_counter() - t0) * 1e3
        hits, trace = res.entries[0], res.trace[0]
        skipped = trace.get("skipped_leaves") or []
        typer.echo(f"{method}: {len(hits)} hits in {ms:.2f} ms (first call {first:.0f} ms), "
                   f"{trace.get('candidates')} candidates scanned"
                   + (f" in {len(trace['leaves'])} leaves ({len(skipped)} more collected, skipped)" if skipped else ""))
        for depth_rec in trace.get("depths", []):
            chosen = [n for n, s in zip(depth_rec["nodes"], depth_rec["selected"], strict=True) if s]
            typer.echo(f"  depth {depth_rec['depth']}: {len(depth_rec['nodes'])} children ranked, beam {chosen}")
        for rank, (e, s) in enumerate(zip(hits, res.scores[0].tolist(), strict=True), 1):
            typer.echo(f"{rank:3d}  {s:.4f}  {e.id}  {e.subgoal!r}")
