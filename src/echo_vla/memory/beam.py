r"""The cone-tree beam search over a tree's public read view (Sec. 3.3, App. C.1), in numpy.

:class:`TreeView` names what a search reads; :class:`~echo_vla.memory.tree.ConeTree` and
:class:`~echo_vla.memory.live.LiveView` both provide it. :func:`beam_search_numpy` is the reference search
(the numba kernel of :mod:`._beam_nb` runs the same algorithm); the retrievers of :mod:`.retrieval` wrap it,
and consolidation's near-duplicate lookup (:meth:`.builder.TreeBuilder.dedup_against`) calls it directly.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from .lorentz_np import dist_rows

__all__ = ["TreeView", "RANK_MODES", "beam_search_numpy", "cone_rank_key", "exact_rows", "fallback_rows",
           "rank_by_distance"]

# the numba kernel's ``mode`` argument for each ``rank``
RANK_MODES = {"phi": 0, "distance": 1, "cone": 2}


class TreeView(Protocol):
    """The read view of a cone tree: per-node arrays indexed by node (breadth-first, root 0) and the entries.

    ``centroid [M, n+1]`` float32 (the Lorentzian centroid ``z_mu``), ``snorm`` (``||z_mu,s||``), ``c_c0``
    (``c * z_mu,0``), ``omega`` and ``cos_omega`` (the half-aperture of App. B.2 and its cosine), ``parent``
    (-1 for the root), ``depth``; a node's children are ``child_start[i] + range(child_count[i])`` and a
    leaf's entries the rows ``entry_start[i] + range(entry_count[i])`` of ``table.z [N, n+1]``.
    ``max_fanout`` bounds ``child_count``, ``max_depth`` the depth; ``num_nodes`` is the node (slot) count.
    """

    c: float
    centroid: np.ndarray
    snorm: np.ndarray
    c_c0: np.ndarray
    omega: np.ndarray
    cos_omega: np.ndarray
    parent: np.ndarray
    depth: np.ndarray
    child_start: np.ndarray
    child_count: np.ndarray
    is_leaf: np.ndarray
    entry_start: np.ndarray
    entry_count: np.ndarray
    table: Any  # anything with ``.z [N, n+1]`` float32

    def __len__(self) -> int: ...

    @property
    def num_nodes(self) -> int: ...

    @property
    def max_fanout(self) -> int: ...

    @property
    def max_depth(self) -> int: ...


def exact_rows(z: np.ndarray, qf: np.ndarray, k: int) -> np.ndarray:
    """Rows of the ``k`` largest ``<z, q>_L`` (= smallest ``d_L``), unsorted; ``qf`` is the query with its
    time coordinate negated."""
    ip = z @ qf
    if k >= ip.shape[0]:
        return np.arange(ip.shape[0])
    return np.argpartition(-ip, k - 1)[:k]


def fallback_rows(tree: Any, qf: np.ndarray, k: int) -> np.ndarray:
    """Exact candidates for a search whose leaves held fewer than ``k`` entries: every entry of a
    :class:`ConeTree`, or the occupied slots of a :class:`LiveView`."""
    live = getattr(tree, "live_slots", None)
    if live is None:
        return exact_rows(tree.table.z, qf, k)
    slots = live()
    return slots[exact_rows(tree.table.z[slots], qf, k)] if slots.size else slots


def rank_by_distance(z: np.ndarray, rows: np.ndarray, q: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """``rows`` sorted by ``d_L(z_row, q)`` (nearest first) and their similarities ``exp(-d_L)``."""
    d = dist_rows(z[rows], q, c)
    order = np.argsort(d, kind="stable")
    return rows[order], np.exp(-d[order])


def cone_rank_key(ip: np.ndarray, inside: np.ndarray) -> np.ndarray:
    r"""Sort key of ``rank="cone"`` (smaller first): children whose cone contains the query
    (``phi(z_mu, q) <= omega(z_mu)``, App. B.2) first, each group by the distance to its centroid.

    ``d_L = acosh(-c <z_mu, q>_L)/sqrt(c)`` decreases in ``<z_mu, q>_L <= -1/c``, so ``1/<z_mu, q>_L`` (in
    ``[-c, 0)``) orders the contained children nearest first and ``-<z_mu, q>_L`` (``>= 1/c``) the others;
    the signs keep the two groups apart. Computed in float64.
    """
    ipd = np.asarray(ip, dtype=np.float64)
    return np.where(inside, 1.0 / np.minimum(ipd, -1e-300), -ipd)


def beam_search_numpy(tree: TreeView, q: np.ndarray, k: int, *, beam_width: int, rank: str = "cone",
                      trace: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    r"""Hierarchical beam search of one query ``q [n+1]`` (App. C.1): ``(rows [min(k, N)] nearest first,
    similarities exp(-d_L), trace)``.

    From the root, the children of every beam node are ranked by ``rank`` (see ``ConeTreeRetriever``) and
    the best ``beam_width`` kept; leaves entering the beam are collected and their entries re-ranked by
    exact Lorentz distance. Fewer than ``k`` collected entries fall back to an exact scan
    (``trace["fallback"]``). With ``trace`` every depth's scored nodes, ``phi``, ``omega``, containment and
    selection are recorded.
    """
    c = tree.c
    qf = q.copy()
    q0 = float(np.sqrt(1.0 / c + float(q[1:] @ q[1:])))
    qf[0] = -q0
    bw = beam_width
    depths: list[dict] = []
    if len(tree) == 0:
        return np.zeros(0, np.int64), np.zeros(0), {"depths": depths, "leaves": [], "candidates": 0,
                                                    "beam_width": bw, "fallback": False}
    leaves: list[int] = []
    beam = [0]
    cs, cc, is_leaf = tree.child_start, tree.child_count, tree.is_leaf
    c_c0, snorm, cos_omega = tree.c_c0, tree.snorm, tree.cos_omega
    depth = 0
    while beam:
        expand = []
        for node in beam:
            if is_leaf[node]:
                leaves.append(node)
            else:
                expand.append(node)
        if not expand:
            break
        if len(expand) == 1:
            a = int(cs[expand[0]])
            b = a + int(cc[expand[0]])
            idx = np.arange(a, b)
            ip = tree.centroid[a:b] @ qf
            sl: slice | np.ndarray = slice(a, b)
        else:
            idx = np.concatenate([np.arange(int(cs[n]), int(cs[n] + cc[n])) for n in expand])
            ip = tree.centroid[idx] @ qf
            sl = idx
        # cos(phi) of App. B.2 (see lorentz_np.exterior_angle_from_inner); phi <= omega <=> cos phi >= cos omega
        cip = c * ip.astype(np.float64)
        cos_phi = (q0 + cip * c_c0[sl]) / (snorm[sl] * np.sqrt(np.maximum(cip * cip - 1.0, 1e-12)))
        inside = cos_phi >= cos_omega[sl]
        if rank == "phi":
            key = np.where(inside, -cos_phi, 10.0 - cos_phi)  # contained first, then by phi
        elif rank == "cone":  # contained first, then nearest centroid (see cone_rank_key)
            key = cone_rank_key(ip, inside)
        else:  # nearest centroid first (larger <mu, q>_L = smaller d_L)
            key = -ip.astype(np.float64)
        if idx.size > bw:
            sel = np.argpartition(key, bw - 1)[:bw]
            sel = sel[np.argsort(key[sel], kind="stable")]
        else:
            sel = np.argsort(key, kind="stable")
        beam = idx[sel].tolist()
        depth += 1
        if trace:
            selected = np.zeros(idx.size, dtype=bool)
            selected[sel] = True
            phi = np.arccos(np.clip(cos_phi, -1.0 + 1e-6, 1.0 - 1e-6))
            depths.append({"depth": depth, "nodes": idx.tolist(), "phi": phi.tolist(),
                           "omega": tree.omega[sl].tolist(), "inside": inside.tolist(),
                           "selected": selected.tolist()})
    z = tree.table.z
    starts = tree.entry_start[leaves]
    counts = tree.entry_count[leaves]
    total = int(counts.sum())
    fallback = total < min(k, len(tree))
    if fallback:
        rows = fallback_rows(tree, qf, k)
    else:
        # every leaf is a contiguous slice of z: one matrix-vector product per leaf, no gather
        ips = [z[int(a): int(a + n)] @ qf for a, n in zip(starts, counts, strict=True)]
        ip = ips[0] if len(ips) == 1 else np.concatenate(ips)
        pos = np.argpartition(-ip, k - 1)[:k] if k < ip.size else np.arange(ip.size)
        ends = np.cumsum(counts)
        leaf = np.searchsorted(ends, pos, side="right")
        rows = starts[leaf] + pos - (ends[leaf] - counts[leaf])
    rows, scores = rank_by_distance(z, rows, q, c)
    tr = {"depths": depths, "leaves": leaves, "candidates": total, "beam_width": bw, "fallback": bool(fallback)}
    return rows, scores, tr
