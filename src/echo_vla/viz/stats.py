"""The numbers behind the tree figures (Fig. 5 a-c): icicle layout, depth statistics, retrieval visits.

Each function returns plain data (dataclasses / dicts of lists) so that tests check the figure's content
and the plotting code only draws it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .tree import TreeSnapshot

__all__ = [
    "IcicleCell",
    "icicle_layout",
    "node_captions",
    "DepthStats",
    "depth_statistics",
    "VisitStats",
    "visits_per_depth",
    "node_visit_counts",
]


@dataclass(frozen=True)
class IcicleCell:
    """One rectangle of the icicle: band ``depth``, horizontal extent ``[x0, x0 + width)`` in memories."""

    node_id: str
    depth: int
    x0: float
    width: float
    label: str
    is_leaf: bool
    truncated: bool  # the node has children below the drawn depth
    n_tasks: int = 0  # distinct tasks among the subtree's memories
    caption: str = ""  # what the figure prints (node_captions), and a shorter form where it does not fit
    short: str = ""


def node_captions(tree: TreeSnapshot, node_id: str,
                  tasks: Sequence[tuple[str, int]] | None = None) -> tuple[str, str]:
    """What a figure prints for a node, honest about what it holds, as (caption, shorter caption).

    Over several tasks: ``"all 7 tasks"`` at the root, ``"2 tasks: open the door, close the drawer"``
    elsewhere (short: ``"2 tasks mixed"``). Over one task: the node's label (its most frequent sub-goal);
    the short form drops a leading ``"<task>: "`` where the parent holds that task only (the parent's
    caption and the colour already name it), and the long form too in that case."""
    node = tree.nodes[node_id]
    tasks = tree.task_counts(node_id) if tasks is None else tasks
    if len(tasks) > 1:
        if node.parent is None:
            return f"all {len(tasks)} tasks", f"all {len(tasks)} tasks"
        names = ", ".join(t for t, _ in tasks[:3]) + (f" +{len(tasks) - 3} more" if len(tasks) > 3 else "")
        return f"{len(tasks)} tasks: {names}", f"{len(tasks)} tasks mixed"
    label = tree.display_label(node_id)
    if tasks and label.startswith(tasks[0][0] + ": ") and len(label) > len(tasks[0][0]) + 2:
        rest = label[len(tasks[0][0]) + 2:]
        if node.parent is not None and len(tree.task_counts(node.parent)) == 1:
            return rest, rest
        return label, rest
    return label, label


def icicle_layout(tree: TreeSnapshot, *, max_depth: int | None = None, weighted: bool = False) -> list[IcicleCell]:
    """Fig. 5(a): the depth-truncated icicle. A node's width is its subtree memory count (``weighted``: the
    sum of merge counts); children tile their parent left to right in tree order, and a node's own entries
    take the remaining width at its right. At every depth ``d`` the widths of the cells in band ``d`` plus
    those of the leaves that ended above it sum to the memory count of the whole tree.
    """
    if max_depth is not None and max_depth < 0:
        raise ValueError(f"max_depth must be >= 0, got {max_depth}")
    cells: list[IcicleCell] = []
    stack: list[tuple[str, float]] = [(tree.root, 0.0)]
    while stack:
        nid, x0 = stack.pop()
        node = tree.nodes[nid]
        width = float(node.weight if weighted else node.size)
        cut = max_depth is not None and node.depth >= max_depth and bool(node.children)
        tasks = tree.task_counts(nid)
        cells.append(IcicleCell(nid, node.depth, x0, width, tree.display_label(nid), node.is_leaf, cut,
                                len(tasks), *node_captions(tree, nid, tasks)))
        if cut:
            continue
        x = x0
        pending = []
        for ch in node.children:
            pending.append((ch, x))
            child = tree.nodes[ch]
            x += float(child.weight if weighted else child.size)
        stack.extend(reversed(pending))
    return cells


@dataclass
class DepthStats:
    """Fig. 5(b): per depth ``d`` (index), node counts and subtree sizes."""

    depth: list[int]
    n_nodes: list[int]
    n_leaves: list[int]
    mean_subtree_size: list[float]
    median_subtree_size: list[float]
    max_subtree_size: list[int]

    def as_dict(self) -> dict[str, list]:
        return {k: list(v) for k, v in self.__dict__.items()}


def depth_statistics(tree: TreeSnapshot) -> DepthStats:
    """Node count, leaf count and the mean / median / max subtree memory count at every depth."""
    by_depth: dict[int, list[int]] = {}
    leaves: Counter[int] = Counter()
    for node in tree.nodes.values():
        by_depth.setdefault(node.depth, []).append(node.size)
        if node.is_leaf:
            leaves[node.depth] += 1
    depths = list(range(tree.max_depth + 1))
    sizes = [np.asarray(by_depth.get(d, []), dtype=np.float64) for d in depths]
    return DepthStats(
        depth=depths,
        n_nodes=[int(s.size) for s in sizes],
        n_leaves=[int(leaves[d]) for d in depths],
        mean_subtree_size=[float(s.mean()) if s.size else 0.0 for s in sizes],
        median_subtree_size=[float(np.median(s)) if s.size else 0.0 for s in sizes],
        max_subtree_size=[int(s.max()) if s.size else 0 for s in sizes],
    )


def _node_ids(level: Any, where: str) -> list[str]:
    """A trace's list of nodes at one depth: ids (str/int) or dicts carrying an ``id`` (or ``node``)."""
    if not isinstance(level, (list, tuple)):
        raise ValueError(f"{where}: expected a list of node ids, got {type(level).__name__}")
    out = []
    for item in level:
        if isinstance(item, Mapping):
            key = "id" if "id" in item else "node" if "node" in item else None
            if key is None:
                raise ValueError(f"{where}: a visited node object has neither 'id' nor 'node'")
            item = item[key]
        if isinstance(item, bool) or not isinstance(item, (str, int)):
            raise ValueError(f"{where}: a visited node id must be a string or an integer, got {item!r}")
        out.append(str(item))
    return out


