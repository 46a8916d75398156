"""The one module that reads ``echo_vla.memory``: cone tree / bank -> :class:`TreeSnapshot`, search traces ->
the ``visited`` lists of ``traces.jsonl``.

It uses the tree's public read API only: ``num_nodes``, ``node(i)`` (depth, parent, children, label,
centroid, is_leaf), ``leaf_rows(i)``, ``c`` and ``table`` (ids, instruction, subgoal, source, count, z).
Node ids in a snapshot are the tree's node indices as strings, the ids retrieval traces use.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .tree import SNAPSHOT_FORMAT, EntryColumns, NodeView, TreeSnapshot

__all__ = ["snapshot_from_tree", "load_bank", "visited_from_search_trace"]


def snapshot_from_tree(tree: Any) -> TreeSnapshot:
    """A :class:`TreeSnapshot` of an ``echo_vla.memory.ConeTree`` (or anything with its read API)."""
    table = tree.table
    entries = EntryColumns(
        ids=table.ids.to_list(),
        instruction=table.instruction.to_list(),
        subgoal=table.subgoal.to_list(),
        source=table.source.to_list(),
        count=np.asarray(table.count, dtype=np.int64),
        z=np.asarray(table.z, dtype=np.float32),
    )
    nodes = []
    for i in range(int(tree.num_nodes)):
        info = tree.node(i)
        rows = list(tree.leaf_rows(i)) if info.is_leaf else []
        nodes.append(
            NodeView(
                id=str(i),
                parent=None if info.parent < 0 else str(info.parent),
                label=info.label,
                centroid=np.asarray(info.centroid, dtype=np.float64),
                entries=rows,
            )
        )
    snap = TreeSnapshot(nodes, entries, c=float(tree.c))
    for i in range(int(tree.num_nodes)):  # the snapshot derives what the tree stores: they must agree
        info, view = tree.node(i), snap.nodes[str(i)]
        if info.depth != view.depth or info.size != view.size:
            raise ValueError(
                f"tree node {i}: depth/size {info.depth}/{info.size} disagree with its layout "
                f"({view.depth}/{view.size}); the tree is inconsistent"
            )
    return snap


def load_bank(path: str | Path) -> TreeSnapshot:
    """Open what ``path`` names: a memory bank directory (``echo_vla.memory.MemoryBank``), a tree file the
    memory package saved, or a tree-snapshot JSON (``SNAPSHOT_FORMAT``)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"no memory bank at {path}")
    if path.is_file() and path.suffix == ".json":
        return TreeSnapshot.load_json(path)
    if path.is_dir():
        try:  # the memory package is only needed for real banks
            from echo_vla.memory import MemoryBank
        except ImportError:
            from echo_vla.memory.store import MemoryBank

        bank = MemoryBank.open(path)
        try:
            return snapshot_from_tree(bank.tree)
        finally:
            bank.close()
    raise ValueError(f"{path} is neither a memory bank directory nor a tree-snapshot JSON ({SNAPSHOT_FORMAT})")


def visited_from_search_trace(trace: Mapping[str, Any], *, beam_only: bool = False) -> list[list[str]]:
    """``visited`` for ``traces.jsonl`` from a ``ConeTreeRetriever`` trace: depth 0 is the root; depth
    ``d`` lists the nodes whose cones the search scored there (``beam_only``: only those kept in the beam).
    """
    depths = trace.get("depths")
    if depths is None:
        raise ValueError("not a cone-tree search trace: it has no 'depths' list")
    out: list[list[str]] = [["0"]]
    for level in depths:
        nodes = level["nodes"]
        if beam_only:
            sel = level.get("selected")
            if sel is None:
                raise ValueError("trace level has no 'selected' flags; cannot keep the beam only")
            nodes = [n for n, s in zip(nodes, sel, strict=True) if s]
        d = int(level.get("depth", len(out)))
        while len(out) <= d:
            out.append([])
        out[d].extend(str(n) for n in nodes)
    return out
