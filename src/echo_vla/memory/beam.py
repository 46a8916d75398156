r"""The cone-tree beam search over a tree's public read view (Sec. 3.3, App. C.1), in numpy.

:class:`TreeView` names what a search reads; :class:`~echo_vla.memory.tree.ConeTree` and
:class:`~echo_vla.memory.live.LiveView` both provide it. :func:`beam_search_numpy` is the reference search
(the numba kernel of :mod:`._beam_nb` runs the same algorithm); the retrievers of :mod:`.retrieval` wrap it,
and consolidation's near-duplicate lookup (:meth:`.builder.TreeBuilder.dedup_against`) calls it directly.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import numpy as np

from .lorentz_np import dist_rows

__all__ = ["TreeView", "RANK_MODES", "LeafCodes", "leaf_codes", "beam_search_numpy", "beam_search_kernel",
           "SearchTrace", "trace_depths", "cone_rank_key", "exact_rows", "fallback_rows", "rank_by_distance"]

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


class LeafCodes(NamedTuple):
    r"""int8 codes of a frozen tree's leaf entries, what the numba search scans instead of ``z``
    (:func:`leaf_codes`). Row ``r`` of leaf ``l``: ``z_r,s ~= leaf_mu[l] + scale[r] * codes[r]``; ``x0 [N]`` is
    ``z_r,0``; ``slack[r]`` bounds the error of the code estimate of ``<z_r, q>_L`` per unit ``|q_s|``."""

    codes: np.ndarray  # [N, n] int8
    scale: np.ndarray  # [N] float32
    slack: np.ndarray  # [N] float32
    x0: np.ndarray  # [N] float32
    leaf_mu: np.ndarray  # [num_nodes, n] float32 (rows of internal nodes are zero)


def code_gamma(n: int) -> float:
    """``gamma_n`` of :func:`code_error_slack`: the float32 rounding bound of a length-``n`` dot product."""
    return 1.01 * n * 2.0 ** -24 + 1e-7


def code_error_slack(err_norm: np.ndarray, mu_norm: np.ndarray, code_norm: np.ndarray, n: int) -> np.ndarray:
    r"""Per-row bound ``s_r`` with ``|est_r - <z_r, q>_L| <= s_r |q_s| + 1e-6 z_r,0 q_0`` for every query.

    ``est_r = fl(mu . q_s) + scale_r fl(code_r . q_s) - z_r,0 q_0``: the quantisation error
    ``e_r = z_r,s - mu - scale_r code_r`` contributes ``|e_r . q_s| <= |e_r| |q_s|`` (Cauchy-Schwarz); each
    float32 dot product of length ``n``, in any summation order, errs by at most
    ``gamma_n sum |a_t b_t| <= gamma_n |a| |q_s|`` with ``gamma_n = n u / (1 - n u)``, ``u = 2^-24``
    (Higham, Accuracy and Stability, Eq. 3.5), taken as ``1.01 n u`` plus a margin.
    """
    gamma = code_gamma(n)
    s = err_norm * (1.0 + 1e-6) + gamma * (mu_norm + code_norm) + 1e-30
    return np.nextafter(s.astype(np.float32), np.float32(np.inf))  # rounded up into float32


def leaf_codes(z: np.ndarray, is_leaf: np.ndarray, entry_start: np.ndarray, entry_count: np.ndarray,
               chunk: int = 16384, backend: str = "auto") -> LeafCodes:
    r"""Quantise every leaf entry's spatial part to int8 around its leaf's mean: ``code_r =
    round((z_r,s - mu_l) / scale_r)`` with ``scale_r = max_t |z_r,t - mu_l,t| / 127``.

    Residuals from the leaf mean are ~0.6x the norm of ``z_s`` on the benchmark data, and their rounding
    error (``|e_r|`` ~0.05 against ``|z_s|`` ~10) leaves ~12 of ~1,300 collected entries to score on ``z``
    at 1e5 memories. The error norms are computed in float64 from the stored float32 values, so the bound of
    :func:`code_error_slack` holds for the stored vectors exactly.
    """
    n_rows, dim = z.shape
    ns = dim - 1
    m = is_leaf.shape[0]
    if backend != "numpy":
        try:
            from ._beam_nb import quantize_leaves
        except ImportError:
            quantize_leaves = None
        if quantize_leaves is not None:  # the same arithmetic compiled: ~20x faster than the chunks below
            codes, scale, slack, leaf_mu, x0 = quantize_leaves(z, np.nonzero(is_leaf)[0], entry_start, entry_count,
                                                               m, code_gamma(ns))
            return LeafCodes(codes, scale, slack, x0, leaf_mu)
    leaf_mu = np.zeros((m, ns), np.float32)
    leaf_of_row = np.zeros(n_rows, np.int64)
    for leaf in np.nonzero(is_leaf)[0]:
        a, b = int(entry_start[leaf]), int(entry_start[leaf] + entry_count[leaf])
        if b > a:
            leaf_mu[leaf] = z[a:b, 1:].astype(np.float64).sum(0) / (b - a)
            leaf_of_row[a:b] = leaf
    mu_norm = np.linalg.norm(leaf_mu.astype(np.float64), axis=1)
    codes = np.zeros((n_rows, ns), np.int8)
    scale = np.zeros(n_rows, np.float32)
    slack = np.zeros(n_rows, np.float32)
    for a in range(0, n_rows, chunk):
        b = min(n_rows, a + chunk)
        mu = leaf_mu[leaf_of_row[a:b]].astype(np.float64)
        res = z[a:b, 1:].astype(np.float64) - mu
        sc = (np.abs(res).max(1) / 127.0).astype(np.float32)
        sc[sc == 0] = np.float32(1.0)
        cd = np.clip(np.rint(res / sc[:, None].astype(np.float64)), -127, 127)
        rec = cd * sc[:, None].astype(np.float64)
        codes[a:b] = cd.astype(np.int8)
        scale[a:b] = sc
        slack[a:b] = code_error_slack(np.linalg.norm(res - rec, axis=1), mu_norm[leaf_of_row[a:b]],
                                      np.linalg.norm(rec, axis=1), ns)
    return LeafCodes(codes, scale, slack, np.ascontiguousarray(z[:, 0]), leaf_mu)


_NO_CODES = LeafCodes(np.zeros((0, 1), np.int8), np.zeros(0, np.float32), np.zeros(0, np.float32),
                      np.zeros(0, np.float32), np.zeros((0, 1), np.float32))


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


def select_leaves(keys: np.ndarray, counts: np.ndarray, max_leaves: int, k: int) -> np.ndarray:
    """Which collected leaves a search with a leaf budget scans (mask over ``keys``): the ``max_leaves`` best
    by the descent's own sort key (smaller first, ties to the leaf collected first), then more in that order
    while those kept hold fewer than ``k`` entries. ``max_leaves <= 0`` keeps all.

    The beam of App. C.1 scans every leaf that enters it; most of a wide beam's leaves hold none of the
    query's neighbours (1e6 benchmark memories: beam 16 collects ~49 leaves, the top 10 lie in ~4), so a wide
    descent with a small budget reaches a recall with fewer scanned entries than a narrow one scanning all.
    """
    keys = np.asarray(keys, dtype=np.float64)
    n = keys.size
    if max_leaves <= 0 or n <= max_leaves:
        return np.ones(n, dtype=bool)
    order = np.argsort(keys, kind="stable")
    before = np.cumsum(np.asarray(counts, dtype=np.int64)[order]) - np.asarray(counts, dtype=np.int64)[order]
    keep = np.zeros(n, dtype=bool)
    keep[order[(np.arange(n) < max_leaves) | (before < k)]] = True
    return keep


def beam_search_numpy(tree: TreeView, q: np.ndarray, k: int, *, beam_width: int, rank: str = "cone",
                      trace: bool = True, max_leaves: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    r"""Hierarchical beam search of one query ``q [n+1]`` (App. C.1): ``(rows [min(k, N)] nearest first,
    similarities exp(-d_L), trace)``.

    From the root, the children of every beam node are ranked by ``rank`` (see ``ConeTreeRetriever``) and
    the best ``beam_width`` kept; leaves entering the beam are collected and their entries re-ranked by
    exact Lorentz distance (with ``max_leaves > 0`` only the leaves :func:`select_leaves` keeps; the others are
    listed in ``trace["skipped_leaves"]``). Fewer than ``k`` collected entries fall back to an exact scan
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
                                                    "beam_width": bw, "fallback": False, "skipped_leaves": []}
    leaves: list[int] = []
    leaf_keys: list[float] = []
    beam = [0]
    beam_keys = [0.0]
    cs, cc, is_leaf = tree.child_start, tree.child_count, tree.is_leaf
    c_c0, snorm, cos_omega = tree.c_c0, tree.snorm, tree.cos_omega
    depth = 0
    while beam:
        expand = []
        for node, node_key in zip(beam, beam_keys, strict=True):
            if is_leaf[node]:
                leaves.append(node)
                leaf_keys.append(node_key)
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
        beam_keys = key[sel].tolist()
        depth += 1
        if trace:
            selected = np.zeros(idx.size, dtype=bool)
            selected[sel] = True
            phi = np.arccos(np.clip(cos_phi, -1.0 + 1e-6, 1.0 - 1e-6))
            depths.append({"depth": depth, "nodes": idx.tolist(), "phi": phi.tolist(),
                           "omega": tree.omega[sl].tolist(), "inside": inside.tolist(),
                           "selected": selected.tolist()})
    z = tree.table.z
    keep = select_leaves(np.array(leaf_keys), tree.entry_count[leaves], max_leaves, k)
    skipped = [leaf for leaf, kept in zip(leaves, keep, strict=True) if not kept]
    leaves = [leaf for leaf, kept in zip(leaves, keep, strict=True) if kept]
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
    tr = {"depths": depths, "leaves": leaves, "candidates": total, "beam_width": bw, "fallback": bool(fallback),
          "skipped_leaves": skipped}
    return rows, scores, tr


