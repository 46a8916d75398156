r"""A cone tree that grows one entry at a time while searches run (Eq. 4 online, App. B.3 without a rebuild).

:class:`LiveConeTree` holds the same tree as :class:`~echo_vla.memory.tree.ConeTree` in a layout made for
growth, and :class:`~echo_vla.memory.retrieval.ConeTreeRetriever` searches it with the same kernel:

* every internal node owns a block of ``W = max_children`` contiguous node slots for its children (unused
  slots are never reached), so a new branch (Eq. 4) is one more child in its parent's block;
* every leaf owns a region ``[entry_start, entry_start + entry_cap)`` of one slot buffer ``zbuf`` and fills
  it from the front; a full leaf moves to a region twice as large at the end of the buffer;
* ``slot_row`` maps a slot to the entry's row (rows are numbered in insertion order and never move).

Readers never block and never see a half-made change (read-copy-update). A search reads the current
:class:`LiveView` once. The one writer (``insert``, under a lock that readers never take) appends an entry by
writing its slot and then raising the leaf's ``entry_count`` by one (a single store, which a reader sees either
before or after); it opens branches, splits leaves and grows buffers on a *copy* of the small integer arrays
and publishes the copy by replacing one reference. Node centroids are updated in place, row by row, which
can shift a concurrent search's ranking by one insert's worth of drift and never its validity.

:meth:`LiveConeTree.to_tree` freezes the live tree into an ordinary ``ConeTree`` (exact centroids, labels,
compaction) for persistence; :meth:`LiveConeTree.from_tree` starts one from a built tree.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from .builder import BuildNode, ConeTreeConfig, TreeBuilder, violation_ratio
from .entry import EntryList, EntryTable, MemoryEntry, SearchResult
from .lorentz_np import (
    centroid_from_sum,
    dist_rows,
    half_aperture_np,
    nearer_second,
    two_means_np,
    x0_band,
    x0_deviation,
)
from .resources import require_memory
from .tree import ConeTree

__all__ = ["LiveConeTree", "LiveView", "eq4_choose_child", "cos_exterior_angle"]


_KERNELS: list = []


class _Kernels(NamedTuple):
    descend: Any
    add_to_path: Any
    place_and_write_many: Any
    lift_row: Any
    lift_rows: Any
    lift_place_and_write: Any
    violation_ratio_rows: Any
    split_mask: Any
    split_write: Any


def _live_kernels() -> _Kernels | None:
    """The insertion kernels of :mod:`._live_nb`, or None without numba (or when they cannot build)."""
    if not _KERNELS:
        try:
            from . import _live_nb as nb

            _KERNELS.append(_Kernels(nb.descend, nb.add_to_path, nb.place_and_write_many, nb.lift_row, nb.lift_rows,
                                     nb.lift_place_and_write, nb.violation_ratio_rows, nb.split_mask,
                                     nb.split_write))
        except ImportError:
            _KERNELS.append(None)
    return _KERNELS[0]


# ---------------------------------------------------------------------------------------------- pure math
def cos_exterior_angle(ip: np.ndarray, c_apex0: np.ndarray, apex_snorm: np.ndarray, x0: float,
                       c: float = 1.0) -> np.ndarray:
    r"""``cos phi(mu, x)`` from ``ip = <mu, x>_L`` (App. B.2, MERU's exterior angle), in float64.

    ``cos phi = (x_0 + c <mu, x>_L mu_0) / (||mu_s|| sqrt((c <mu, x>_L)^2 - 1))``; ``c_apex0 = c mu_0``.
    ``phi <= omega`` (the cone at ``mu`` contains ``x``) iff ``cos phi >= cos omega``. The square root's
    argument is clamped at 1e-12 (``x`` at the apex) and ``||mu_s||`` at 1e-12 (apex at the origin).
    """
    cip = c * np.asarray(ip, dtype=np.float64)
    den = np.maximum(np.asarray(apex_snorm, np.float64), 1e-12) * np.sqrt(np.maximum(cip * cip - 1.0, 1e-12))
    return (x0 + cip * np.asarray(c_apex0, np.float64)) / den


def eq4_choose_child(ip: np.ndarray, cos_phi: np.ndarray, cos_omega: np.ndarray, can_branch: bool) -> int:
    r"""Eq. 4 at one node: the child an entry descends into, or ``-1`` to open a new branch.

    Children whose cone contains the entry (``phi(z_mu, z) <= omega(z_mu)``) come first and among them the
    smallest ``phi`` wins; when no cone contains it, Eq. 4 opens a new branch (``can_branch``: the fan-out
    bound allows one and the caller applies the rule). Otherwise it follows the child with the nearest
    centroid (largest ``<z_mu, z>_L``), the order in which ``ConeTreeRetriever`` (``rank="cone"`` or
    ``"distance"``) will look for it later.
    """
    inside = cos_phi >= cos_omega
    if inside.any():
        return int(np.argmax(np.where(inside, cos_phi, -np.inf)))
    if can_branch:
        return -1
    return int(np.argmax(ip))


# ---------------------------------------------------------------------------------------------- table
class _LiveIds:
    __slots__ = ("_table",)

    def __init__(self, table: _LiveTable) -> None:
        self._table = table

    def __getitem__(self, i: int) -> str:
        return self._table.id_of(int(i))

    def __len__(self) -> int:
        return len(self._table)


class _LiveTable:
    """The entries of a live tree by row (insertion order): the base tree's table, then chunks of inserted
    entries (an ``EntryTable`` per bulk insert, a ``MemoryEntry`` per single insert). ``hits`` and ``count``
    are growable arrays over all rows; ``entry(i)`` and ``ids[i]`` serve :class:`EntryList`."""

    def __init__(self, base: EntryTable) -> None:
        self.dim = base.dim
        self.chunks: list[EntryTable | MemoryEntry] = [base]
        self.starts: list[int] = [0]
        self.n = len(base)
        cap = max(16, self.n + self.n // 4)
        self._hits = np.zeros(cap, np.int64)
        self._hits[: self.n] = base.hits
        self._count = np.zeros(cap, np.int64)
        self._count[: self.n] = base.count
        self.ids = _LiveIds(self)

    def __len__(self) -> int:
        return self.n

    @property
    def hits(self) -> np.ndarray:
        return self._hits[: self.n]

    @property
    def count(self) -> np.ndarray:
        return self._count[: self.n]

    def _grow(self, need: int) -> None:
        if need <= self._hits.size:
            return
        cap = max(need, self._hits.size + self._hits.size // 2)
        for name in ("_hits", "_count"):
            old = getattr(self, name)
            new = np.zeros(cap, np.int64)
            new[: old.size] = old
            setattr(self, name, new)

    def append(self, chunk: EntryTable | MemoryEntry) -> int:
        """Append a chunk; returns its first row."""
        size = len(chunk) if isinstance(chunk, EntryTable) else 1
        first = self.n
        self._grow(first + size)
        if isinstance(chunk, EntryTable):
            self._hits[first: first + size] = chunk.hits
            self._count[first: first + size] = chunk.count
        else:
            self._hits[first] = chunk.hits
            self._count[first] = chunk.count
        self.chunks.append(chunk)
        self.starts.append(first)
        self.n = first + size
        return first

    def _locate(self, i: int) -> tuple[EntryTable | MemoryEntry, int]:
        if not 0 <= i < self.n:
            raise IndexError(f"row {i} out of range")
        k = bisect.bisect_right(self.starts, i) - 1
        return self.chunks[k], i - self.starts[k]

    def id_of(self, i: int) -> str:
        chunk, j = self._locate(i)
        return chunk.ids[j] if isinstance(chunk, EntryTable) else chunk.id

    def entry(self, i: int) -> MemoryEntry:
        chunk, j = self._locate(i)
        if isinstance(chunk, EntryTable):
            e = chunk.entry(j)
        else:
            e = MemoryEntry(z=chunk.z.clone(), instruction=chunk.instruction, subgoal=chunk.subgoal,
                            actions=chunk.actions.clone(), episode_id=chunk.episode_id, step=chunk.step,
                            source=chunk.source, id=chunk.id, created=chunk.created)
        e.hits, e.count = int(self._hits[i]), int(self._count[i])
        return e

    def frozen(self, z_of_rows: np.ndarray) -> EntryTable:
        """One ``EntryTable`` over all rows (``z`` taken from ``z_of_rows``, hits and counts current)."""
        parts: list[EntryTable] = []
        singles: list[MemoryEntry] = []
        for ch in self.chunks:
            if isinstance(ch, EntryTable):
                if singles:
                    parts.append(EntryTable.from_entries(singles, dim=self.dim))
                    singles = []
                parts.append(ch)
            else:
                singles.append(ch)
        if singles:
            parts.append(EntryTable.from_entries(singles, dim=self.dim))
        t = EntryTable.concat(parts) if len(parts) > 1 else parts[0].take(np.arange(len(parts[0])))
        t.z = np.ascontiguousarray(z_of_rows, dtype=np.float32)
        t.hits = self.hits.copy()
        t.count = self.count.copy()
        return t


# ---------------------------------------------------------------------------------------------- state
_INT_KEYS = ("parent", "depth", "child_start", "child_count", "entry_start", "entry_count", "entry_cap")


class LiveView:
    """One published state of a :class:`LiveConeTree`: what a search reads (the read view
    :class:`~echo_vla.memory.beam.TreeView` of a :class:`ConeTree`, ``max_fanout`` the slot block ``W``). Only ``entry_count`` (grows by one per append, after the
    slot is written), ``n_entries`` and the per-node float rows change in place after publication."""

    def __init__(self) -> None:
        self.c = 1.0
        self.K = 0.1
        self.W = 4
        self.num_nodes = 0
        self.slot_end = 0
        self.n_entries = 0
        self.max_depth = 1
        # float rows per node slot (shared between views; written in place)
        self.centroid = np.zeros((0, 0), np.float32)
        self.sums = np.zeros((0, 0), np.float64)
        self.snorm = np.zeros(0)
        self.c_c0 = np.zeros(0)
        self.cos_omega = np.zeros(0)
        self.omega = np.zeros(0)
        # integer structure (copied on every structural change)
        self.is_leaf = np.zeros(0, bool)
        for k in _INT_KEYS:
            setattr(self, k, np.zeros(0, np.int64))
        # slots
        self.zbuf = np.zeros((0, 0), np.float32)
        self.slot_row = np.zeros(0, np.int64)
        self.table: Any = None  # set to a tiny namespace exposing .z = zbuf for the kernel
        self.owner: Any = None  # the LiveConeTree that published this view

    def __len__(self) -> int:
        return self.n_entries

    @property
    def dim(self) -> int:
        return self.centroid.shape[1]

    @property
    def max_fanout(self) -> int:
        return self.W

    def copy_struct(self) -> LiveView:
        """A new view sharing the float and slot buffers, with its own integer structure."""
        v = LiveView.__new__(LiveView)
        v.__dict__.update(self.__dict__)
        v.is_leaf = self.is_leaf.copy()
        for k in _INT_KEYS:
            setattr(v, k, getattr(self, k).copy())
        return v

    def leaves(self) -> list[int]:
        """Reachable leaves (depth-first)."""
        out, stack = [], [0]
        while stack:
            n = stack.pop()
            if self.is_leaf[n]:
                out.append(n)
            else:
                a = int(self.child_start[n])
                stack.extend(range(a + int(self.child_count[n]) - 1, a - 1, -1))
        return out

    def live_slots(self) -> np.ndarray:
        """Slots that hold the current entries (each row once), in depth-first leaf order."""
        parts = [np.arange(self.entry_start[i], self.entry_start[i] + self.entry_count[i]) for i in self.leaves()]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


class _ZView:
    __slots__ = ("z",)

    def __init__(self, z: np.ndarray) -> None:
        self.z = z


# ---------------------------------------------------------------------------------------------- live tree
class LiveConeTree:
    """A cone tree that accepts single entries online (Eq. 4) while ``ConeTreeRetriever`` searches it.

    ``insert(entry)`` descends from the root by :func:`eq4_choose_child`: into the contained child with the
    smallest ``phi`` where a child's cone contains the entry, else into the child with the nearest centroid.
    With ``new_branches=True`` it also applies Eq. 4's new-branch rule: where no child's cone contains the
    entry and the fan-out allows, a new one-entry leaf. That is off by default because it costs recall: at
    radius 2.5-3 no cone ever contains an entry, so the rule opens a singleton leaf at every node with a free
    slot, and a distance-ranked beam then prefers those tight leaves to the real clusters (growing 1e5 trees
    by their last 10%, beam-1 recall fell by 0.07-0.15 and, on one seed, beam-4 recall by 0.02-0.18; without
    the rule it stays within the seed-to-seed spread of fresh builds -- docs/memory.md). New branches then
    come from Eq. 5 splits. A near-duplicate (within ``dedup_dist`` of the nearest entry of its leaf) is
    merged into that entry (its ``count`` grows); otherwise the entry is appended to its leaf, the centroids
    on its path are refreshed, and the leaf is split by Lorentzian 2-means (App. B.1) when it exceeds
    ``leaf_capacity`` or, from ``min_split_size`` entries on, when its violation ratio exceeds ``tau_split``
    (Eq. 5; checked every ``split_check_every`` appends). A split half takes a free slot of the leaf's parent
    when there is one (the compaction rule that keeps fan-out instead of depth), else the leaf becomes a node
    with two leaves.
    """

    def __init__(self, dim: int, config: ConeTreeConfig | None = None, *, c: float | None = None,
                 split_check_every: int = 32, backend: str = "auto", new_branches: bool = False) -> None:
        if backend not in ("auto", "numpy", "numba"):
            raise ValueError(f"backend must be auto, numpy or numba, got {backend!r}")
        if backend == "numba" and _live_kernels() is None:
            raise ValueError("backend='numba' needs numba (pip install echo-vla[fast])")
        self.backend = "numba" if backend != "numpy" and _live_kernels() is not None else "numpy"
        # Eq. 5 splits in kernels on the numba backend (None: the numpy path, which benchmarks/insert_rate.py
        # also times on the numba backend for a paired A/B)
        self._split_kernels = _live_kernels() if self.backend == "numba" else None
        self._path_buf = np.zeros(64, np.int64)
        self._lift_buf = (np.zeros(dim, np.float64), np.zeros(dim, np.float32))  # the writer's, under _write
        self.new_branches = bool(new_branches)
        self.config = config or ConeTreeConfig()
        self.c = float(c if c is not None else self.config.c)
        self.split_check_every = max(1, int(split_check_every))
        self.table = _LiveTable(EntryTable.empty(dim))
        self._write = threading.Lock()
        self._rng = np.random.default_rng(self.config.seed)
        v = LiveView()
        v.c, v.K, v.W, v.owner = self.c, float(self.config.K), int(self.config.max_children), self
        self._alloc(v, dim, nodes=1 + v.W, slots=64)
        self._init_node(v, 0, parent=-1, depth=0, leaf=False)
        v.child_start[0] = 1
        v.num_nodes = 1 + v.W
        self._view = v
        self._since_check = np.zeros(64, np.int64)  # per node: insertions since its last Eq. 5 check
        # bound on |x_0 / x_0' - 1| over the stored rows (x_0' lifted from the space part, as dist_rows does):
        # the near-duplicate band (lorentz_np.x0_band); inserted rows are float32 casts of on-hyperboloid float64
        # vectors (<= 2^-23), from_tree measures the rows it copies
        self._x0_slack = 1e-6

    # ------------------------------------------------------------------ construction from a built tree
    @classmethod
    def from_tree(cls, tree: ConeTree, *, slack: float = 0.5, reserve: int = 0, split_check_every: int = 32,
                  backend: str = "auto", new_branches: bool = False) -> LiveConeTree:
        """A live copy of ``tree`` (which is left unchanged): each internal node gets ``W`` child slots,
        each leaf region room for ``slack`` times its entries more (at least 16), and the slot buffer room for
        ``reserve`` more entries beyond that (so that growing by them moves no buffer)."""
        self = cls(tree.dim, tree.config, c=tree.c, split_check_every=split_check_every, backend=backend,
                   new_branches=new_branches)
        self.table = _LiveTable(tree.table)
        W = max(int(tree.config.max_children), int(tree.max_fanout), 2)
        n = len(tree)
        # node layout: BFS over the built tree, every internal node's children in a W-slot block
        old_of: list[int] = [0]
        is_leaf_old = tree.is_leaf.copy()
        if tree.num_nodes == 1:  # a one-node tree: the root is a leaf; put its entries under a real leaf
            is_leaf_old[0] = False
        starts: list[int] = []
        parent: list[int] = [-1]
        depth: list[int] = [0]
        leaf_new: list[bool] = [False]
        i = 0
        nxt = 1
        while i < len(old_of):
            o = old_of[i]
            if is_leaf_old[o]:
                starts.append(0)
            else:
                starts.append(nxt)
                kids = list(tree.children(o)) if tree.num_nodes > 1 else []
                for s in range(W):
                    old_of.append(kids[s] if s < len(kids) else -1)
                    parent.append(i)
                    depth.append(depth[i] + 1)
                    leaf_new.append(s < len(kids) and bool(is_leaf_old[kids[s]]))
                nxt += W
            i += 1
            while i < len(old_of) and old_of[i] == -1:  # unused slots: skip, keep their place
                starts.append(0)
                i += 1
        m = len(old_of)
        slots = 0
        caps = {}
        for j, o in enumerate(old_of):
            if o >= 0 and leaf_new[j]:
                cnt = int(tree.entry_count[o])
                caps[j] = max(cnt + 16, int(math.ceil(cnt * (1.0 + slack))))
                slots += caps[j]
        if tree.num_nodes == 1 and n:  # the root's entries under one new leaf
            caps[1] = max(n + 16, int(math.ceil(n * (1.0 + slack))))
            slots += caps[1]
            leaf_new[1] = True
            old_of[1] = -2
        v = LiveView()
        v.c, v.K, v.W, v.owner = self.c, float(tree.config.K), W, self
        nodes = m + 8 * W + 2 * W * (int(reserve) // max(1, tree.config.min_split_size))
        require_memory((slots + 1024 + 3 * int(reserve)) * tree.dim * 4 + nodes * tree.dim * 12,
                       f"a live tree over {n} entries", "a live tree holds every entry in memory; a bank this size "
                       "grows by consolidation (MemoryBank.consolidate(workdir=...))")
        self._alloc(v, tree.dim, nodes=nodes, slots=slots + 1024 + 3 * int(reserve))
        pos = 0
        for j, o in enumerate(old_of):
            if j > 0 and o == -1:
                continue
            v.parent[j], v.depth[j], v.is_leaf[j] = parent[j], depth[j], leaf_new[j]
            if not leaf_new[j]:
                v.child_start[j] = starts[j]
                if o >= 0:
                    v.child_count[j] = int(tree.child_count[o]) if tree.num_nodes > 1 else 0
                if j == 0 and tree.num_nodes == 1:
                    v.child_count[0] = 1 if n else 0
            else:
                a, cnt = (0, n) if o == -2 else (int(tree.entry_start[o]), int(tree.entry_count[o]))
                v.entry_start[j], v.entry_count[j], v.entry_cap[j] = pos, cnt, caps[j]
                v.zbuf[pos: pos + cnt] = tree.table.z[a: a + cnt]
                v.slot_row[pos: pos + cnt] = np.arange(a, a + cnt)
                w = tree.table.count[a: a + cnt].astype(np.float32)
                v.sums[j] = (w @ tree.table.z[a: a + cnt]).astype(np.float64) if cnt else 0.0
                pos += caps[j]
        for j in range(m - 1, 0, -1):  # children follow parents
            if old_of[j] != -1 and v.parent[j] >= 0:
                v.sums[v.parent[j]] += v.sums[j]
        v.num_nodes, v.slot_end, v.n_entries = m, pos, n
        v.max_depth = max(1, max(depth))
        self._x0_slack = max(self._x0_slack, 2.0 * x0_deviation(tree.table.z, self.c))
        used = np.array([j for j, o in enumerate(old_of) if j == 0 or o != -1], np.int64)
        self._refresh(v, used)
        self._view = v
        return self

    # ------------------------------------------------------------------ buffers
    @staticmethod
    def _alloc(v: LiveView, dim: int, *, nodes: int, slots: int) -> None:
        v.centroid = np.zeros((nodes, dim), np.float32)
        v.centroid[:, 0] = 1.0
        v.sums = np.zeros((nodes, dim), np.float64)
        v.snorm = np.zeros(nodes)
        v.c_c0 = np.zeros(nodes)
        v.cos_omega = np.zeros(nodes)
        v.omega = np.zeros(nodes)
        v.is_leaf = np.zeros(nodes, bool)
        for k in _INT_KEYS:
            setattr(v, k, np.zeros(nodes, np.int64))
        v.parent[:] = -1
        v.zbuf = np.zeros((slots, dim), np.float32)
        v.slot_row = np.full(slots, -1, np.int64)
        v.table = _ZView(v.zbuf)

    @staticmethod
    def _grow_nodes(v: LiveView, need: int) -> None:
        """Reallocate the node buffers of ``v`` (a private copy) to hold ``need`` nodes."""
        cap = v.centroid.shape[0]
        if need <= cap:
            return
        new_cap = max(need, cap + cap // 2 + 8)
        for k in ("centroid", "sums", "snorm", "c_c0", "cos_omega", "omega", "is_leaf", *_INT_KEYS):
            old = getattr(v, k)
            new = np.zeros((new_cap,) + old.shape[1:], old.dtype)
            new[:cap] = old
            setattr(v, k, new)
        v.parent[cap:] = -1
        v.centroid[cap:, 0] = 1.0

    @staticmethod
    def _grow_slots(v: LiveView, need: int) -> None:
        cap = v.zbuf.shape[0]
        if need <= cap:
            return
        new_cap = max(need, cap + cap // 2 + 64)
        z = np.zeros((new_cap, v.zbuf.shape[1]), np.float32)
        z[: v.slot_end] = v.zbuf[: v.slot_end]
        sr = np.full(new_cap, -1, np.int64)
        sr[: v.slot_end] = v.slot_row[: v.slot_end]
        v.zbuf, v.slot_row = z, sr
        v.table = _ZView(z)

    def _refresh(self, v: LiveView, nodes: np.ndarray | Sequence[int]) -> None:
        """Recompute centroid, space norm, ``c mu_0``, ``omega`` and ``cos omega`` of ``nodes`` from their
        sums (``centroid_from_sum``, float64; an empty node sits at the origin)."""
        idx = np.asarray(nodes, dtype=np.int64)
        s = v.sums[idx]
        empty = s[:, 0] <= 0
        s = np.where(empty[:, None], 0.0, s)
        s[empty, 0] = 1.0
        cents = centroid_from_sum(s, self.c)
        v.centroid[idx] = cents.astype(np.float32)
        c32 = v.centroid[idx].astype(np.float64)
        sn = np.maximum(np.linalg.norm(c32[:, 1:], axis=1), 1e-12)  # the search divides by it
        v.snorm[idx] = sn
        v.c_c0[idx] = self.c * c32[:, 0]
        om = half_aperture_np(sn, v.K, self.c)
        v.omega[idx] = om
        v.cos_omega[idx] = np.cos(om)

    @staticmethod
    def _init_node(v: LiveView, i: int, *, parent: int, depth: int, leaf: bool) -> None:
        v.parent[i], v.depth[i], v.is_leaf[i] = parent, depth, leaf
        v.child_start[i] = v.child_count[i] = 0
        v.entry_start[i] = v.entry_count[i] = v.entry_cap[i] = 0
        v.sums[i] = 0.0
        v.centroid[i] = 0.0
        v.centroid[i, 0] = 1.0 / math.sqrt(v.c)

    # ------------------------------------------------------------------ read API
    def live_view(self) -> LiveView:
        """The current published state (read it once per search)."""
        return self._view

    def __len__(self) -> int:
        return self._view.n_entries

    @property
    def dim(self) -> int:
        return self.table.dim

    def z_of_rows(self) -> np.ndarray:
        """``z`` of every row ``[N, n+1]`` (insertion order)."""
        v = self._view
        slots = v.live_slots()
        out = np.zeros((self.table.n, self.dim), np.float32)
        out[v.slot_row[slots]] = v.zbuf[slots]
        return out

    def stats(self) -> dict[str, Any]:
        v = self._view
        leaves = v.leaves()
        sizes = v.entry_count[leaves] if leaves else np.zeros(0, np.int64)
        return {"entries": len(self), "leaves": len(leaves), "depth": int(v.depth[leaves].max()) if leaves else 0,
                "leaf_size_mean": float(sizes.mean()) if sizes.size else 0.0,
                "leaf_size_max": int(sizes.max()) if sizes.size else 0, "slots": int(v.slot_end),
                "node_slots": int(v.num_nodes)}

    def finish_search(self, v: LiveView, slots_list: list[np.ndarray], scores_list: list[np.ndarray],
                      traces: list[dict], count_hits: bool, vectors: list[np.ndarray]) -> SearchResult:
        """The batched :class:`SearchResult` from the slots a search of view ``v`` returned (rows, hits);
        ``vectors`` are the slots' rows of ``v.zbuf``, which the search already copied."""
        rows_list = [v.slot_row[s] for s in slots_list]
        if count_hits:
            for r in rows_list:
                self.table._hits[r] += 1
        return SearchResult.stack([EntryList(self.table, r) for r in rows_list],  # type: ignore[arg-type]
                                  scores_list, traces, vectors, self.dim)

    # ------------------------------------------------------------------ insertion
    def insert(self, entry: MemoryEntry) -> int:
        """Insert one entry (Eq. 4); returns its row, or the row of the stored entry it duplicates."""
        if not isinstance(entry, MemoryEntry):
            raise ValueError(f"insert expects a MemoryEntry, got {type(entry).__name__}")
        t = entry.z
        if t.requires_grad or t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
            t = t.detach().cpu()
            t = t if t.dtype == torch.float64 else t.float()
        zin = t.numpy()  # a view: no numpy call here hands the GIL to a searching thread
        if zin.shape != (self.dim,):
            raise ValueError(f"z must be a finite [{self.dim}] Lorentz vector, got shape {zin.shape}")
        if not zin.flags.c_contiguous:
            zin = np.ascontiguousarray(zin)
        with self._write:
            row, pre, z = self._write_fast(zin, len(self.table), float(entry.count))
            if row >= 0:  # written by the kernel: the table gets the entry before the slot is published
                first = self.table.append(entry)
                assert first == row, "live table row out of step with the slot written"
                self._publish(self._leaf)
                return row
            return self._insert_entry_slow(entry, z, pre)

    def _insert_entry_slow(self, entry: MemoryEntry, z: np.ndarray, pre: tuple | None) -> int:
        """The rest of :meth:`insert` (under the write lock) for an entry the kernel did not write: Python
        places the lifted ``z`` (a new branch, a near-duplicate, a full region) from the kernel's descent
        ``pre``; a near-duplicate is merged into the stored entry, whose row is returned."""
        dup = self._place(z, None, pre)
        if dup >= 0:
            self._merge_duplicate(dup, int(entry.count))
            return dup
        row = self.table.append(entry)
        self._commit(z, row, float(entry.count))
        return row

    def insert_arrays(self, z: np.ndarray, *, ids: Sequence[str] | None = None, **columns: Any) -> np.ndarray:
        """Insert rows of ``z [B, n+1]`` one at a time (each by Eq. 4, exactly as :meth:`insert`); extra
        columns as for ``EntryTable.from_arrays``. Returns each input's row (a duplicate's: the stored one).
        A row that is not a finite vector refuses the whole batch before any row is inserted."""
        z = np.ascontiguousarray(z, dtype=np.float32)
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"z must be [B, {self.dim}], got shape {z.shape}")
        self._check_finite(z)
        return self._insert_table(EntryTable.from_arrays(z, ids=ids, **columns))

    def insert_many(self, entries: Sequence[MemoryEntry]) -> np.ndarray:
        """Insert ``entries`` one after another, each by Eq. 4 and published on its own (:meth:`insert_arrays`
        on their vectors and fields; on the numba backend stretches of them go through one GIL-free kernel
        call, so a writer beside busy readers takes the GIL once per stretch, not once per entry). Returns each
        entry's row (a duplicate's: the stored one). A batch holding anything but a ``MemoryEntry`` of the
        tree's dimension with a finite ``z`` is refused whole, before any entry is inserted."""
        entries = list(entries)
        for e in entries:
            if not isinstance(e, MemoryEntry):
                raise ValueError(f"insert_many expects MemoryEntry objects, got {type(e).__name__}")
        chunk = EntryTable.from_entries(entries, dim=self.dim)  # refuses a z of another dimension by its id
        self._check_finite(chunk.z)
        return self._insert_table(chunk)

    def _check_finite(self, z: np.ndarray) -> None:
        """Refuse a batch in which a row is not finite (what :meth:`_check_z` refuses: ``|z_s|^2`` in float64 is
        finite iff every coordinate is), before anything is written: all or none."""
        bad = np.nonzero(~np.isfinite(z).all(axis=1))[0]
        if bad.size:
            raise ValueError(f"z must be a finite [{self.dim}] Lorentz vector (row {int(bad[0])} of the batch "
                             "is not)")

    def _insert_table(self, chunk: EntryTable) -> np.ndarray:
        """Append ``chunk`` to the table and insert its rows one after another (Eq. 4)."""
        z = chunk.z
        out = np.empty(len(z), np.int64)
        if not len(z):
            return out
        kern = _live_kernels() if self.backend == "numba" else None
        with self._write:
            first = self.table.append(chunk)
            if kern is not None:
                self._insert_run(kern, z, first, chunk, out)
            else:
                self._insert_rows(z, first, chunk, out)
        return out

    def _insert_rows(self, z: np.ndarray, first: int, chunk: EntryTable, out: np.ndarray) -> None:
        """:meth:`insert_arrays` one row at a time, as :meth:`insert` goes."""
        for i in range(len(z)):
            row, pre, zi = self._write_fast(z[i], first + i, float(chunk.count[i]))
            if row >= 0:
                self._publish(self._leaf)
                out[i] = row
                continue
            self._insert_slow(zi, first + i, chunk, i, pre, out)

    def _insert_slow(self, z: np.ndarray, row: int, chunk: EntryTable, i: int, pre: tuple | None,
                     out: np.ndarray) -> None:
        """Row ``i`` of a bulk insert that the kernel did not write: Python finishes its placement."""
        dup = self._place(z, None, pre)
        if dup >= 0:  # the chunk's row stays (unreachable); its count moves to the stored entry
            self._merge_duplicate(dup, int(chunk.count[i]))
            self.table._count[row] = 0
            out[i] = dup
        else:
            self._commit(z, row, float(chunk.count[i]))
            out[i] = row

    def _insert_run(self, kern: _Kernels, z: np.ndarray, first: int, chunk: EntryTable, out: np.ndarray) -> None:
        """:meth:`insert_arrays` on the numba backend: the rows lifted onto the hyperboloid in one call
        (:func:`._live_nb.lift_rows`, the bits ``insert`` computes), then runs of common insertions in one GIL-free
        kernel call each (:func:`._live_nb.place_and_write_many`), Python only for the rows that need it."""
        n = len(z)
        z64 = np.empty((n, self.dim), np.float64)
        zf = np.empty((n, self.dim), np.float32)
        if kern.lift_rows(z, self.c, z64, zf) >= 0:  # the callers refuse a batch with a row that is not finite
            raise AssertionError("a row that is not finite reached the insertion kernels")
        rows = np.arange(first, first + n, dtype=np.int64)
        counts = chunk.count.astype(np.float64)
        tol = self.config.dedup_dist
        cfg = self.config
        many = kern.place_and_write_many
        i = 0
        while i < n:
            v = self._view  # a split or a region move publishes a new view: re-read it for every run
            i_stop, status, published, ln, branch_at, dslot, dd, leaf = many(
                v.centroid, v.c_c0, v.snorm, v.omega, v.cos_omega, v.sums, v.child_start, v.child_count,
                v.is_leaf, v.depth, v.entry_start, v.entry_count, v.entry_cap, v.zbuf, v.slot_row, zf,
                z64, self.c, float(v.K), int(v.W) if self.new_branches else 1, int(cfg.max_depth),
                self._path_buffer(v), tol, self._x0_slack, self._dup_screen() if tol > 0 else 0.0, rows, counts, i,
                self._since(v), int(cfg.leaf_capacity), int(cfg.min_split_size), int(self.split_check_every))
            v.n_entries += int(published)
            out[i: i + int(published)] = rows[i: i + int(published)]
            if status == 0:
                i = int(i_stop)
                continue
            if status == 2:  # row i_stop is in; its leaf is due for the Eq. 5 check
                self._maybe_split(int(leaf))
            else:  # row i_stop needs Python: a new branch, a near-duplicate candidate or a full region
                self._insert_slow(z64[i_stop], int(rows[i_stop]), chunk, int(i_stop),
                                  (int(ln), int(branch_at), int(dslot), float(dd)), out)
            i = int(i_stop) + 1

    def _check_z(self, z: np.ndarray) -> np.ndarray:
        """``z`` as a new float64 vector with ``z_0`` recomputed on the hyperboloid; refuses a wrong shape or
        a coordinate that is not finite (``|z_s|^2`` is finite iff every space coordinate is). On the numba
        backend the kernels' :func:`._live_nb.lift_row` computes it, so that every insertion path lifts a
        vector to the same bits."""
        z = np.array(z, dtype=np.float64).reshape(-1)
        bad = ValueError(f"z must be a finite [{self.dim}] Lorentz vector")
        if z.shape != (self.dim,):
            raise bad
        kern = _live_kernels() if self.backend == "numba" else None
        if kern is not None:
            if not kern.lift_row(z, self.c, z, np.empty(self.dim, np.float32)):
                raise bad
            return z
        n2 = float(z[1:] @ z[1:])
        if not (math.isfinite(n2) and math.isfinite(z[0])):
            raise bad
        z[0] = math.sqrt(1.0 / self.c + n2)
        return z

    def _write_fast(self, zin: np.ndarray, row: int, count: float) -> tuple[int, tuple | None, np.ndarray | None]:
        """The common insertion of the raw vector ``zin [n+1]`` (C-contiguous float32 or float64) in one
        GIL-free kernel call (numba backend): the lift onto the hyperboloid, Eq. 4's descent, the slot's write
        and the path's centroids (:func:`._live_nb.lift_place_and_write`). Returns ``(row, None, None)`` with
        :attr:`_leaf` set when it wrote the slot (the caller publishes it), else ``(-1, descent, z)`` for
        :meth:`_place` to finish with the lifted float64 ``z`` (new branch, near-duplicate candidate, full
        region); ``(-1, None, z)`` without the kernel. Refuses a ``zin`` that is not finite."""
        kern = _live_kernels() if self.backend == "numba" else None
        if kern is None:
            return -1, None, self._check_z(zin)
        v = self._view
        tol = self.config.dedup_dist
        z, zf = self._lift_buf
        ln, branch_at, dslot, dd, leaf = kern.lift_place_and_write(
            v.centroid, v.c_c0, v.snorm, v.omega, v.cos_omega, v.sums, v.child_start, v.child_count, v.is_leaf,
            v.depth, v.entry_start, v.entry_count, v.entry_cap, v.zbuf, v.slot_row, zin, z, zf, self.c, float(v.K),
            int(v.W) if self.new_branches else 1, int(self.config.max_depth), self._path_buffer(v), tol,
            self._x0_slack, self._dup_screen() if tol > 0 else 0.0, row, count)
        if leaf >= 0:
            self._leaf = int(leaf)
            return row, None, None
        if leaf == -2:
            raise ValueError(f"z must be a finite [{self.dim}] Lorentz vector")
        return -1, (ln, branch_at, dslot, dd), z.copy()

    def _path_buffer(self, v: LiveView) -> np.ndarray:
        """The buffer the descent kernels write the path into, long enough for ``v``'s depth."""
        if self._path_buf.size < v.max_depth + 2:
            self._path_buf = np.zeros(2 * v.max_depth + 4, np.int64)
        return self._path_buf

    def _since(self, v: LiveView) -> np.ndarray:
        """The per-node counters of :meth:`_check_split`, as long as ``v``'s node buffers."""
        need = v.centroid.shape[0]
        if self._since_check.size < need:
            grown = np.zeros(max(need, 2 * self._since_check.size), np.int64)
            grown[: self._since_check.size] = self._since_check
            self._since_check = grown
        return self._since_check

    def _dup_screen(self) -> float:
        """The near-duplicate screen on the distance of the leaf's nearest candidate: wider than
        ``dedup_dist`` (``2 tol + 1e-5``) because that distance is taken to the float32 copy of the point; the
        caller confirms with :func:`.lorentz_np.dist_rows` to the point itself."""
        return 2.0 * self.config.dedup_dist + 1e-5

    def _place(self, z: np.ndarray, _unused: Any, pre: tuple | None = None) -> int:
        """Descend by Eq. 4 (opening a branch where it says so); remember the path and leaf for
        :meth:`_commit`. Returns the row of a near-duplicate in the leaf, or -1. ``pre``: the kernel's
        descent already made by :meth:`_write_fast` (the path is in ``_path_buf``)."""
        v = self._view
        c = self.c
        zf = z.copy()
        zf[0] = -zf[0]
        kern = _live_kernels() if self.backend == "numba" else None
        if kern is not None:
            if pre is not None:
                ln, branch_at, dslot, dd = pre
            else:
                ln, branch_at, dslot, dd = kern.descend(
                    v.centroid, v.c_c0, v.snorm, v.cos_omega, v.child_start, v.child_count, v.is_leaf, v.depth,
                    v.entry_start, v.entry_count, v.zbuf, zf.astype(np.float32), float(z[0]), c,
                    int(v.W) if self.new_branches else 1, int(self.config.max_depth), self._path_buffer(v),
                    float(self.config.dedup_dist), self._x0_slack)
            path = self._path_buf[:ln].tolist()
            if branch_at >= 0:
                path.append(self._open_branch(branch_at, z))
                dslot = -1
            node = path[-1]
        else:
            node, path = 0, [0]
            while not v.is_leaf[node]:
                a, cnt = int(v.child_start[node]), int(v.child_count[node])
                if cnt == 0:
                    ch = -1
                else:
                    ip = (v.centroid[a: a + cnt] @ zf.astype(np.float32)).astype(np.float64)  # as the search
                    cphi = cos_exterior_angle(ip, v.c_c0[a: a + cnt], v.snorm[a: a + cnt], z[0], c)
                    can = self.new_branches and cnt < v.W and int(v.depth[node]) + 1 <= self.config.max_depth
                    ch = eq4_choose_child(ip, cphi, v.cos_omega[a: a + cnt], can)
                if ch < 0:
                    node = self._open_branch(node, z)
                    v = self._view
                    path.append(node)
                    break
                node = a + ch
                path.append(node)
            dslot, dd = self._nearest_in_leaf(v, node, zf, float(z[0]))
        self._path, self._leaf = path, node
        tol = self.config.dedup_dist
        # near-duplicate: screen by the distance to the float32 point (_dup_screen), then confirm
        if tol > 0 and dslot >= 0 and dd < self._dup_screen():
            v = self._view
            if dist_rows(v.zbuf[dslot], z, c) < tol:
                self._dup_slot = int(dslot)
                return int(v.slot_row[dslot])
        return -1

    def _nearest_in_leaf(self, v: LiveView, leaf: int, zf: np.ndarray, z0: float) -> tuple[int, float]:
        """Of ``leaf``'s entries that can lie within ``dedup_dist`` of the point (``x_0`` in
        :func:`.lorentz_np.x0_band`), the nearest slot to the point's float32 copy ``zf`` (time-flipped; the
        distance of :func:`.lorentz_np.dist_rows`) and that distance, for the near-duplicate screen; ``(-1,
        inf)`` for none or without de-duplication (as ``_live_nb.descend``)."""
        n = int(v.entry_count[leaf])
        tol = float(self.config.dedup_dist)
        if not n or tol <= 0:
            return -1, np.inf
        s0 = int(v.entry_start[leaf])
        lo, hi = x0_band(z0, tol, self.c, self._x0_slack)
        x0 = v.zbuf[s0: s0 + n, 0].astype(np.float64)
        cand = np.nonzero((x0 >= lo) & (x0 <= hi))[0]
        if not cand.size:
            return -1, np.inf
        d = dist_rows(v.zbuf[s0 + cand], zf.astype(np.float32), self.c)
        j = int(np.argmin(d))
        return s0 + int(cand[j]), float(d[j])

    def _merge_duplicate(self, row: int, count: int) -> None:
        """The stored entry ``row`` (found by :meth:`_place`) absorbs ``count`` near-duplicates: its count
        grows and the path's sums gain ``count`` times its vector."""
        v = self._view
        self.table._count[row] += count
        self._add_to_path(v, self._path, v.zbuf[self._dup_slot].astype(np.float64), float(count))

    def _add_to_path(self, v: LiveView, path: list[int], z: np.ndarray, count: float) -> None:
        """``sums[path] += count z`` and the path's centroids refreshed (in place: see the module doc)."""
        kern = _live_kernels() if self.backend == "numba" else None
        idx = np.asarray(path, np.int64)
        if kern is not None:
            kern.add_to_path(v.sums, v.centroid, v.snorm, v.c_c0, v.omega, v.cos_omega, idx, idx.size,
                    np.ascontiguousarray(z, np.float64), float(count), self.c, float(v.K))
        else:
            v.sums[idx] += count * z
            self._refresh(v, idx)

    def _open_branch(self, node: int, z: np.ndarray) -> int:
        """Eq. 4: a new leaf under ``node``, published by copy. Until :meth:`_commit` appends ``z`` it holds
        no entry but already has ``z`` as its centroid (a search never sees an empty node at the origin)."""
        v = self._view.copy_struct()
        if v.child_count[node] == 0 and v.child_start[node] == 0:  # first child: give it a block
            self._grow_nodes(v, v.num_nodes + v.W)
            v.child_start[node] = v.num_nodes
            v.num_nodes += v.W
        leaf = int(v.child_start[node] + v.child_count[node])
        self._init_node(v, leaf, parent=node, depth=int(v.depth[node]) + 1, leaf=True)
        self._new_region(v, leaf, 16)
        v.sums[leaf] = z
        self._refresh(v, [leaf])
        v.sums[leaf] = 0.0  # the centroid row stays z; _commit adds z to the sums
        v.max_depth = max(v.max_depth, int(v.depth[leaf]))
        v.child_count[node] += 1
        self._view = v
        return leaf

    @staticmethod
    def _new_region(v: LiveView, leaf: int, cap: int) -> None:
        LiveConeTree._grow_slots(v, v.slot_end + cap)
        v.entry_start[leaf], v.entry_cap[leaf] = v.slot_end, cap
        v.slot_end += cap

    def _commit(self, z: np.ndarray, row: int, count: float) -> None:
        """Append ``row`` to the leaf found by :meth:`_place` and refresh the path's centroids."""
        leaf, path = self._leaf, self._path
        v = self._view
        n = int(v.entry_count[leaf])
        if n >= v.entry_cap[leaf]:  # move the leaf to a region twice as large (published by copy)
            v = v.copy_struct()
            old, cap = int(v.entry_start[leaf]), max(16, 2 * int(v.entry_cap[leaf]))
            self._new_region(v, leaf, cap)
            s = int(v.entry_start[leaf])
            v.zbuf[s: s + n] = v.zbuf[old: old + n]
            v.slot_row[s: s + n] = v.slot_row[old: old + n]
            self._view = v
        s = int(v.entry_start[leaf]) + n
        v.zbuf[s] = z.astype(np.float32)
        v.slot_row[s] = row
        self._add_to_path(v, path, z, count)
        self._publish(leaf)

    def _publish(self, leaf: int) -> None:
        """Publish the slot just written into ``leaf`` (one store, after the slot, the table row and the
        path's centroids), then the split check."""
        v = self._view
        n = int(v.entry_count[leaf])
        v.entry_count[leaf] = n + 1
        v.n_entries += 1
        self._check_split(leaf, n + 1)

    def _check_split(self, leaf: int, n: int) -> None:
        """Eq. 5 on ``leaf`` (now ``n`` entries) when it is over capacity or every ``split_check_every``
        insertions into it."""
        since = self._since(self._view)
        k = int(since[leaf]) + 1
        since[leaf] = k
        cfg = self.config
        if n > cfg.leaf_capacity or (n >= cfg.min_split_size and k >= self.split_check_every):
            self._since_check[leaf] = 0
            self._maybe_split(leaf)

    # ------------------------------------------------------------------ Eq. 5 splits
    def _maybe_split(self, leaf: int) -> None:
        """Eq. 5 on ``leaf``: split it in two by Lorentzian 2-means when it is over ``leaf_capacity`` or its
        violation ratio is over ``tau_split``. On the numba backend the check, the 2-means and the rows' move
        are GIL-free kernels (:func:`._live_nb.violation_ratio_rows`, :func:`._live_nb.split_mask`,
        :func:`._live_nb.split_write`) fed the same draws of the tree's generator, so that both backends split
        alike."""
        v = self._view
        cfg = self.config
        n, s = int(v.entry_count[leaf]), int(v.entry_start[leaf])
        if int(v.depth[leaf]) >= cfg.max_depth or n < 2:
            return
        if self._split_kernels is not None:
            self._maybe_split_nb(self._split_kernels, v, leaf, n, s)
            return
        block = v.zbuf[s: s + n]
        rows = v.slot_row[s: s + n]
        w = self.table._count[rows].astype(np.float64)
        if n <= cfg.leaf_capacity:
            if violation_ratio(v.centroid[leaf], block, w, K=v.K, c=self.c) <= cfg.tau_split:
                return
        fit, seed = self._split_draws(n)
        _, cents = two_means_np(block[fit], w[fit], iters=cfg.kmeans_iters, seed=seed, c=self.c)
        mask = nearer_second(block, cents)
        if mask.all() or not mask.any():
            return
        self._split(leaf, mask)

    def _split_draws(self, n: int) -> tuple[np.ndarray, int]:
        """The rows 2-means fits on (all, or ``kmeans_sample`` of them drawn without replacement) and its seed:
        the tree generator's draws for one split, in the same order on both backends."""
        fit = np.arange(n)
        if n > self.config.kmeans_sample:
            fit = np.sort(self._rng.choice(n, self.config.kmeans_sample, replace=False))
        return fit, int(self._rng.integers(1 << 31))

    def _maybe_split_nb(self, kern: _Kernels, v: LiveView, leaf: int, n: int, s: int) -> None:
        """:meth:`_maybe_split` in kernels: the violation ratio (one call, before any draw, so that a leaf whose
        cone holds leaves the generator where the numpy path leaves it), then the draws of
        :func:`.lorentz_np.two_means_np` made here (``first``, and the uniform behind its k-means++ choice) and
        the 2-means and assignment in a second call."""
        cfg = self.config
        block = v.zbuf[s: s + n]
        w = self.table._count[v.slot_row[s: s + n]].astype(np.float64)
        if n <= cfg.leaf_capacity:
            if kern.violation_ratio_rows(v.centroid[leaf], block, w, float(v.K), self.c) <= cfg.tau_split:
                return
        fit, seed = self._split_draws(n)
        g = np.random.default_rng(seed)
        first, u = int(g.integers(len(fit))), float(g.random())
        mask = np.empty(n, np.bool_)
        if kern.split_mask(block, w, fit, first, u, int(cfg.kmeans_iters), self.c, mask) == 1:
            self._split(leaf, mask, kern)

    def _split(self, leaf: int, mask: np.ndarray, kern: _Kernels | None = None) -> None:
        """Publish a copy in which ``leaf``'s entries are two leaves: ``leaf`` keeps ``~mask`` and a sibling
        takes ``mask`` when the parent has a free slot; otherwise ``leaf`` becomes a node over two leaves.
        ``kern``: move the rows and sum the halves in one GIL-free call (:func:`._live_nb.split_write`)."""
        v = self._view.copy_struct()
        n, s = int(v.entry_count[leaf]), int(v.entry_start[leaf])
        par = int(v.parent[leaf])
        if par >= 0 and v.child_count[par] < v.W:
            targets = [leaf, int(v.child_start[par] + v.child_count[par])]
            self._init_node(v, targets[1], parent=par, depth=int(v.depth[leaf]), leaf=True)
            v.child_count[par] += 1
            touched = [par]
        else:
            self._grow_nodes(v, v.num_nodes + v.W)
            a = v.num_nodes
            v.num_nodes += v.W
            targets = [a, a + 1]
            for t in targets:
                self._init_node(v, t, parent=leaf, depth=int(v.depth[leaf]) + 1, leaf=True)
            v.is_leaf[leaf] = False
            v.entry_count[leaf] = v.entry_cap[leaf] = 0
            v.child_start[leaf], v.child_count[leaf] = a, 2
            v.max_depth = max(v.max_depth, int(v.depth[leaf]) + 1)
            touched = [leaf]
        second = int(np.count_nonzero(mask))
        for t, cnt in zip(targets, (n - second, second), strict=True):
            # new regions: the leaf's rows stay where a search of the previous view reads them
            self._new_region(v, t, max(cnt + 16, cnt + cnt // 2))
            v.entry_count[t] = cnt
            self._since(v)[t] = 0
        if kern is not None:
            kern.split_write(v.zbuf, v.slot_row, self.table._count, s, n, mask,
                             v.entry_start[targets], v.sums, np.asarray(targets, np.int64))
        else:
            block = v.zbuf[s: s + n]
            rows = v.slot_row[s: s + n].copy()
            w = self.table._count[rows].astype(np.float32)
            for t, h in zip(targets, (~mask, mask), strict=True):
                st, cnt = int(v.entry_start[t]), int(v.entry_count[t])
                v.zbuf[st: st + cnt] = block[h]
                v.slot_row[st: st + cnt] = rows[h]
                v.sums[t] = (w[h] @ block[h]).astype(np.float64)
        self._refresh(v, targets + touched)
        self._view = v

    # ------------------------------------------------------------------ invariants and freezing
    def check(self, tol: float = 1e-3) -> None:
        """Validate the live invariants; raises ValueError on the first violation.

        Parent/depth links, fan-out ``<= W``, internal nodes hold no entries, leaf regions inside the slot
        buffer and disjoint, every row held by exactly one leaf, no leaf above ``leaf_capacity``, every
        node's sum the count-weighted sum of its subtree and its centroid ``centroid_from_sum`` of it.
        """
        v = self._view
        cfg = self.config
        seen = np.zeros(self.table.n, np.int64)
        regions = []
        sums = {}
        order = []
        stack = [0]
        while stack:
            i = stack.pop()
            order.append(i)
            if v.is_leaf[i]:
                a, n, cap = int(v.entry_start[i]), int(v.entry_count[i]), int(v.entry_cap[i])
                if not (0 <= a and n <= cap and a + cap <= v.slot_end):
                    raise ValueError(f"leaf {i}: region [{a}, {a + cap}) with {n} entries is invalid")
                if n > cfg.leaf_capacity:
                    raise ValueError(f"leaf {i} holds {n} > leaf_capacity entries")
                regions.append((a, a + cap))
                rows = v.slot_row[a: a + n]
                if (rows < 0).any():
                    raise ValueError(f"leaf {i} holds an unset slot")
                seen[rows] += 1
                w = self.table._count[rows].astype(np.float64)
                sums[i] = w @ v.zbuf[a: a + n].astype(np.float64)
            else:
                if v.entry_count[i] != 0:
                    raise ValueError(f"internal node {i} holds entries")
                if v.child_count[i] > v.W:
                    raise ValueError(f"node {i} has {v.child_count[i]} > W children")
                a = int(v.child_start[i])
                for j in range(a, a + int(v.child_count[i])):
                    if v.parent[j] != i or v.depth[j] != v.depth[i] + 1:
                        raise ValueError(f"node {j}: wrong parent or depth")
                    if v.depth[j] > v.max_depth:
                        raise ValueError(f"node {j} is deeper than the view's max_depth")
                    stack.append(j)
        for i in reversed(order):
            if not v.is_leaf[i]:
                a = int(v.child_start[i])
                sums[i] = sum((sums[j] for j in range(a, a + int(v.child_count[i]))), np.zeros(self.dim))
        regions.sort()
        for (_a0, b0), (a1, _) in zip(regions, regions[1:], strict=False):
            if a1 < b0:
                raise ValueError(f"leaf regions overlap at slot {a1}")
        live = self.table.count > 0
        if not np.all(seen[live] == 1) or np.any(seen[~live]):
            raise ValueError("some entries are not held by exactly one leaf")
        if int(seen.sum()) != v.n_entries:
            raise ValueError("n_entries does not match the leaves")
        for i in order:
            ref = sums[i]
            scale = max(1.0, float(np.abs(ref).max()))
            if float(np.abs(v.sums[i] - ref).max()) > tol * scale:
                raise ValueError(f"node {i}: its sum drifted from its subtree's")
            if ref[0] > 0:
                cent = centroid_from_sum(v.sums[i], self.c)
                if float(np.abs(v.centroid[i] - cent).max()) > tol * max(1.0, float(np.abs(cent).max())):
                    raise ValueError(f"node {i}: centroid does not match its sum")

    def to_tree(self, *, compact: bool = True) -> ConeTree:
        """Freeze into an ordinary :class:`ConeTree` (rows in leaf order, exact centroids, labels; with
        ``compact`` also the compaction rules of consolidation)."""
        with self._write:
            v = self._view
            table = self.table.frozen(self.z_of_rows())
            b = TreeBuilder(table, self.config)
            b.count = self.table.count.astype(np.float64).copy()

            def build(i: int, parent: BuildNode) -> None:
                if v.is_leaf[i]:
                    a, n = int(v.entry_start[i]), int(v.entry_count[i])
                    leaf = BuildNode(parent, v.slot_row[a: a + n].copy(), b.dim)
                    parent.children.append(leaf)
                    return
                node = BuildNode(parent, None, b.dim)
                parent.children.append(node)
                a = int(v.child_start[i])
                for j in range(a, a + int(v.child_count[i])):
                    build(j, node)

            a0 = int(v.child_start[0])
            for j in range(a0, a0 + int(v.child_count[0])):
                build(j, b.root)
            if compact:
                b.compact(b.root)
            return ConeTree(*b.freeze(), self.config)
