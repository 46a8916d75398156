r"""Building and consolidating the cone tree (Sec. 3.2, App. B): the mutable form of the tree.

:class:`TreeBuilder` holds a tree of :class:`BuildNode` objects over an :class:`EntryTable` (rows referenced by
index) and does the work of construction and consolidation: top-down insertion (Eq. 4), violation-ratio
splits by Lorentzian 2-means (Eq. 5, App. B.1), merging of redundant siblings and single-child chains,
near-duplicate removal, and centroid/label refresh; :meth:`TreeBuilder.freeze` lays it out as the flat arrays
of a :class:`~echo_vla.memory.tree.ConeTree` (a :class:`TreeLayout`). :func:`build_layout` and
:func:`consolidate_layout` are the two recipes ``ConeTree.build`` and ``ConeTree.consolidated`` run.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ._threads import in_two_halves
from .beam import TreeView, beam_search_numpy
from .entry import EntryTable, StringColumn, take_rows
from .lorentz_np import (
    centroid_from_sum,
    dist_rows,
    exterior_angle_from_inner,
    half_aperture_np,
    nearer_second,
    split_direction,
    two_means_np,
)

try:  # row moves of the bulk build without temporaries; the numpy fallback builds the same tree
    from ._build_nb import count_false as _count_false_nb
    from ._build_nb import partition_range as _partition_range_nb
except ImportError:  # pragma: no cover - numba is an optional extra
    _partition_range_nb = None

_PARALLEL_ROWS = 1 << 16  # a node this big is moved by two threads (each half of its rows)


def _partition_into(src: np.ndarray, mask: np.ndarray, dst: np.ndarray) -> int:
    """``dst[:] = concatenate([src[~mask], src[mask]])``; returns ``(~mask).sum()``.

    With numba, a big node's rows are moved by two threads, one half of the rows each: the copy and the first
    touch of a new buffer's pages (which cost more than the copy on this project's VMs) run on both cores.
    The result is the same array either way."""
    n = int(src.shape[0])
    if _partition_range_nb is not None:
        na = int(_count_false_nb(mask, 0, n))
        if n < _PARALLEL_ROWS:
            _partition_range_nb(src, mask, dst, 0, n, 0, na)
            return na
        mid = n // 2
        a_lo = int(_count_false_nb(mask, 0, mid))
        in_two_halves(lambda: _partition_range_nb(src, mask, dst, 0, mid, 0, na),
                      lambda: _partition_range_nb(src, mask, dst, mid, n, a_lo, na + mid - a_lo))
        return na
    na = n - int(np.count_nonzero(mask))
    dst[:na] = src[~mask]
    dst[na:] = src[mask]
    return na


__all__ = ["ConeTreeConfig", "TreeBuilder", "BuildNode", "TreeLayout", "build_layout", "build_layout_partitioned",
           "consolidate_layout",
           "violation_ratio", "opens_new_branch", "segment_sums", "near_duplicate_candidates"]


@dataclass
class ConeTreeConfig:
    """Tree construction and consolidation settings (paper defaults where the paper gives one).

    ``K``: cone constant of ``omega`` (App. B.2). ``tau_split``: violation ratio above which a node splits
    (Eq. 5, App. B.1: 0.3). ``leaf_capacity``: a leaf above this splits whatever its ratio; ``min_split_size``:
    a leaf with fewer entries is never split (a ratio over a handful of entries is noise), and sibling leaves
    merge when together they would stay below it. ``max_children``: internal fan-out bound (Eq. 4 opens new
    branches only below it; consolidation groups children by 2-means above it and absorbs a child's
    children while the bound allows). ``dedup_dist``: entries of one leaf closer than this geodesic distance
    are merged into one with a summed ``count``.
    """

    K: float = 0.1
    c: float = 1.0
    tau_split: float = 0.3
    leaf_capacity: int = 1024
    min_split_size: int = 256
    max_children: int = 4
    max_depth: int = 32
    kmeans_iters: int = 6
    kmeans_sample: int = 2048
    dedup_dist: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.K > 0:
            raise ValueError(f"K must be > 0, got {self.K}")
        if not self.c > 0:
            raise ValueError(f"c must be > 0, got {self.c}")
        if not 0.0 <= self.tau_split <= 1.0:
            raise ValueError(f"tau_split must be in [0, 1], got {self.tau_split}")
        if self.leaf_capacity < 2 or self.min_split_size < 2:
            raise ValueError("leaf_capacity and min_split_size must be >= 2")
        if self.min_split_size > self.leaf_capacity:
            raise ValueError("min_split_size must not exceed leaf_capacity")
        if self.max_children < 2:
            raise ValueError(f"max_children must be >= 2, got {self.max_children}")
        if self.kmeans_iters < 1 or self.kmeans_sample < 2:
            raise ValueError(f"kmeans_iters must be >= 1 and kmeans_sample >= 2, got {self.kmeans_iters} and "
                             f"{self.kmeans_sample}")
        if self.max_depth < 1:
            raise ValueError(f"max_depth must be >= 1, got {self.max_depth}")
        if self.dedup_dist < 0:
            raise ValueError(f"dedup_dist must be >= 0, got {self.dedup_dist}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)



# ---------------------------------------------------------------------------------------------- cone tests
def _phi_omega(centroid: np.ndarray, z: np.ndarray, K: float, c: float) -> tuple[np.ndarray, float]:
    """phi(centroid, z_i) for rows z (App. B.2) and omega(centroid)."""
    centroid = np.asarray(centroid, dtype=np.float64)
    flip = centroid.astype(np.float32)
    flip[0] = -flip[0]
    z = np.asarray(z, dtype=np.float32)
    ip = z @ flip
    snorm = float(np.linalg.norm(centroid[1:]))
    phi = exterior_angle_from_inner(ip, centroid[0], snorm, z[:, 0].astype(np.float64), c)
    return phi, float(half_aperture_np(snorm, K, c))


def violation_ratio(centroid: np.ndarray, z: np.ndarray, weights: np.ndarray | None = None, *, K: float = 0.1,
                    c: float = 1.0) -> float:
    r"""``r_viol(mu) = (1/|Z_mu|) sum_z 1[phi(z_mu, z) > omega(z_mu)]`` (Eq. 5), count-weighted."""
    if len(z) == 0:
        return 0.0
    phi, omega = _phi_omega(centroid, z, K, c)
    w = np.ones(len(z)) if weights is None else np.asarray(weights, dtype=np.float64)
    return float((w * (phi > omega)).sum() / w.sum())


def opens_new_branch(centroids: np.ndarray, z: np.ndarray, *, K: float = 0.1, c: float = 1.0) -> bool:
    r"""Eq. 4: ``z`` opens a new branch iff ``phi(z_mu, z) > omega(z_mu)`` for every candidate node ``mu``."""
    if len(centroids) == 0:
        return True
    cents = np.asarray(centroids, dtype=np.float64)
    flip = cents.copy()
    flip[:, 0] = -flip[:, 0]
    zz = np.asarray(z, dtype=np.float64)
    ip = flip @ zz
    snorm = np.linalg.norm(cents[:, 1:], axis=1)
    x0 = math.sqrt(1.0 / c + float((zz[1:] ** 2).sum()))
    phi = exterior_angle_from_inner(ip, cents[:, 0], snorm, x0, c)
    return bool(np.all(phi > half_aperture_np(snorm, K, c)))


# ---------------------------------------------------------------------------------------------- builder
class TreeLayout(NamedTuple):
    """A frozen tree's parts, the arguments of ``ConeTree(table, arrays, labels, config)``: the entries in
    leaf order, the per-node arrays of ``ConeTree.ARRAY_KEYS`` and the node labels."""

    table: EntryTable
    arrays: dict[str, np.ndarray]
    labels: StringColumn


def build_layout(table: EntryTable, config: ConeTreeConfig) -> TreeLayout:
    """A tree over ``table`` from scratch: every entry in one leaf, split top-down by Eq. 5 and the capacity
    bound, then compacted."""
    b = TreeBuilder(table, config)
    if len(table):
        leaf = b.new_leaf(b.root, np.arange(len(table), dtype=np.int64))
        b.split_recursive(leaf, block=table.z)
        b.compact(b.root)
    return b.freeze()


class _TopNode:
    """A node of the sampled top of a partitioned build: ``flip`` holds the difference of its two children's
    2-means centroids (second minus first) with the time coordinate negated (a row goes to the second child
    when its product with it is positive: the nearer centroid, :func:`nearer_second`), ``None`` for a
    partition."""

    __slots__ = ("parent", "depth", "sample", "flip", "children", "part")

    def __init__(self, parent: int, depth: int, sample: np.ndarray) -> None:
        self.parent, self.depth, self.sample = parent, depth, sample
        self.flip: np.ndarray | None = None
        self.children: tuple[int, int] = (-1, -1)
        self.part = -1


def _sampled_top(sample: np.ndarray, weights: np.ndarray, n_total: int, part_rows: int, config: ConeTreeConfig,
                 rng: np.random.Generator) -> list[_TopNode]:
    """The top of the tree from a uniform sample of the rows: a node whose share of the sample stands for
    more than ``part_rows`` rows is split by Lorentzian 2-means (App. B.1, fitted on ``kmeans_sample`` of its
    sample rows, as the in-memory build fits a big node) -- such a node always splits there too, being over
    ``leaf_capacity`` (Eq. 5) -- and the others are the partitions."""
    nodes = [_TopNode(-1, 0, np.arange(sample.shape[0]))]
    scale = n_total / max(1, sample.shape[0])
    stack = [0]
    while stack:
        i = stack.pop()
        nd = nodes[i]
        if nd.sample.size * scale <= part_rows or nd.sample.size < 2 or nd.depth >= config.max_depth - 1:
            continue
        x, w = sample[nd.sample], weights[nd.sample]
        if x.shape[0] > config.kmeans_sample:
            fit = np.sort(rng.choice(x.shape[0], config.kmeans_sample, replace=False))
            xf, wf = x[fit], w[fit]
        else:
            xf, wf = x, w
        _, cents = two_means_np(xf, wf, iters=config.kmeans_iters, seed=int(rng.integers(1 << 31)), c=config.c)
        second = nearer_second(x, cents)
        if second.all() or not second.any():
            continue  # the sample cannot be separated: this node is a partition, whatever its size
        nd.flip = split_direction(cents)  # nearer_second's test vector, kept for _route
        a, b = len(nodes), len(nodes) + 1
        nodes.append(_TopNode(i, nd.depth + 1, nd.sample[~second]))
        nodes.append(_TopNode(i, nd.depth + 1, nd.sample[second]))
        nd.children = (a, b)
        stack.extend([b, a])
    parts = 0
    for nd in nodes:
        if nd.flip is None:
            nd.part, parts = parts, parts + 1
    return nodes


def _route(x: np.ndarray, nodes: list[_TopNode]) -> np.ndarray:
    """The partition of every row of ``x``: down the sampled top, one product per level (:func:`nearer_second`)."""
    internal = [i for i, nd in enumerate(nodes) if nd.flip is not None]
    part = np.array([nd.part for nd in nodes], np.int64)
    if not internal:
        return np.zeros(x.shape[0], np.int64)
    col = np.full(len(nodes), -1, np.int64)
    col[internal] = np.arange(len(internal))
    kids = np.array([nd.children for nd in nodes], np.int64)
    prod = x @ np.ascontiguousarray(np.stack([nodes[i].flip for i in internal]).T)  # [rows, internal]
    cur = np.zeros(x.shape[0], np.int64)
    rows = np.arange(x.shape[0])
    while True:
        k = col[cur]
        inner = k >= 0
        if not inner.any():
            return part[cur]
        kk = np.where(inner, k, 0)
        second = prod[rows, kk] > 0
        cur = np.where(inner, kids[cur, second.astype(np.int64)], cur)


def build_layout_partitioned(table: EntryTable, config: ConeTreeConfig, workdir: str | os.PathLike, *,
                             part_rows: int = 1 << 20, sample_rows: int | None = None, chunk: int = 1 << 16,
                             protected: np.ndarray | None = None,
                             progress: Callable[[str], None] | None = None) -> TreeLayout:
    """A tree over a table too big to build in memory (its ``z`` typically an ``np.memmap``), written to
    ``workdir/z.npy``: the layout's ``table.z`` is a memory map of that file.

    The top of the tree is fitted on a uniform sample (:func:`_sampled_top`) down to partitions of about
    ``part_rows`` rows; one pass over ``z`` routes every row to its partition, a second copies the rows into
    ``workdir/routed.f32`` grouped by partition (both read ``z`` in order); each partition is then read into
    memory and split top-down like a bulk build (Eq. 5, App. B.1); the whole tree is compacted and frozen
    as :func:`build_layout` does, the entries gathered into ``z.npy`` in leaf order window by window.
    Peak memory: about two partitions of ``z`` (``2 * part_rows * dim * 4`` bytes) plus the non-vector
    columns; disk: two copies of ``z`` (the routed copy is deleted at the end).

    The tree differs from :func:`build_layout`'s only in where the top splits' 2-means are fitted (a sample
    of the node's rows either way: ``kmeans_sample`` of them) and in the random draws. ``protected`` (a
    boolean per row) marks rows that near-duplicate merging keeps (a consolidation's stored entries keep their
    ids; a newer near-duplicate is merged into them).
    """
    say = progress or (lambda msg: None)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    n, dim = len(table), table.dim
    if part_rows < config.leaf_capacity:
        raise ValueError(f"part_rows ({part_rows}) must be at least leaf_capacity ({config.leaf_capacity})")
    z_path, routed_path = work / "z.npy", work / "routed.f32"
    for f in (z_path, routed_path):
        if f.exists():
            raise ValueError(f"{f} exists: give a partitioned build an empty working directory")
    if protected is not None and np.shape(protected) != (n,):
        raise ValueError(f"protected must hold one flag per row ({n}), got shape {np.shape(protected)}")
    if n == 0:  # nothing to partition (and no file to map)
        return build_layout(table, config)
    rng = np.random.default_rng(config.seed)
    n_parts = max(1, math.ceil(n / part_rows))
    s = min(n, sample_rows or 8 * config.kmeans_sample * n_parts)
    srows = np.sort(rng.choice(n, s, replace=False)) if s < n else np.arange(n)
    sample = take_rows(table.z, srows, np.empty((s, dim), np.float32))  # sorted rows: a mapped z is read forwards
    nodes = _sampled_top(sample, table.count[srows].astype(np.float64), n, part_rows, config, rng)
    del sample
    parts = sum(1 for nd in nodes if nd.part >= 0)
    say(f"top of the tree from {s} sampled rows: {parts} partitions of ~{n // parts} rows")
    label = np.empty(n, np.int64)
    for a in range(0, n, chunk):
        label[a: a + chunk] = _route(np.asarray(table.z[a: a + chunk]), nodes)
    order0 = np.argsort(label, kind="stable")
    sizes = np.bincount(label, minlength=parts)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    del label
    say(f"rows routed; partition sizes {int(sizes.min())}..{int(sizes.max())}")
    routed = np.memmap(routed_path, dtype=np.float32, mode="w+", shape=(max(n, 1), dim))[:n]
    pos = np.empty(n, np.int64)
    pos[order0] = np.arange(n)
    for a in range(0, n, chunk):
        routed[pos[a: a + chunk]] = table.z[a: a + chunk]
    del pos
    rtable = table.take(order0, z_out=routed, z_filled=True)
    b = TreeBuilder(rtable, config)
    b.rng = rng
    if protected is not None:
        b.protected = np.asarray(protected, bool)[order0]
    del order0
    built: list[BuildNode] = [b.root]  # the top's internal nodes, then each partition as one leaf at its place
    for nd in nodes[1:]:
        par = built[nd.parent]
        if nd.part < 0:
            node = BuildNode(par, None, dim)
        else:
            lo, hi = int(starts[nd.part]), int(starts[nd.part + 1])
            node = BuildNode(par, np.arange(lo, hi, dtype=np.int64), dim)
        par.children.append(node)
        built.append(node)
    for i, nd in enumerate(nodes):
        if nd.part < 0:
            continue
        lo, hi = int(starts[nd.part]), int(starts[nd.part + 1])
        if i == 0:  # one partition: the whole table in one leaf under the root, as build_layout starts
            leaf = BuildNode(b.root, np.arange(lo, hi, dtype=np.int64), dim)
            b.root.children.append(leaf)
        else:
            leaf = built[i]
        if hi > lo:
            block = np.array(routed[lo:hi])  # one sequential read of the partition
            leaf.sum = b.weighted_sum(leaf.rows, block)
            b.split_recursive(leaf, block=block)
            del block
        say(f"partition {nd.part + 1}/{parts} built ({hi - lo} rows)")
    for i in range(len(nodes) - 1, -1, -1):  # children after parents: the top's sums bottom-up
        if nodes[i].part < 0 or i == 0:
            node = built[i]
            node.sum = np.sum([ch.sum for ch in node.children], axis=0) if node.children else np.zeros(dim)
    b.compact(b.root)
    out: list[np.memmap] = []

    def alloc(m: int) -> np.ndarray:
        out.append(np.lib.format.open_memmap(z_path, mode="w+", dtype=np.float32, shape=(m, dim)))
        return out[0]

    layout = b.freeze(z_alloc=alloc)
    out[0].flush()
    del b, rtable, routed
    routed_path.unlink()
    say(f"tree laid out: {len(layout.table)} entries, {len(layout.labels)} nodes")
    return layout


def consolidate_layout(tree: TreeView, new: EntryTable, config: ConeTreeConfig) -> TreeLayout:
    """``tree``'s entries plus ``new`` (App. B.3): near-duplicates of stored entries merge into them, the
    others descend top-down (Eq. 4), touched leaves are de-duplicated and split (Eq. 5), redundant
    siblings merge, centroids and labels are refreshed. ``tree`` is left unchanged."""
    n = len(tree)
    b = TreeBuilder.thaw(tree, new, config)
    survivors = b.dedup_against(tree, np.arange(n, n + len(new), dtype=np.int64))
    touched = b.insert_rows(survivors)
    for leaf in touched:
        b.split_recursive(leaf, first_new=n)
    b.compact(b.root)
    return b.freeze()


class BuildNode:
    """A node of a :class:`TreeBuilder`: a leaf holds ``rows``, an internal node ``children``; ``sum`` is the
    count-weighted sum of its subtree's entries (its centroid is ``centroid_from_sum(sum)``)."""

    __slots__ = ("parent", "children", "rows", "sum")

    def __init__(self, parent: BuildNode | None, rows: np.ndarray | None, dim: int) -> None:
        self.parent = parent
        self.children: list[BuildNode] = []
        self.rows = rows  # leaf: int64 row indices into the builder's table; internal: None
        self.sum = np.zeros(dim, dtype=np.float64)

    @property
    def is_leaf(self) -> bool:
        return self.rows is not None