def trace_depths(tr: np.ndarray, depth_end: np.ndarray) -> list[dict]:
    """The per-depth records of a search trace from the kernel's ``tr [5, T]`` (per scored node: id,
    ``cos(phi)``, ``omega``, inside, selected) and ``depth_end`` (``depth_end[d]`` ends depth ``d + 1``):
    ``{"depth", "nodes", "phi", "omega", "inside", "selected"}`` lists, as :func:`beam_search_numpy` records
    them; ``phi`` is ``acos`` of ``cos(phi)`` clipped to ``1e-6`` from +-1, the same expression as there."""
    phi = np.arccos(np.clip(tr[1], -1.0 + 1e-6, 1.0 - 1e-6))
    nodes_l, phi_l, omega_l = tr[0].astype(np.int64).tolist(), phi.tolist(), tr[2].tolist()
    inside_l, sel_l = (tr[3] != 0).tolist(), (tr[4] != 0).tolist()
    depths, a = [], 0
    for d, b in enumerate(depth_end.tolist(), 1):
        depths.append({"depth": d, "nodes": nodes_l[a:b], "phi": phi_l[a:b], "omega": omega_l[a:b],
                       "inside": inside_l[a:b], "selected": sel_l[a:b]})
        a = b
    return depths


class SearchTrace(dict):
    """The trace of a kernel search: a plain ``dict`` whose ``"depths"`` list is built on first read.

    Building the per-depth lists costs more than the rest of a control-loop search's Python work, and most
    callers never read them. The kernel's arrays are the search's own copies, so reading later gives what
    the search saw. Every read path (``[]``, ``get``, iteration, ``keys``/``items``/``values``, ``==``,
    ``dict(t)``, ``{**t}``, ``|``, ``copy``, pickling, ``repr``) builds it first; key order is the eager one.
    """

    __slots__ = ("_raw",)

    def __init__(self, base: dict, raw: tuple | None) -> None:
        super().__init__(base)
        self._raw = raw

    def _fill(self) -> SearchTrace:
        raw = self._raw
        if raw is not None:
            self._raw = None
            dict.__setitem__(self, "depths", trace_depths(*raw))
        return self

    def __getitem__(self, key: Any) -> Any:
        if key == "depths":
            self._fill()
        return dict.__getitem__(self, key)

    def get(self, key: Any, default: Any = None) -> Any:
        if key == "depths":
            self._fill()
        return dict.get(self, key, default)

    def __iter__(self):  # type: ignore[override]
        return dict.__iter__(self._fill())

    def keys(self):  # type: ignore[override]
        return dict.keys(self._fill())

    def items(self):  # type: ignore[override]
        return dict.items(self._fill())

    def values(self):  # type: ignore[override]
        return dict.values(self._fill())

    def copy(self) -> dict:  # type: ignore[override]
        return dict(self.items())

    def pop(self, *args: Any) -> Any:  # type: ignore[override]
        return dict.pop(self._fill(), *args)

    def popitem(self) -> tuple:  # type: ignore[override]
        return dict.popitem(self._fill())

    def setdefault(self, key: Any, default: Any = None) -> Any:  # type: ignore[override]
        return dict.setdefault(self._fill(), key, default)

    def __eq__(self, other: object) -> bool:
        return dict.__eq__(self._fill(), other._fill() if isinstance(other, SearchTrace) else other)

    def __ne__(self, other: object) -> bool:
        return not self == other

    __hash__ = None  # type: ignore[assignment]

    def __or__(self, other: Any) -> dict:  # type: ignore[override]
        return dict.__or__(dict(self.items()), other)

    def __ror__(self, other: Any) -> dict:  # type: ignore[override]
        return dict.__or__(dict(other), dict(self.items()))

    def __repr__(self) -> str:
        return dict.__repr__(self._fill())

    def __reduce__(self) -> tuple:
        return dict, (dict(self.items()),)


