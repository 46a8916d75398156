r"""The entailment-cone memory tree (Sec. 3.2, App. B).

Internal nodes hold the Lorentzian centroid ``z_mu`` of their subtree and its cone half-aperture
``omega(z_mu)``; leaves hold entries. Two representations:

* :class:`ConeTree` is immutable and flat: one centroid matrix, child ranges (children of a node are
  contiguous in node order), and every leaf's entries a contiguous slice of one ``z`` matrix. Searches read
  it without locks; consolidation builds a new one and swaps the reference.
* ``_Builder`` is the mutable form consolidation works on: top-down insertion (Eq. 4), violation-ratio
  splits by Lorentzian 2-means (Eq. 5, App. B.1), merging of redundant siblings and single-child chains,
  near-duplicate removal, and centroid/label refresh, then :meth:`_Builder.freeze`.

Node order is breadth-first (so children are contiguous) and entries are ordered by a depth-first walk
of the leaves (so every subtree's entries are the contiguous range ``[sub_lo, sub_hi)``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from .entry import EntryTable, StringColumn
from .lorentz_np import (
    centroid_from_sum,
    dist_rows,
    exterior_angle_from_inner,
    half_aperture_np,
    two_means_np,
)

__all__ = ["ConeTreeConfig", "ConeTree", "NodeInfo", "violation_ratio", "opens_new_branch"]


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
        if self.max_depth < 1:
            raise ValueError(f"max_depth must be >= 1, got {self.max_depth}")
        if self.dedup_dist < 0:
            raise ValueError(f"dedup_dist must be >= 0, got {self.dedup_dist}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class NodeInfo(NamedTuple):
    """Read-only view of one tree node (for visualisation and inspection)."""

    index: int
    depth: int
    parent: int  # -1 for the root
    children: tuple[int, ...]
    size: int  # entries in the subtree (after near-duplicate merging)
    weight: int  # sum of the entries' counts
    label: str  # the most frequent sub-goal text in the subtree
    omega: float
    is_leaf: bool
    centroid: torch.Tensor  # [n+1]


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


# ---------------------------------------------------------------------------------------------- frozen tree
class ConeTree:
    """Immutable, array-backed cone tree. Build with :meth:`build`; grow with :meth:`consolidated`."""

    ARRAY_KEYS = ("centroid", "parent", "depth", "child_start", "child_count", "entry_start", "entry_count",
                  "sub_lo", "sub_hi", "weight")

    def __init__(self, table: EntryTable, arrays: dict[str, np.ndarray], labels: StringColumn,
                 config: ConeTreeConfig) -> None:
        self.table = table
        self.config = config
        self.c = float(config.c)
        self.centroid = np.ascontiguousarray(arrays["centroid"], dtype=np.float32)
        self.parent = np.ascontiguousarray(arrays["parent"], dtype=np.int64)
        self.depth = np.ascontiguousarray(arrays["depth"], dtype=np.int64)
        self.child_start = np.ascontiguousarray(arrays["child_start"], dtype=np.int64)
        self.child_count = np.ascontiguousarray(arrays["child_count"], dtype=np.int64)
        self.entry_start = np.ascontiguousarray(arrays["entry_start"], dtype=np.int64)
        self.entry_count = np.ascontiguousarray(arrays["entry_count"], dtype=np.int64)
        self.sub_lo = np.ascontiguousarray(arrays["sub_lo"], dtype=np.int64)
        self.sub_hi = np.ascontiguousarray(arrays["sub_hi"], dtype=np.int64)
        self.weight = np.ascontiguousarray(arrays["weight"], dtype=np.int64)
        self.labels = labels
        m = self.centroid.shape[0]
        if m < 1:
            raise ValueError("a cone tree needs at least its root node")
        for k in self.ARRAY_KEYS[1:]:
            if getattr(self, k).shape != (m,):
                raise ValueError(f"tree array {k!r} has shape {getattr(self, k).shape}, expected ({m},)")
        if len(labels) != m:
            raise ValueError("tree labels do not match the node count")
        if self.centroid.shape[1] != table.dim:
            raise ValueError("tree centroids and entries have different dimensions")
        # cached per-node quantities for the search hot path
        c64 = self.centroid.astype(np.float64)
        self.snorm = np.linalg.norm(c64[:, 1:], axis=1)
        self.c0 = c64[:, 0]
        self.omega = half_aperture_np(self.snorm, config.K, self.c)
        self._c_c0 = self.c * self.c0  # search hot path: cos(phi) needs c * apex_0 and cos(omega)
        self._cos_omega = np.cos(self.omega)
        self._max_children = int(self.child_count.max()) if m else 0
        self.is_leaf = self.child_count == 0
        self.is_leaf[0] = m == 1 and len(table) > 0  # the root is a leaf only in a one-node tree

    # ------------------------------------------------------------------ basic read API
    def __len__(self) -> int:
        return len(self.table)

    @property
    def num_nodes(self) -> int:
        return self.centroid.shape[0]

    @property
    def dim(self) -> int:
        return self.table.dim

    @property
    def z(self) -> np.ndarray:
        """All entry vectors ``[N, n+1]`` float32, in leaf order."""
        return self.table.z

    @property
    def max_depth(self) -> int:
        return int(self.depth.max()) if self.num_nodes else 0

    def children(self, i: int) -> range:
        a = int(self.child_start[i])
        return range(a, a + int(self.child_count[i]))

    def leaf_rows(self, i: int) -> range:
        a = int(self.entry_start[i])
        return range(a, a + int(self.entry_count[i]))

    def node(self, i: int) -> NodeInfo:
        i = int(i)
        return NodeInfo(
            index=i,
            depth=int(self.depth[i]),
            parent=int(self.parent[i]),
            children=tuple(self.children(i)),
            size=int(self.sub_hi[i] - self.sub_lo[i]),
            weight=int(self.weight[i]),
            label=self.labels[i],
            omega=float(self.omega[i]),
            is_leaf=bool(self.is_leaf[i]),
            centroid=torch.from_numpy(self.centroid[i].copy()),
        )

    def nodes(self) -> Iterator[NodeInfo]:
        """All nodes, breadth-first (root first)."""
        for i in range(self.num_nodes):
            yield self.node(i)

    def top_labels(self, i: int, top: int = 3) -> list[tuple[str, int]]:
        """The ``top`` most frequent sub-goal texts in node ``i``'s subtree, with their counts."""
        lo, hi = int(self.sub_lo[i]), int(self.sub_hi[i])
        cnt: Counter[str] = Counter()
        for r in range(lo, hi):
            cnt[self.table.subgoal[r]] += int(self.table.count[r])
        return cnt.most_common(top)

    def to_dict(self, include_centroids: bool = False) -> dict[str, Any]:
        """A JSON-serialisable description: config and one record per node (breadth-first)."""
        nodes = []
        for info in self.nodes():
            rec = {
                "id": info.index,
                "depth": info.depth,
                "parent": info.parent,
                "children": list(info.children),
                "size": info.size,
                "weight": info.weight,
                "label": info.label,
                "omega": info.omega,
                "leaf": info.is_leaf,
            }
            if include_centroids:
                rec["centroid"] = self.centroid[info.index].tolist()
            nodes.append(rec)
        return {"num_entries": len(self), "num_nodes": self.num_nodes, "config": self.config.to_dict(),
                "nodes": nodes}

    def stats(self) -> dict[str, Any]:
        leaves = np.nonzero(self.is_leaf)[0]
        sizes = self.entry_count[leaves]
        internal = np.nonzero(~self.is_leaf)[0]
        return {
            "entries": len(self),
            "weight": int(self.weight[0]) if self.num_nodes else 0,
            "nodes": self.num_nodes,
            "leaves": int(leaves.size),
            "depth": self.max_depth,
            "leaf_size_mean": float(sizes.mean()) if sizes.size else 0.0,
            "leaf_size_max": int(sizes.max()) if sizes.size else 0,
            "fanout_mean": float(self.child_count[internal].mean()) if internal.size else 0.0,
        }

    def check(self) -> None:
        """Validate the structural invariants; raises ValueError on the first violation."""
        m, n = self.num_nodes, len(self)
        seen = np.zeros(n, dtype=np.int64)
        for i in range(m):
            if self.is_leaf[i]:
                a, b = int(self.entry_start[i]), int(self.entry_start[i] + self.entry_count[i])
                if not (0 <= a <= b <= n):
                    raise ValueError(f"leaf {i} has an invalid entry range")
                seen[a:b] += 1
                if (a, b) != (int(self.sub_lo[i]), int(self.sub_hi[i])):
                    raise ValueError(f"leaf {i}: subtree range differs from its entry range")
            else:
                if self.entry_count[i] != 0:
                    raise ValueError(f"internal node {i} holds entries")
                ch = self.children(i)
                for j in ch:
                    if self.parent[j] != i or self.depth[j] != self.depth[i] + 1:
                        raise ValueError(f"node {j}: wrong parent or depth")
                if len(ch) and (self.sub_lo[ch[0]] != self.sub_lo[i] or self.sub_hi[ch[-1]] != self.sub_hi[i]):
                    raise ValueError(f"node {i}: subtree range does not cover its children")
        if n and not np.all(seen == 1):
            raise ValueError("some entries are not held by exactly one leaf")

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {f"node.{k}": getattr(self, k) for k in self.ARRAY_KEYS}
        out["node.labels.bytes"] = self.labels.blob
        out["node.labels.offsets"] = self.labels.offsets
        out.update(self.table.to_arrays("entry."))
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], config: ConeTreeConfig) -> ConeTree:
        missing = [k for k in cls.ARRAY_KEYS if f"node.{k}" not in arrays]
        if missing:
            raise ValueError(f"tree file is missing arrays: {missing}")
        table = EntryTable.from_arrays_dict(arrays, "entry.")
        labels = StringColumn(arrays["node.labels.bytes"], arrays["node.labels.offsets"])
        return cls(table, {k: arrays[f"node.{k}"] for k in cls.ARRAY_KEYS}, labels, config)

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(cls, dim: int, config: ConeTreeConfig | None = None) -> ConeTree:
        config = config or ConeTreeConfig()
        return _Builder(EntryTable.empty(dim), config).freeze()

    @classmethod
    def build(cls, table: EntryTable | np.ndarray, config: ConeTreeConfig | None = None) -> ConeTree:
        """Build a tree over ``table`` (or a bare ``z`` matrix) from scratch: consolidation of every entry
        into an empty tree (one leaf split top-down by Eq. 5 and the capacity bound, then compacted)."""
        config = config or ConeTreeConfig()
        if isinstance(table, np.ndarray):
            table = EntryTable.from_arrays(table)
        b = _Builder(table, config)
        if len(table):
            leaf = b.new_leaf(b.root, np.arange(len(table), dtype=np.int64))
            b.split_recursive(leaf, block=table.z)
            b.compact(b.root)
        return b.freeze()

    def consolidated(self, new: EntryTable, config: ConeTreeConfig | None = None) -> ConeTree:
        """A new tree holding this tree's entries plus ``new`` (this one is left unchanged).

        Each new entry descends top-down (Eq. 4); touched leaves are de-duplicated and split when their
        violation ratio exceeds ``tau_split`` (Eq. 5); redundant siblings merge; centroids and labels are
        refreshed.
        """
        config = config or self.config
        if len(new) == 0 and config == self.config:
            return self
        if len(self) == 0:
            return ConeTree.build(new, config)
        b = _Builder.thaw(self, new, config)
        survivors = b.dedup_against(self, np.arange(len(self), len(self) + len(new), dtype=np.int64))
        touched = b.insert_rows(survivors)
        for leaf in touched:
            b.split_recursive(leaf, first_new=len(self))
        b.compact(b.root)
        return b.freeze()