@dataclass
class VisitStats:
    """Fig. 5(c): how many node visits the searches made at every depth."""

    depth: list[int]
    visits: list[int]  # total over all queries
    mean_per_query: list[float]
    reach_fraction: list[float]  # fraction of queries that visited at least one node at that depth
    n_queries: int
    # with the tree: its node count per depth, and the fraction of queries that scored every one of them
    # (the search pruned nothing there)
    n_nodes: list[int] | None = None
    all_fraction: list[float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self.__dict__.items()}


def visits_per_depth(traces: Iterable[Mapping[str, Any]], tree: TreeSnapshot | None = None) -> VisitStats:
    """Count visited nodes per depth over the search traces (``trace["visited"][d]`` = nodes at depth ``d``).
    With ``tree``, also how many nodes each depth has and how often a query scored all of them."""
    totals: Counter[int] = Counter()
    reached: Counter[int] = Counter()
    full: Counter[int] = Counter()
    per_depth = Counter(n.depth for n in tree.nodes.values()) if tree is not None else None
    n = 0
    for i, tr in enumerate(traces):
        visited = tr.get("visited")
        if visited is None:
            raise ValueError(f"trace {i} has no 'visited' field")
        if not isinstance(visited, (list, tuple)):
            raise ValueError(f"trace {i}: 'visited' must be a list of per-depth lists")
        n += 1
        for d, level in enumerate(visited):
            ids = _node_ids(level, f"trace {i}, depth {d}")
            totals[d] += len(ids)
            if ids:
                reached[d] += 1
            if per_depth is not None and per_depth[d] and len(set(ids)) == per_depth[d]:
                full[d] += 1
    depths = list(range(max(totals) + 1)) if totals else []
    return VisitStats(
        depth=depths,
        visits=[int(totals[d]) for d in depths],
        mean_per_query=[totals[d] / n if n else 0.0 for d in depths],
        reach_fraction=[reached[d] / n if n else 0.0 for d in depths],
        n_queries=n,
        n_nodes=None if per_depth is None else [int(per_depth[d]) for d in depths],
        all_fraction=None if per_depth is None else [full[d] / n if n else 0.0 for d in depths],
    )


def node_visit_counts(traces: Iterable[Mapping[str, Any]], tree: TreeSnapshot | None = None) -> dict[str, int]:
    """How often each node id was visited. With ``tree``, ids the tree does not know raise ``ValueError``
    (a trace from another bank), and a visit's depth must match the node's depth."""
    counts: Counter[str] = Counter()
    for i, tr in enumerate(traces):
        for d, level in enumerate(tr.get("visited") or []):
            for nid in _node_ids(level, f"trace {i}, depth {d}"):
                if tree is not None:
                    if nid not in tree.nodes:
                        raise ValueError(f"trace {i} visits node {nid!r}, which this tree does not have")
                    if tree.nodes[nid].depth != d:
                        raise ValueError(
                            f"trace {i} lists node {nid!r} at depth {d}, but it sits at depth {tree.nodes[nid].depth}"
                        )
                counts[nid] += 1
    return dict(counts)


def cells_by_depth(cells: Sequence[IcicleCell]) -> dict[int, list[IcicleCell]]:
    out: dict[int, list[IcicleCell]] = {}
    for cell in cells:
        out.setdefault(cell.depth, []).append(cell)
    return out