def beam_search_kernel(kernel: Any, tree: TreeView, q: np.ndarray, k: int, *, beam_width: int, rank: str,
                       trace: bool, max_leaves: int = 0) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """:func:`beam_search_numpy` run by the numba ``kernel`` (:mod:`._beam_nb`): the same hits and trace, and
    the hits' rows of ``tree.table.z`` as a fourth value (``[k', n+1]`` float32, copied by the kernel).

    A tree with a ``search_codes()`` method (a frozen :class:`~echo_vla.memory.tree.ConeTree`) is scanned on
    its int8 :class:`LeafCodes` with an exact re-score; a live view on ``z``."""
    c = tree.c
    if not q.flags.c_contiguous:
        q = np.ascontiguousarray(q)
    qs = q[1:]
    qn2 = float(qs.dot(qs))  # the same float32 BLAS dot as numpy's `qs @ qs`, without the gufunc machinery
    get_codes = getattr(tree, "search_codes", None)
    lc = get_codes() if get_codes is not None else None
    use = lc is not None
    lc = lc if use else _NO_CODES
    z = tree.table.z
    rows, scores, vec, tr, info = kernel(
        tree.centroid, tree.c_c0, tree.snorm, tree.omega, tree.cos_omega, tree.child_start, tree.child_count,
        tree.is_leaf, tree.entry_start, tree.entry_count, z, q, qn2, c, beam_width, k, tree.max_fanout,
        tree.max_depth, RANK_MODES[rank], lc.codes, lc.scale, lc.slack, lc.x0, lc.leaf_mu, use, max_leaves)
    total, fallback, nd, ns = info[:4].tolist()
    if fallback:
        qf = q.copy()
        qf[0] = -math.sqrt(1.0 / c + qn2)
        rows, scores = rank_by_distance(z, fallback_rows(tree, qf, k), q, c)
        vec = z[rows]
    leaves = info[4 + nd:].tolist()
    base = {"depths": [], "leaves": leaves[:ns], "candidates": total, "beam_width": beam_width,
            "fallback": bool(fallback), "skipped_leaves": leaves[ns:]}
    raw = (tr, info[4:4 + nd]) if trace and tr.shape[1] else None
    return rows, scores, SearchTrace(base, raw), vec