# ---------------------------------------------------------------------------------------------- builder
class _Node:
    __slots__ = ("parent", "children", "rows", "sum")

    def __init__(self, parent: _Node | None, rows: np.ndarray | None, dim: int) -> None:
        self.parent = parent
        self.children: list[_Node] = []
        self.rows = rows  # leaf: int64 row indices into the builder's table; internal: None
        self.sum = np.zeros(dim, dtype=np.float64)

    @property
    def is_leaf(self) -> bool:
        return self.rows is not None


class _Builder:
    """Mutable tree over an :class:`EntryTable` (rows referenced by index; freeze() reorders)."""

    def __init__(self, table: EntryTable, config: ConeTreeConfig) -> None:
        self.table = table
        self.cfg = config
        self.dim = table.dim
        self.root = _Node(None, None, self.dim)
        self.count = table.count.astype(np.float64).copy()  # dedup adds into the kept row
        self.alive = np.ones(len(table), dtype=bool)
        self.rng = np.random.default_rng(config.seed)

    # ------------------------------------------------------------------ helpers
    def weighted_sum(self, rows: np.ndarray) -> np.ndarray:
        """``sum_i count_i z_i`` over ``rows`` (float32 products in chunks, accumulated in float64)."""
        acc = np.zeros(self.dim, np.float64)
        for a in range(0, rows.size, 65536):
            r = rows[a: a + 65536]
            acc += (self.count[r].astype(np.float32) @ self.table.z[r]).astype(np.float64)
        return acc

    def new_leaf(self, parent: _Node, rows: np.ndarray) -> _Node:
        leaf = _Node(parent, rows, self.dim)
        leaf.sum = self.weighted_sum(rows) if rows.size else np.zeros(self.dim)
        parent.children.append(leaf)
        return leaf

    def centroid(self, node: _Node) -> np.ndarray:
        return centroid_from_sum(node.sum, self.cfg.c)

    def _add_up(self, node: _Node | None, delta: np.ndarray) -> None:
        while node is not None:
            node.sum += delta
            node = node.parent

    def depth_of(self, node: _Node) -> int:
        d = 0
        while node.parent is not None:
            node, d = node.parent, d + 1
        return d

    # ------------------------------------------------------------------ thaw
    @classmethod
    def thaw(cls, tree: ConeTree, new: EntryTable, config: ConeTreeConfig) -> _Builder:
        b = cls(EntryTable.concat([tree.table, new]), config)
        nodes: list[_Node] = [b.root]
        for i in range(1, tree.num_nodes):
            par = nodes[int(tree.parent[i])]
            rows = np.arange(tree.entry_start[i], tree.entry_start[i] + tree.entry_count[i]) \
                if tree.is_leaf[i] else None
            node = _Node(par, rows, b.dim)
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
    def insert_rows(self, rows: np.ndarray) -> list[_Node]:
        """Insert rows one at a time, top-down (Eq. 4); returns the leaves that received entries."""
        touched: dict[int, _Node] = {}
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
    def should_split(self, leaf: _Node, depth: int, block: np.ndarray | None = None) -> bool:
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
        fit = np.arange(rows.size)
        if rows.size > self.cfg.kmeans_sample:
            fit = np.sort(self.rng.choice(rows.size, self.cfg.kmeans_sample, replace=False))
        _, cents = two_means_np(x[fit], self.count[rows[fit]], iters=self.cfg.kmeans_iters,
                                seed=int(self.rng.integers(1 << 31)), c=self.cfg.c)
        flip = cents.copy()
        flip[:, 0] = -flip[:, 0]
        ip = x @ flip.T
        mask = ip[:, 1] > ip[:, 0]
        k = int(mask.sum())
        if k == 0 or k == rows.size:
            return None
        return mask

    def split_recursive(self, leaf: _Node, first_new: int = 0, block: np.ndarray | None = None) -> None:
        """Split ``leaf`` and then its children while :meth:`should_split` says so (Eq. 5, App. B.1);
        the leaves that stay are de-duplicated (rows ``>= first_new`` may be dropped). ``block`` may pass
        ``z[leaf.rows]`` when the caller has it (avoids one copy of the whole matrix in a bulk build)."""
        stack = [(leaf, self.depth_of(leaf), block)]
        while stack:
            node, depth, block = stack.pop()
            if not self.should_split(node, depth, block):
                self.dedup_leaf(node, first_new, block)
                continue
            if block is None:
                block = self.table.z[node.rows]
            mask = self.two_means(node.rows, block)
            if mask is None:
                continue
            rows = node.rows
            node.rows = None
            # children sums from one product; the other is the parent's minus it
            wb = self.count[rows[mask]]
            sum_b = (wb.astype(np.float32) @ block[mask]).astype(np.float64)
            a = _Node(node, rows[~mask], self.dim)
            b = _Node(node, rows[mask], self.dim)
            a.sum, b.sum = node.sum - sum_b, sum_b
            node.children.extend([a, b])
            stack.append((a, depth + 1, block[~mask]))
            stack.append((b, depth + 1, block[mask]))

    # ------------------------------------------------------------------ near-duplicates
    def dedup_leaf(self, leaf: _Node, first_new: int = 0, block: np.ndarray | None = None) -> None:
        """Merge entries of ``leaf`` closer than ``dedup_dist``; only rows ``>= first_new`` are dropped
        (each into an earlier row, whose ``count`` grows), so stored entries keep their ids."""
        tol = self.cfg.dedup_dist
        rows = leaf.rows
        if tol <= 0 or rows.size < 2 or not (rows >= first_new).any():
            return
        zs = (self.table.z[rows] if block is None else block)[:, 1:]
        sq = (zs * zs).sum(1)
        # screen in float32 with the space-coordinate distance (|dx_s| >= ... ~ d for near points), then
        # confirm candidates in float64
        gram = zs @ zs.T
        d2 = sq[:, None] + sq[None, :] - 2.0 * gram
        screen = (4.0 * tol) ** 2 + 1e-5 * (1.0 + sq[:, None] + sq[None, :])
        cand_i, cand_j = np.nonzero(np.triu(d2 <= screen, 1))
        if cand_i.size == 0:
            return
        drop = np.zeros(rows.size, dtype=bool)
        for i, j in zip(cand_i.tolist(), cand_j.tolist(), strict=True):
            if drop[i] or drop[j] or rows[j] < first_new:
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

    def dedup_against(self, tree: ConeTree, rows: np.ndarray) -> np.ndarray:
        """Merge new rows that nearly duplicate an entry of ``tree`` (found by the tree's own beam search)
        into that entry; returns the rows still to insert. Centroid sums are refreshed by :meth:`freeze`."""
        tol = self.cfg.dedup_dist
        if tol <= 0 or len(tree) == 0:
            return rows
        from .retrieval import ConeTreeRetriever  # retrieval imports this module

        search = ConeTreeRetriever(tree, beam_width=3, count_hits=False, trace=False, backend="numpy")
        keep = []
        for r in rows.tolist():
            hit, _, _ = search._search_one(tree, self.table.z[r], 1)
            j = int(hit[0])
            if dist_rows(tree.z[j], self.table.z[r], self.cfg.c) < tol:
                self.count[j] += self.count[r]
                self.table.hits[j] += self.table.hits[r]
                self.alive[r] = False
            else:
                keep.append(r)
        return np.asarray(keep, dtype=np.int64)

    def leaves(self) -> list[_Node]:
        out, stack = [], [self.root]
        while stack:
            n = stack.pop()
            if n.is_leaf:
                out.append(n)
            else:
                stack.extend(n.children)
        return out

    # ------------------------------------------------------------------ merges and compaction
    def compact(self, node: _Node) -> None:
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

    def bound_fanout(self, node: _Node) -> None:
        while len(node.children) > self.cfg.max_children:
            self.group_children(node)
            for g in node.children:
                if not g.is_leaf and len(g.children) > self.cfg.max_children:
                    self.bound_fanout(g)

    def merge_sibling_leaves(self, node: _Node) -> None:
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

    def group_children(self, node: _Node) -> None:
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
            inter = _Node(node, None, self.dim)
            inter.children = [x for x, lg in zip(ch, lab, strict=True) if lg == g]
            for x in inter.children:
                x.parent = inter
                inter.sum = inter.sum + x.sum
            groups.append(inter)
        node.children = groups

    def absorb_children(self, node: _Node) -> None:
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
    def freeze(self) -> ConeTree:
        """Lay the tree out as flat arrays (BFS node order, DFS entry order) with refreshed centroids."""
        c = self.cfg.c
        bfs: list[_Node] = [self.root]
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
        stack: list[tuple[_Node, bool]] = [(self.root, False)]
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
        table = self.table.take(order)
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
        return ConeTree(table, arrays, labels, self.cfg)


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


def tree_from_entries(entries: Sequence, config: ConeTreeConfig | None = None) -> ConeTree:
    """Convenience: build a tree from a list of :class:`MemoryEntry`."""
    return ConeTree.build(EntryTable.from_entries(list(entries)), config)
