r"""The frozen entailment-cone memory tree (Sec. 3.2, App. B).

Internal nodes hold the Lorentzian centroid ``z_mu`` of their subtree and its cone half-aperture
``omega(z_mu)``; leaves hold entries. :class:`ConeTree` is immutable and flat: one centroid matrix, child
ranges (children of a node are contiguous in node order), and every leaf's entries a contiguous slice of one
``z`` matrix. Searches read it without locks; consolidation (:mod:`.builder`) builds a new one and swaps the
reference.

Node order is breadth-first (so children are contiguous) and entries are ordered by a depth-first walk
of the leaves (so every subtree's entries are the contiguous range ``[sub_lo, sub_hi)``).
"""

from __future__ import annotations

import importlib.util
import os
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from .beam import LeafCodes, leaf_codes
from .builder import ConeTreeConfig, build_layout, build_layout_partitioned, consolidate_layout
from .entry import EntryTable, StringColumn, is_mapped
from .lorentz_np import half_aperture_np
from .resources import require_memory

__all__ = ["ConeTree", "NodeInfo"]

# the leaf codes only serve the numba search: without numba a build does not make them
_HAVE_NUMBA = importlib.util.find_spec("numba") is not None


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


# ---------------------------------------------------------------------------------------------- frozen tree
class ConeTree:
    """Immutable, array-backed cone tree. Build with :meth:`build`; grow with :meth:`consolidated`.

    Its public attributes are the read view searches use (:class:`~echo_vla.memory.beam.TreeView`), all
    indexed by node: ``centroid [M, n+1]`` float32, ``parent``, ``depth``, ``child_start``/``child_count``
    (children ``child_start[i] + range(child_count[i])``), ``entry_start``/``entry_count`` (a leaf's rows of
    ``table.z``), ``sub_lo``/``sub_hi`` (the subtree's rows), ``weight``, ``is_leaf``, and per-node cone
    quantities in float64: ``snorm`` (``||z_mu,s||``), ``c0``, ``c_c0`` (``c * z_mu,0``), ``omega`` (App.
    B.2) and ``cos_omega``; ``max_fanout`` is the largest ``child_count``, ``max_depth`` the largest
    ``depth``. Treat them as read-only.
    """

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
        self.c_c0 = self.c * self.c0  # search hot path: cos(phi) needs c * apex_0 and cos(omega)
        self.cos_omega = np.cos(self.omega)
        self.max_fanout = int(self.child_count.max()) if m else 0
        self.max_depth = int(self.depth.max())  # read by every search: not recomputed per call
        self.is_leaf = self.child_count == 0
        self.is_leaf[0] = m == 1 and len(table) > 0  # the root is a leaf only in a one-node tree
        self._codes: LeafCodes | None = None

    def search_codes(self) -> LeafCodes | None:
        """The int8 leaf codes the numba search scans (:func:`~echo_vla.memory.beam.leaf_codes`), kept once made:
        by :meth:`build` / :meth:`consolidated` where numba is installed, read back by :meth:`from_arrays`
        where the file has them, else by the first search or ``ConeTreeRetriever.warmup``; None for a tree
        with no entries.

        The tree is immutable, so two threads racing here compute the same codes and either result serves."""
        if self._codes is None and len(self.table):
            self._codes = leaf_codes(self.table.z, self.is_leaf, self.entry_start, self.entry_count)
        return self._codes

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
    # the stored int8 leaf codes: their arrays and the version of their arithmetic (beam.leaf_codes and
    # beam.code_error_slack); codes of another version are not read (they are made again on first search)
    # (format 2 adds x0, the entries' time coordinates: read from z they would touch every page of a mapped z)
    CODE_KEYS = ("codes", "scale", "slack", "x0", "leaf_mu")
    CODES_FORMAT = 2

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The tree as named arrays (``node.*``, ``entry.*``; ``codes.*`` when its leaf codes are made)."""
        out = {f"node.{k}": getattr(self, k) for k in self.ARRAY_KEYS}
        out["node.labels.bytes"] = self.labels.blob
        out["node.labels.offsets"] = self.labels.offsets
        out.update(self.table.to_arrays("entry."))
        if self._codes is not None:
            for k in self.CODE_KEYS:
                out[f"codes.{k}"] = getattr(self._codes, k)
            out["codes.format"] = np.array([self.CODES_FORMAT], np.int64)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], config: ConeTreeConfig) -> ConeTree:
        """The tree of :meth:`to_arrays`; stored leaf codes are taken as they are (they were made from the
        same ``entry.z``, and a bank checks the file's SHA-256 before this), so the first search does not
        make them again."""
        missing = [k for k in cls.ARRAY_KEYS if f"node.{k}" not in arrays]
        if missing:
            raise ValueError(f"tree file is missing arrays: {missing}")
        table = EntryTable.from_arrays_dict(arrays, "entry.")
        labels = StringColumn(arrays["node.labels.bytes"], arrays["node.labels.offsets"])
        tree = cls(table, {k: arrays[f"node.{k}"] for k in cls.ARRAY_KEYS}, labels, config)
        fmt = arrays.get("codes.format")
        if fmt is not None and fmt.shape == (1,) and int(fmt[0]) in (1, cls.CODES_FORMAT):
            tree._codes = tree._stored_codes(arrays, int(fmt[0]))
        return tree

    def _stored_codes(self, arrays: dict[str, np.ndarray], fmt: int) -> LeafCodes:
        n, ns = len(self.table), self.dim - 1
        want = {"codes": ((n, ns), np.int8), "scale": ((n,), np.float32), "slack": ((n,), np.float32),
                "leaf_mu": ((self.num_nodes, ns), np.float32)}
        if fmt >= 2:
            want["x0"] = ((n,), np.float32)
        got = {}
        for k, (shape, dtype) in want.items():
            a = arrays.get(f"codes.{k}")
            if a is None or a.shape != shape or a.dtype != dtype:
                have = "missing" if a is None else f"{a.dtype}{list(a.shape)}"
                raise ValueError(f"tree file's leaf codes do not match its tree: codes.{k} is {have}, expected "
                                 f"{np.dtype(dtype)}{list(shape)}")
            got[k] = np.ascontiguousarray(a)
        x0 = got["x0"] if fmt >= 2 else np.ascontiguousarray(self.table.z[:, 0])  # format 1 had no x0
        return LeafCodes(got["codes"], got["scale"], got["slack"], x0, got["leaf_mu"])

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(cls, dim: int, config: ConeTreeConfig | None = None) -> ConeTree:
        return cls.build(EntryTable.empty(dim), config)

    @classmethod
    def build(cls, table: EntryTable | np.ndarray, config: ConeTreeConfig | None = None) -> ConeTree:
        """Build a tree over ``table`` (or a bare ``z`` matrix) from scratch: consolidation of every entry
        into an empty tree (one leaf split top-down by Eq. 5 and the capacity bound, then compacted)."""
        config = config or ConeTreeConfig()
        if isinstance(table, np.ndarray):
            table = EntryTable.from_arrays(table)
        zbytes = len(table) * table.dim * 4  # a work buffer and the laid-out copy; a mapped z adds its own pages
        require_memory((2 if is_mapped(table.z) else 1) * zbytes, f"building a tree over {len(table)} entries in memory",
                       "build it out of core instead: ConeTree.build_partitioned (echo-vla memory build --partitioned)")
        return cls(*build_layout(table, config), config)._with_codes()

    @classmethod
    def build_partitioned(cls, table: EntryTable | np.ndarray, config: ConeTreeConfig | None = None, *,
                          workdir: str | os.PathLike, part_rows: int = 1 << 20,
                          progress: Callable[[str], None] | None = None) -> ConeTree:
        """Build a tree over more entries than fit in memory twice (``table.z`` may be an ``np.memmap``):
        the top of the tree is fitted on a sample, the rows are routed to partitions of about ``part_rows``
        and each partition is split in memory (:func:`~echo_vla.memory.builder.build_layout_partitioned`).
        The tree's ``z`` is a memory map of ``workdir/z.npy``: keep that file while the tree is in use (a
        :class:`~echo_vla.memory.store.MemoryBank` made with ``from_tree`` holds its own copy)."""
        config = config or ConeTreeConfig()
        if isinstance(table, np.ndarray):
            table = EntryTable.from_arrays(table)
        layout = build_layout_partitioned(table, config, workdir, part_rows=part_rows, progress=progress)
        return cls(*layout, config)._with_codes()

    def consolidated(self, new: EntryTable, config: ConeTreeConfig | None = None) -> ConeTree:
        """A new tree holding this tree's entries plus ``new`` (this one is left unchanged).

        Each new entry descends top-down (Eq. 4); touched leaves are de-duplicated and split when their
        violation ratio exceeds ``tau_split`` (Eq. 5); redundant siblings merge; centroids and labels are
        refreshed (:func:`~echo_vla.memory.builder.consolidate_layout`).
        """
        config = config or self.config
        if len(new) == 0 and config == self.config:
            return self
        if len(self) == 0:
            return ConeTree.build(new, config)
        require_memory(2 * (len(self) + len(new)) * self.dim * 4,
                       f"consolidating {len(new)} entries into a tree of {len(self)} in memory",
                       "consolidate out of core instead: MemoryBank.consolidate(workdir=...) or echo-vla memory "
                       "consolidate BANK --workdir DIR (ConeTree.consolidated_partitioned); nothing was changed")
        return ConeTree(*consolidate_layout(self, new, config), config)._with_codes()

    def consolidated_partitioned(self, new: EntryTable, config: ConeTreeConfig | None = None, *,
                                 workdir: str | os.PathLike, part_rows: int = 1 << 20,
                                 progress: Callable[[str], None] | None = None) -> ConeTree:
        """This tree's entries plus ``new`` for a tree too big to consolidate in memory: the entries are
        copied to ``workdir/input.npy`` (stored ones first) and rebuilt by :meth:`build_partitioned` --
        a new structure, not Eq. 4 insertions into this one. Stored entries keep their ids (near-duplicate
        merging drops only new rows, into the stored one they duplicate). The returned tree's ``z`` is a memory
        map of ``workdir/build/z.npy``; the input copy is deleted."""
        config = config or self.config
        if new.dim != self.dim:  # before anything is written
            raise ValueError(f"new entries have dim {new.dim}, the tree {self.dim}")
        work = Path(workdir)
        work.mkdir(parents=True, exist_ok=True)
        inp = work / "input.npy"
        if inp.exists():
            raise ValueError(f"{inp} exists: give a partitioned consolidation an empty working directory")
        total = len(self) + len(new)
        z_in = np.lib.format.open_memmap(inp, mode="w+", dtype=np.float32, shape=(total, self.dim))
        table = EntryTable.concat([self.table, new], z_out=z_in)
        try:
            layout = build_layout_partitioned(table, config, work / "build", part_rows=part_rows,
                                              protected=np.arange(total) < len(self), progress=progress)
        finally:
            del table, z_in
            inp.unlink()
        return ConeTree(*layout, config)._with_codes()

    def _with_codes(self) -> ConeTree:
        """Make the leaf codes now where the numba search will use them, so that the first search after a
        build or consolidation does not pay for them (a tree read from disk makes them on first use)."""
        if _HAVE_NUMBA:
            self.search_codes()
        return self
