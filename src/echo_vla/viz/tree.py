"""A plain-data snapshot of a memory tree: what every figure and the explorer read.

The figures never touch the memory package's internals. They read a :class:`TreeSnapshot`: a list of
nodes (id, parent, label, optional Lorentzian centroid, the entries a node holds directly) and the
entries' columns (id, instruction, sub-goal, source, merge count, Lorentz vector). Depths, children lists
and subtree memory counts are derived from the parent links here, so a snapshot is consistent by
construction. :func:`snapshot_from_tree` (in :mod:`echo_vla.viz.adapter`) is the one place that knows how
``echo_vla.memory`` lays out its tree.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["NodeView", "EntryColumns", "TreeSnapshot", "SNAPSHOT_FORMAT"]

SNAPSHOT_FORMAT = "echo-vla/tree-snapshot/v1"


@dataclass
class NodeView:
    """One tree node. ``entries`` are row indices into :attr:`TreeSnapshot.entries` held by this node itself
    (leaves); ``size`` is the number of memories in its whole subtree and ``weight`` the sum of their merge
    counts (a merged near-duplicate counts ``count`` times)."""

    id: str
    parent: str | None
    label: str = ""
    centroid: np.ndarray | None = None
    entries: list[int] = field(default_factory=list)
    depth: int = 0
    children: list[str] = field(default_factory=list)
    size: int = 0
    weight: int = 0

    @property
    def is_leaf(self) -> bool:
        return not self.children


@dataclass
class EntryColumns:
    """The memories, column by column (row ``i`` of every column is entry ``i``)."""

    ids: list[str]
    instruction: list[str]
    subgoal: list[str]
    source: list[str]
    count: np.ndarray
    z: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.ids)
        self.count = np.asarray(self.count, dtype=np.int64).reshape(-1)
        for name in ("instruction", "subgoal", "source"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"entry column {name!r} has {len(getattr(self, name))} rows, expected {n}")
        if self.count.shape[0] != n:
            raise ValueError(f"entry column 'count' has {self.count.shape[0]} rows, expected {n}")
        if n and int(self.count.min()) < 1:
            raise ValueError("entry counts must be >= 1")
        if self.z is not None:
            self.z = np.asarray(self.z, dtype=np.float32)
            if self.z.ndim != 2 or self.z.shape[0] != n or self.z.shape[1] < 3:
                raise ValueError(f"entry z must be [N={n}, n+1>=3], got shape {self.z.shape}")

    def __len__(self) -> int:
        return len(self.ids)


class TreeSnapshot:
    """A rooted tree of :class:`NodeView` over :class:`EntryColumns`; validated on construction.

    ``c`` is the curvature of the Lorentz model the vectors live in. Raises ``ValueError`` for a missing or
    repeated root, unknown parents, cycles, unknown entry rows or an entry held by two nodes.
    """

    def __init__(self, nodes: Sequence[NodeView], entries: EntryColumns, *, c: float = 1.0) -> None:
        if not nodes:
            raise ValueError("a tree snapshot needs at least one node")
        self.c = float(c)
        self.entries = entries
        self.nodes: dict[str, NodeView] = {}
        for node in nodes:
            if node.id in self.nodes:
                raise ValueError(f"node id {node.id!r} appears twice")
            self.nodes[node.id] = node
        roots = [n.id for n in nodes if n.parent is None]
        if len(roots) != 1:
            raise ValueError(f"a tree snapshot needs exactly one root (a node with parent None), found {len(roots)}")
        self.root = roots[0]
        for node in nodes:
            node.children = []
        for node in nodes:  # children keep the order in which nodes were given
            if node.parent is not None:
                if node.parent not in self.nodes:
                    raise ValueError(f"node {node.id!r} names an unknown parent {node.parent!r}")
                self.nodes[node.parent].children.append(node.id)
        owner: dict[int, str] = {}
        n_entries = len(entries)
        for node in nodes:
            for row in node.entries:
                if not 0 <= int(row) < n_entries:
                    raise ValueError(f"node {node.id!r} holds entry row {row}, but there are {n_entries} entries")
                if int(row) in owner:
                    raise ValueError(f"entry row {row} is held by both {owner[int(row)]!r} and {node.id!r}")
                owner[int(row)] = node.id
        self._owner = owner
        # Depths top-down, sizes bottom-up; an iterative walk so deep trees cannot hit the recursion limit.
        order: list[str] = []
        stack = [(self.root, 0)]
        while stack:
            nid, depth = stack.pop()
            node = self.nodes[nid]
            node.depth = depth
            order.append(nid)
            stack.extend((ch, depth + 1) for ch in reversed(node.children))
        if len(order) != len(self.nodes):
            unreachable = sorted(set(self.nodes) - set(order))[:5]
            raise ValueError(f"nodes not reachable from the root (a cycle?): {unreachable}")
        self.preorder = order
        counts = entries.count
        for nid in reversed(order):
            node = self.nodes[nid]
            node.size = len(node.entries) + sum(self.nodes[ch].size for ch in node.children)
            own_w = int(counts[node.entries].sum()) if node.entries else 0
            node.weight = own_w + sum(self.nodes[ch].weight for ch in node.children)

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def n_memories(self) -> int:
        """Memories held anywhere in the tree (rows not held by any node are not counted)."""
        return self.nodes[self.root].size

    @property
    def max_depth(self) -> int:
        return max(n.depth for n in self.nodes.values())

    def owner_of(self, row: int) -> str | None:
        """The node that holds entry row ``row`` (None for a row no node holds)."""
        return self._owner.get(int(row))

    def subtree_rows(self, node_id: str) -> list[int]:
        """Entry rows in the subtree of ``node_id``, in preorder."""
        out: list[int] = []
        stack = [node_id]
        while stack:
            node = self.nodes[stack.pop()]
            out.extend(node.entries)
            stack.extend(reversed(node.children))
        return out

    def path_to_root(self, node_id: str) -> list[str]:
        path = [node_id]
        while self.nodes[path[-1]].parent is not None:
            path.append(self.nodes[path[-1]].parent)  # type: ignore[arg-type]
        return path

    def top_subgoals(self, node_id: str, k: int = 3) -> list[tuple[str, int]]:
        """The ``k`` most frequent non-empty sub-goals of the subtree, weighted by merge count."""
        tally: Counter[str] = Counter()
        for row in self.subtree_rows(node_id):
            sg = self.entries.subgoal[row]
            if sg:
                tally[sg] += int(self.entries.count[row])
        return tally.most_common(k)

    def task_of(self, row: int) -> str:
        """The task an entry belongs to: its instruction (one per task in LIBERO and Meta-World), else its
        source, else ``"(no task)"``."""
        return self.entries.instruction[row] or self.entries.source[row] or "(no task)"

    def task_counts(self, node_id: str) -> list[tuple[str, int]]:
        """The tasks of the subtree's memories with their memory counts, largest first (ties by name)."""
        tally = Counter(self.task_of(r) for r in self.subtree_rows(node_id))
        return sorted(tally.items(), key=lambda kv: (-kv[1], kv[0]))

    def display_label(self, node_id: str) -> str:
        """The node's own label, or its most frequent sub-goal when the tree gave it none."""
        node = self.nodes[node_id]
        if node.label:
            return node.label
        top = self.top_subgoals(node_id, 1)
        return top[0][0] if top else ""

    # ------------------------------------------------------------------ JSON round trip
    def to_dict(self, *, with_vectors: bool = False) -> dict[str, Any]:
        """A JSON-able dict (``SNAPSHOT_FORMAT``); vectors only when asked (they dominate the size)."""
        e = self.entries
        entries: dict[str, Any] = {
            "ids": list(e.ids),
            "instruction": list(e.instruction),
            "subgoal": list(e.subgoal),
            "source": list(e.source),
            "count": e.count.tolist(),
        }
        if with_vectors and e.z is not None:
            entries["z"] = e.z.tolist()
        nodes = []
        for nid in self.preorder:
            n = self.nodes[nid]
            d: dict[str, Any] = {"id": n.id, "parent": n.parent, "label": n.label, "entries": list(n.entries)}
            if with_vectors and n.centroid is not None:
                d["centroid"] = np.asarray(n.centroid, dtype=np.float64).tolist()
            nodes.append(d)
        return {"format": SNAPSHOT_FORMAT, "c": self.c, "nodes": nodes, "entries": entries}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TreeSnapshot:
        if data.get("format") != SNAPSHOT_FORMAT:
            raise ValueError(f"not a tree snapshot: format is {data.get('format')!r}, expected {SNAPSHOT_FORMAT!r}")
        try:
            e = data["entries"]
            z = np.asarray(e["z"], dtype=np.float32) if "z" in e else None
            entries = EntryColumns(
                ids=[str(s) for s in e["ids"]],
                instruction=[str(s) for s in e["instruction"]],
                subgoal=[str(s) for s in e["subgoal"]],
                source=[str(s) for s in e["source"]],
                count=np.asarray(e["count"], dtype=np.int64),
                z=z,
            )
            nodes = [
                NodeView(
                    id=str(n["id"]),
                    parent=None if n.get("parent") is None else str(n["parent"]),
                    label=str(n.get("label", "")),
                    centroid=None if n.get("centroid") is None else np.asarray(n["centroid"], dtype=np.float64),
                    entries=[int(r) for r in n.get("entries", [])],
                )
                for n in data["nodes"]
            ]
        except KeyError as exc:
            raise ValueError(f"tree snapshot is missing the field {exc.args[0]!r}") from None
        return cls(nodes, entries, c=float(data.get("c", 1.0)))

    def save_json(self, path: str | Path, *, with_vectors: bool = True) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(with_vectors=with_vectors)))
        return path

    @classmethod
    def load_json(cls, path: str | Path) -> TreeSnapshot:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON: {exc}") from None
        return cls.from_dict(data)