class TreeBuilder:
    """Mutable tree over an :class:`EntryTable` (rows referenced by index; :meth:`freeze` reorders)."""

    def __init__(self, table: EntryTable, config: ConeTreeConfig) -> None:
        self.table = table
        self.cfg = config
        self.dim = table.dim
        self.root = BuildNode(None, None, self.dim)
        self.count = table.count.astype(np.float64).copy()  # dedup adds into the kept row
        self.alive = np.ones(len(table), dtype=bool)
        self.rng = np.random.default_rng(config.seed)
        self._spare: np.ndarray | None = None  # a work buffer of split_recursive shaped like table.z
        self.protected: np.ndarray | None = None  # rows that de-duplication never drops (stored entries)

    # ------------------------------------------------------------------ helpers
    def weighted_sum(self, rows: np.ndarray, block: np.ndarray | None = None) -> np.ndarray:
        """``sum_i count_i z_i`` over ``rows`` (float32 products in chunks, accumulated in float64);
        ``block``, when given, is ``z[rows]`` already in memory."""
        acc = np.zeros(self.dim, np.float64)
        # a bulk build passes arange(N): slice z instead of gathering a copy (the same product, no copy)
        contiguous = rows.size > 0 and int(rows[-1]) - int(rows[0]) == rows.size - 1 and bool(
            np.all(np.diff(rows) == 1))
        for a in range(0, rows.size, 65536):
            r = rows[a: a + 65536]
            if block is not None:
                zr = block[a: a + r.size]
            else:
                zr = self.table.z[int(r[0]): int(r[-1]) + 1] if contiguous else self.table.z[r]
            acc += (self.count[r].astype(np.float32) @ zr).astype(np.float64)
        return acc

    def new_leaf(self, parent: BuildNode, rows: np.ndarray) -> BuildNode:
        leaf = BuildNode(parent, rows, self.dim)
        leaf.sum = self.weighted_sum(rows) if rows.size else np.zeros(self.dim)
        parent.children.append(leaf)
        return leaf

    def centroid(self, node: BuildNode) -> np.ndarray:
        return centroid_from_sum(node.sum, self.cfg.c)

    def _add_up(self, node: BuildNode | None, delta: np.ndarray) -> None:
        while node is not None:
            node.sum += delta
            node = node.parent

    def depth_of(self, node: BuildNode) -> int:
        d = 0
        while node.parent is not None:
            node, d = node.parent, d + 1
        return d

    # ------------------------------------------------------------------ thaw
    @classmethod
    def thaw(cls, tree: TreeView, new: EntryTable, config: ConeTreeConfig) -> TreeBuilder:
        """A builder over ``tree``'s entries then ``new``'s, with ``tree``'s structure (new rows unplaced)."""
        b = cls(EntryTable.concat([tree.table, new]), config)
        nodes: list[BuildNode] = [b.root]
        for i in range(1, tree.num_nodes):
            par = nodes[int(tree.parent[i])]
            rows = np.arange(tree.entry_start[i], tree.entry_start[i] + tree.entry_count[i]) \
                if tree.is_leaf[i] else None
            node = BuildNode(par, rows, b.dim)
            par.children.append(node)
            nodes.append(node)
        if tree.is_leaf[0]:  # a one-node tree: move its entries under a proper leaf
            b.new_leaf(b.root, np.arange(len(tree.table), dtype=np.int64))
        else:
            for i in range(tree.num_nodes - 1, 0, -1):  # children come after parents in BFS order
                node = nodes[i]
                if node.is_leaf:
                    node.sum = b.weighted_sum(node.rows)
                node.parent.sum += node.sum
        return b

    # ------------------------------------------------------------------ Eq. 4 insertion
    def insert_rows(self, rows: np.ndarray) -> list[BuildNode]:
        """Insert rows one at a time, top-down (Eq. 4); returns the leaves that received entries."""
        touched: dict[int, BuildNode] = {}
        c, K = self.cfg.c, self.cfg.K
        for r in rows.tolist():
            z = self.table.z[r].astype(np.float64)
            z[0] = math.sqrt(1.0 / c + float((z[1:] ** 2).sum()))
            node = self.root
            while not node.is_leaf:
                if not node.children:
                    node = self.new_leaf(node, np.zeros(0, np.int64))
                    break
                sums = np.stack([ch.sum for ch in node.children])
                cents = centroid_from_sum(sums, c)
                flip = cents.copy()
                flip[:, 0] = -flip[:, 0]
                ip = flip @ z
                snorm = np.linalg.norm(cents[:, 1:], axis=1)
                phi = exterior_angle_from_inner(ip, cents[:, 0], snorm, z[0], c)
                inside = phi <= half_aperture_np(snorm, K, c)
                if inside.any():
                    node = node.children[int(np.where(inside, phi, np.inf).argmin())]
                elif len(node.children) < self.cfg.max_children and self.depth_of(node) < self.cfg.max_depth:
                    node = self.new_leaf(node, np.zeros(0, np.int64))  # Eq. 4: a new semantic branch
                    break
                else:  # fan-out bound reached: follow the best-aligned child
                    node = node.children[int(phi.argmin())]
            node.rows = np.append(node.rows, r)
            self._add_up(node, self.count[r] * z)
            touched[id(node)] = node
        return list(touched.values())

    # ------------------------------------------------------------------ Eq. 5 splits
    def should_split(self, leaf: BuildNode, depth: int, block: np.ndarray | None = None) -> bool:
        n = leaf.rows.size
        if depth >= self.cfg.max_depth or n < 2:
            return False
        if n > self.cfg.leaf_capacity:
            return True
        if n < self.cfg.min_split_size:
            return False
        z = self.table.z[leaf.rows] if block is None else block
        r = violation_ratio(self.centroid(leaf), z, self.count[leaf.rows], K=self.cfg.K, c=self.cfg.c)
        return r > self.cfg.tau_split

    def two_means(self, rows: np.ndarray, block: np.ndarray | None = None) -> np.ndarray | None:
        """Lorentzian 2-means (App. B.1) of ``rows``: a boolean mask of the second cluster, or None when
        the rows cannot be separated. Fitted on a sample for big nodes, then every row is assigned to the
        nearer centroid (largest Minkowski inner product = smallest geodesic distance)."""
        x = self.table.z[rows] if block is None else block
        if rows.size > self.cfg.kmeans_sample:
            fit = np.sort(self.rng.choice(rows.size, self.cfg.kmeans_sample, replace=False))
            sample, weights = x[fit], self.count[rows[fit]]
        else:  # every row: the block itself, not a gathered copy of it
            sample, weights = x, self.count[rows]
        labels, cents, settled = two_means_np(sample, weights, iters=self.cfg.kmeans_iters,
                                              seed=int(self.rng.integers(1 << 31)), c=self.cfg.c,
                                              return_settled=True)
        if settled and sample is x:  # the last step's labels are the assignment to these centroids
            mask = labels.astype(bool)
        else:
            mask = nearer_second(x, cents)  # the steps' assignment, now over every row
        k = int(mask.sum())
        if k == 0 or k == rows.size:
            return None
        return mask

    def split_recursive(self, leaf: BuildNode, first_new: int = 0, block: np.ndarray | None = None) -> None:
        """Split ``leaf`` and then its children while :meth:`should_split` says so (Eq. 5, App. B.1);
        the leaves that stay are de-duplicated (rows ``>= first_new`` may be dropped). ``block`` may pass
        ``z[leaf.rows]`` when the caller has it (a bulk build passes the table's ``z``: read, never written).

        Every node's rows are one contiguous segment ``[lo, hi)`` of a work buffer, so each block is a view:
        a split writes its two children's rows (stably partitioned: the first cluster's, then the second's,
        each in row order) into the same segment of the other of two buffers, which held the node's parent
        and is free. No level allocates; each row is moved once per level."""
        owned = block is None  # the caller's array is read, never written
        if owned:
            block = self.table.z[leaf.rows]
        bufs: list[np.ndarray | None] = [block, None]  # the buffer of the nodes at even / odd depth below leaf
        stack = [(leaf, self.depth_of(leaf), 0, leaf.rows.size, 0)]
        while stack:
            node, depth, lo, hi, k = stack.pop()
            seg = bufs[k][lo:hi]
            if not self.should_split(node, depth, seg):
                self.dedup_leaf(node, first_new, seg)
                continue
            mask = self.two_means(node.rows, seg)
            if mask is None:
                continue
            nxt = 1 - k
            if bufs[nxt] is None or (nxt == 0 and not owned):  # only the top node reads the caller's array
                bufs[nxt] = np.empty_like(block)
                owned = owned or nxt == 0
                if bufs[nxt].shape == self.table.z.shape:
                    self._spare = bufs[nxt]  # freeze lays the entries out in it: its pages are faulted in
            child = bufs[nxt][lo:hi]
            na = _partition_into(seg, mask, child)
            rows = node.rows
            node.rows = None
            # children sums from one product; the other is the parent's minus it
            wb = self.count[rows[mask]]
            sum_b = (wb.astype(np.float32) @ child[na:]).astype(np.float64)
            a = BuildNode(node, rows[~mask], self.dim)
            b = BuildNode(node, rows[mask], self.dim)
            a.sum, b.sum = node.sum - sum_b, sum_b
            node.children.extend([a, b])
            stack.append((a, depth + 1, lo, lo + na, nxt))
            stack.append((b, depth + 1, lo + na, hi, nxt))

    # ------------------------------------------------------------------ near-duplicates
    def dedup_leaf(self, leaf: BuildNode, first_new: int = 0, block: np.ndarray | None = None) -> None:
        """Merge entries of ``leaf`` closer than ``dedup_dist``; only rows ``>= first_new`` are dropped
        (each into an earlier row, whose ``count`` grows), so stored entries keep their ids."""
        tol = self.cfg.dedup_dist
        rows = leaf.rows
        if tol <= 0 or rows.size < 2:
            return
        droppable = rows >= first_new
        if self.protected is not None:
            droppable &= ~self.protected[rows]
        if not droppable.any():
            return
        cand_i, cand_j = near_duplicate_candidates((self.table.z[rows] if block is None else block)[:, 1:],
                                                   tol, self.cfg.c)
        if cand_i.size == 0:
            return
        drop = np.zeros(rows.size, dtype=bool)
        for i, j in zip(cand_i.tolist(), cand_j.tolist(), strict=True):
            if drop[i] or drop[j] or not droppable[j]:
                continue
            if dist_rows(self.table.z[rows[i]], self.table.z[rows[j]], self.cfg.c) < tol:
                drop[j] = True
                self.count[rows[i]] += self.count[rows[j]]
                self.table.hits[rows[i]] += self.table.hits[rows[j]]
                self.alive[rows[j]] = False
        if drop.any():
            leaf.rows = rows[~drop]
            delta = self.weighted_sum(leaf.rows) - leaf.sum
            self._add_up(leaf, delta)

    def dedup_against(self, tree: TreeView, rows: np.ndarray) -> np.ndarray:
        """Merge new rows that nearly duplicate an entry of ``tree`` (found by the tree's own beam search,
        beam 3) into that entry; returns the rows still to insert. Centroid sums are refreshed by
        :meth:`freeze`."""
        tol = self.cfg.dedup_dist
        if tol <= 0 or len(tree) == 0:
            return rows
        keep = []
        for r in rows.tolist():
            hit, _, _ = beam_search_numpy(tree, self.table.z[r], 1, beam_width=3, trace=False)
            j = int(hit[0])
            if dist_rows(tree.z[j], self.table.z[r], self.cfg.c) < tol:
                self.count[j] += self.count[r]
                self.table.hits[j] += self.table.hits[r]
                self.alive[r] = False
            else:
                keep.append(r)
        return np.asarray(keep, dtype=np.int64)

    def leaves(self) -> list[BuildNode]:
        out, stack = [], [self.root]
        while stack:
            n = stack.pop()
            if n.is_leaf:
                out.append(n)
            else:
                stack.extend(n.children)
        return out

    # ------------------------------------------------------------------ merges and compaction
    def compact(self, node: BuildNode) -> None:
        """Bottom-up: drop empty nodes, collapse single-child chains, merge redundant sibling leaves, group
        an over-full node's children by 2-means, and absorb a child's children while the fan-out allows."""
        for ch in list(node.children):
            if not ch.is_leaf:
                self.compact(ch)
        node.children = [ch for ch in node.children if (ch.rows.size if ch.is_leaf else ch.children)]
        for i, ch in enumerate(node.children):  # an internal child with one child is redundant
            while not ch.is_leaf and len(ch.children) == 1:
                only = ch.children[0]
                only.parent = node
                node.children[i] = ch = only
        self.merge_sibling_leaves(node)
        self.bound_fanout(node)
        self.absorb_children(node)

    def bound_fanout(self, node: BuildNode) -> None:
        while len(node.children) > self.cfg.max_children:
            self.group_children(node)
            for g in node.children:
                if not g.is_leaf and len(g.children) > self.cfg.max_children:
                    self.bound_fanout(g)

    def merge_sibling_leaves(self, node: BuildNode) -> None:
        """Sibling leaves are redundant when together they are still below ``min_split_size`` (Eq. 5 would
        never have split them): merge nearest pairs first."""
        while True:
            small = [ch for ch in node.children if ch.is_leaf and ch.rows.size < self.cfg.min_split_size]
            if len(small) < 2:
                return
            cents = np.stack([self.centroid(ch) for ch in small])
            flip = cents.copy()
            flip[:, 0] = -flip[:, 0]
            close = -(cents @ flip.T)  # -<a, b>_L: larger means farther
            best, pair = np.inf, None
            for i in range(len(small)):
                for j in range(i + 1, len(small)):
                    if small[i].rows.size + small[j].rows.size < self.cfg.min_split_size and close[i, j] < best:
                        best, pair = close[i, j], (i, j)
            if pair is None:
                return
            a, b = small[pair[0]], small[pair[1]]
            a.rows = np.concatenate([a.rows, b.rows])
            a.sum = a.sum + b.sum
            node.children.remove(b)

    def group_children(self, node: BuildNode) -> None:
        """Split an over-full internal node: 2-means over its children's centroids (weighted by their
        subtree weight) puts them under two new intermediate nodes."""
        ch = node.children
        cents = np.stack([self.centroid(x) for x in ch]).astype(np.float32)
        weights = np.array([max(float(x.sum[0]), 1e-6) for x in ch], dtype=np.float32)
        lab, _ = two_means_np(cents, weights, iters=self.cfg.kmeans_iters,
                              seed=int(self.rng.integers(1 << 31)), c=self.cfg.c)
        if lab.min() == lab.max():  # degenerate: fall back to halves by the first principal direction
            order = np.argsort(cents[:, 1:] @ (cents[:, 1:].mean(0) + 1e-9))
            lab = np.zeros(len(ch), dtype=np.int64)
            lab[order[len(ch) // 2:]] = 1
        groups = []
        for g in (0, 1):
            inter = BuildNode(node, None, self.dim)
            inter.children = [x for x, lg in zip(ch, lab, strict=True) if lg == g]
            for x in inter.children:
                x.parent = inter
                inter.sum = inter.sum + x.sum
            groups.append(inter)
        node.children = groups

    def absorb_children(self, node: BuildNode) -> None:
        """Replace an internal child by its own children while the fan-out bound allows (largest first):
        the binary splits of Eq. 5 leave long chains that a beam search would otherwise walk one by one."""
        while True:
            internal = [ch for ch in node.children if not ch.is_leaf]
            if not internal:
                return
            internal.sort(key=lambda x: -float(x.sum[0]))
            done = True
            for ch in internal:
                if len(node.children) - 1 + len(ch.children) <= self.cfg.max_children:
                    i = node.children.index(ch)
                    for g in ch.children:
                        g.parent = node
                    node.children[i:i + 1] = ch.children
                    done = False
                    break
            if done:
                return

    # ------------------------------------------------------------------ freeze
    def freeze(self, z_alloc: Callable[[int], np.ndarray] | None = None) -> TreeLayout:
        """Lay the tree out as flat arrays (BFS node order, DFS entry order) with refreshed centroids.
        ``z_alloc(n)``, when given, returns the ``[n, dim]`` float32 array (a memory-mapped file for a tree
        too big for memory) that receives the entries' ``z`` in leaf order."""
        c = self.cfg.c
        bfs: list[BuildNode] = [self.root]
        parent_idx = [-1]
        depth = [0]
        i = 0
        while i < len(bfs):
            n = bfs[i]
            for ch in n.children:
                bfs.append(ch)
                parent_idx.append(i)
                depth.append(depth[i] + 1)
            i += 1
        index = {id(n): k for k, n in enumerate(bfs)}
        m = len(bfs)
        child_start = np.zeros(m, np.int64)
        child_count = np.zeros(m, np.int64)
        for k, n in enumerate(bfs):
            child_count[k] = len(n.children)
            child_start[k] = index[id(n.children[0])] if n.children else 0
        # DFS over leaves gives the entry order
        order_parts: list[np.ndarray] = []
        entry_start = np.zeros(m, np.int64)
        entry_count = np.zeros(m, np.int64)
        sub_lo = np.zeros(m, np.int64)
        sub_hi = np.zeros(m, np.int64)
        pos = 0
        stack: list[tuple[BuildNode, bool]] = [(self.root, False)]
        while stack:
            n, closing = stack.pop()
            k = index[id(n)]
            if closing:
                sub_hi[k] = pos
                continue
            sub_lo[k] = pos
            if n.is_leaf:
                order_parts.append(n.rows)
                entry_start[k] = pos
                entry_count[k] = n.rows.size
                pos += n.rows.size
                sub_hi[k] = pos
            else:
                stack.append((n, True))
                for ch in reversed(n.children):
                    stack.append((ch, False))
        order = np.concatenate(order_parts) if order_parts else np.zeros(0, np.int64)
        if z_alloc is not None:
            spare = z_alloc(order.size)
        else:
            spare = self._spare[:order.size] if self._spare is not None and len(self._spare) >= order.size else None
        self._spare = None
        table = self.table.take(order, z_out=spare)
        table.count = self.count[order].astype(np.int64)
        # refresh: exact weighted centroid of every subtree -- leaf sums over their entry slices, then
        # internal nodes bottom-up (children follow parents in BFS order)
        dim = self.dim
        sums = np.zeros((m, dim), np.float64)
        weight = np.zeros(m, np.int64)
        leaf_idx = np.nonzero(entry_count > 0)[0]
        if leaf_idx.size:
            leaf_idx = leaf_idx[np.argsort(entry_start[leaf_idx])]  # the leaves tile [0, N) in this order
            starts = entry_start[leaf_idx]
            sums[leaf_idx] = segment_sums(table.z, starts, entry_count[leaf_idx], table.count)
            weight[leaf_idx] = np.add.reduceat(table.count, starts)
        par = np.array(parent_idx, np.int64)
        for k in range(m - 1, 0, -1):
            sums[par[k]] += sums[k]
            weight[par[k]] += weight[k]
        empty = (sub_hi - sub_lo) == 0
        sums[empty] = 0.0
        sums[empty, 0] = 1.0  # an empty node sits at the origin
        centroids = centroid_from_sum(sums, c).astype(np.float32)
        labels = _mode_labels(table, sub_lo, sub_hi)
        arrays = {
            "centroid": centroids, "parent": np.array(parent_idx, np.int64), "depth": np.array(depth, np.int64),
            "child_start": child_start, "child_count": child_count, "entry_start": entry_start,
            "entry_count": entry_count, "sub_lo": sub_lo, "sub_hi": sub_hi, "weight": weight.astype(np.int64),
        }
        return TreeLayout(table, arrays, labels)


_SCREEN_DIRECTIONS = 8


def near_duplicate_candidates(zs: np.ndarray, tol: float, c: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    r"""Index pairs ``i < j`` (sorted by ``i``, then ``j``) that include every pair of rows with
    ``d_L(z_i, z_j) < tol``, from the space coordinates ``zs [n, n_space]`` (float32) alone.

    The bound: with ``L = |x_s - y_s|^2 - (x_0 - y_0)^2``, the squared chord of :func:`dist_rows`, and
    ``|x_0 - y_0| <= |x_s - y_s| s / sqrt(1/c + s^2)`` for ``s = max(|x_s|, |y_s|)``, ``d_L < tol`` gives
    ``|x_s - y_s|^2 < L_tol (1 + c s^2)`` with ``L_tol = (2 sinh(sqrt(c) tol / 2))^2 / c``. So a pair closer
    than ``tol`` is within ``R`` (that radius, plus the float32 rounding of a projection) along every unit
    direction: rows are sorted along the widest of a few fixed directions, the pairs inside a window of
    ``R`` kept, then those within ``R`` along every direction. Linear in ``n`` where rows are spread out;
    where a window holds too many pairs, the Gram matrix of ``zs`` screens instead.
    """
    n, ns = zs.shape
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    zs = np.asarray(zs, dtype=np.float32)
    gamma = 1.01 * ns * 2.0 ** -24  # relative error bound of a float32 dot product of length ns
    norms = np.sqrt(np.einsum("ij,ij->i", zs, zs))
    smax = float(norms.max()) * (1.0 + gamma)  # a bound on the largest norm despite its float32 rounding
    l_tol = (2.0 * math.sinh(math.sqrt(c) * tol / 2.0)) ** 2 / c
    # margins: float64 rounding of dist_rows' chord (absolute ~1e-15 s^2) and of the projections (gamma)
    radius = math.sqrt((l_tol + 1e-12 * (1.0 + smax * smax)) * (1.0 + c * smax * smax)) * (1.0 + 1e-4) \
        + 2.0 * gamma * (smax + 1.0)
    proj = zs @ _screen_directions(ns)  # [n, m]
    widest = int(np.argmax(proj.max(0) - proj.min(0)))
    order = np.argsort(proj[:, widest], kind="stable")
    p_sorted = proj[order, widest].astype(np.float64)
    ends = np.searchsorted(p_sorted, p_sorted + radius, side="right")
    per = ends - np.arange(n) - 1  # partners after each row in the sorted order
    total = int(per.sum())
    if total > 16 * n:  # crowded along every direction tried: the Gram screen is cheaper
        return _gram_candidates(zs, norms, radius)
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a = np.repeat(np.arange(n), per)
    b = a + 1 + (np.arange(total) - np.repeat(np.cumsum(per) - per, per))
    ia, ib = order[a], order[b]
    keep = np.all(np.abs(proj[ia] - proj[ib]) <= radius, axis=1)
    ia, ib = ia[keep], ib[keep]
    lo, hi = np.minimum(ia, ib), np.maximum(ia, ib)
    srt = np.lexsort((hi, lo))
    return lo[srt].astype(np.int64), hi[srt].astype(np.int64)


def _gram_candidates(zs: np.ndarray, norms: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` with ``|z_i - z_j| <= radius`` by the Gram matrix, widened for its float32 rounding."""
    sq = norms.astype(np.float64) ** 2
    d2 = sq[:, None] + sq[None, :] - 2.0 * (zs @ zs.T).astype(np.float64)
    slack = 1.01 * zs.shape[1] * 2.0 ** -24 * 2.0 * (sq[:, None] + sq[None, :])
    i, j = np.nonzero(np.triu(d2 <= radius * radius + slack, 1))
    return i.astype(np.int64), j.astype(np.int64)


_DIRECTIONS: dict[int, np.ndarray] = {}


def _screen_directions(ns: int) -> np.ndarray:
    """``[ns, m]`` fixed orthonormal directions of :func:`near_duplicate_candidates` (the same in every run)."""
    if ns not in _DIRECTIONS:
        g = np.random.default_rng(20261222).standard_normal((ns, min(_SCREEN_DIRECTIONS, ns)))
        q, _ = np.linalg.qr(g)
        _DIRECTIONS[ns] = np.ascontiguousarray(q.astype(np.float32))
    return _DIRECTIONS[ns]


def segment_sums(z: np.ndarray, starts: np.ndarray, counts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    r"""``sum_{i in [a, a+n)} w_i z_i`` for every segment ``(a, n)`` of the rows of ``z``, ``[S, n+1]`` float64.

    The weighted sums a node's Lorentzian centroid is made from (``centroid_from_sum``). One float32 BLAS
    product per segment (``w[a:a+n] @ z[a:a+n]``; float32 weights are exact for counts below 2^24),
    returned in float64: about 20x faster than ``np.add.reduceat(..., dtype=float64)`` and as accurate here
    (relative difference ~4e-7 on 120-row segments of 513-d entries).
    """
    out = np.zeros((len(starts), z.shape[1]), np.float64)
    w32 = np.asarray(weights, dtype=np.float32)
    for k, (a, n) in enumerate(zip(np.asarray(starts).tolist(), np.asarray(counts).tolist(), strict=True)):
        if n:
            out[k] = w32[a: a + n] @ z[a: a + n]
    return out


def _mode_labels(table: EntryTable, lo: np.ndarray, hi: np.ndarray) -> StringColumn:
    """The most frequent (count-weighted) sub-goal text of every node's entry range."""
    same = table.subgoal.uniform()
    if same is not None:  # one text (often none, as in a bank of bare vectors): no counting
        return StringColumn.from_list([same if b > a else "" for a, b in zip(lo.tolist(), hi.tolist(), strict=True)])
    texts = table.subgoal.to_list()
    codes_of: dict[str, int] = {}
    codes = np.fromiter((codes_of.setdefault(t, len(codes_of)) for t in texts), dtype=np.int64, count=len(texts))
    vocab = list(codes_of)
    labels = []
    for a, b in zip(lo.tolist(), hi.tolist(), strict=True):
        if b <= a:
            labels.append("")
            continue
        bc = np.bincount(codes[a:b], weights=table.count[a:b], minlength=0)
        labels.append(vocab[int(bc.argmax())])
    return StringColumn.from_list(labels)

