r"""Retrievers over the long-term memory, all with ``search(query, k) -> SearchResult`` (Sec. 3.3, App. C.1).

* :class:`ConeTreeRetriever` -- hierarchical beam search over the cone tree (ECHO).
* :class:`HyperbolicKNN` -- exact Lorentz kNN over the same entries (the "Hyperbolic Memory" ablation).
* :class:`EuclideanKNN` -- exact Euclidean kNN on vectors the caller supplies (the "Flat Memory" ablation).
* :class:`OutcomeRetriever` -- episodic look-ahead over any of them: each matched experience answered with the
  memory of how it ended (a departure from the paper, docs/architecture.md).

Scores are similarities in (0, 1]: ``exp(-d_L)`` for the Lorentz retrievers (``geometry.similarity``),
``exp(-||q - x||_2)`` for the Euclidean one. Every result is batched (:class:`~.entry.SearchResult`): a
query ``[n+1]`` is a batch of one, ``[B, n+1]`` a batch of ``B``. The beam search itself is
:func:`.beam.beam_search_numpy` (or its numba kernel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from .beam import (
    RANK_MODES,
    TreeView,
    beam_search_kernel,
    beam_search_numpy,
    exact_rows,
    rank_by_distance,
)
from .entry import EntryList, EntryTable, SearchResult
from .live import LiveConeTree, LiveView
from .tree import ConeTree

__all__ = ["Retriever", "ConeTreeRetriever", "HyperbolicKNN", "EuclideanKNN", "OutcomeRetriever",
           "outcome_rows", "warm_up_kernels"]

# Four points of L^2 (x0 = sqrt(1 + |x|^2)): the tree the kernel is first compiled on.
_PROBE_Z = np.array([[np.sqrt(1 + a * a + b * b), a, b] for a, b in ((0.1, 0.2), (0.3, -0.1), (-0.2, 0.4), (0.5, 0.5))],
                    dtype=np.float32)


@runtime_checkable
class Retriever(Protocol):
    """Anything with ``search(query, k) -> SearchResult``: ``query`` one point ``[D]`` or a batch ``[B, D]``,
    the result batched either way (``ConeTreeRetriever``, ``HyperbolicKNN``, ``EuclideanKNN``)."""

    def search(self, query: Tensor | np.ndarray, k: int = 10) -> SearchResult: ...


_F32_MAX = float(np.finfo(np.float32).max)


def _as_query(query: Tensor | np.ndarray, dim: int) -> np.ndarray:
    """The queries as a float32 batch ``[B, dim]``."""
    if isinstance(query, Tensor):
        q = query.detach().to("cpu", torch.float32).numpy()
    else:
        q = np.asarray(query, dtype=np.float32)
    if q.ndim not in (1, 2) or q.shape[-1] != dim:
        raise ValueError(f"query must be [{dim}] or [B, {dim}], got shape {tuple(q.shape)}")
    # |q|^2 in float32, the precision the search works in, is finite iff every coordinate is finite and the
    # search's own |q_s|^2 cannot overflow (~1 us for one query; a float64 copy and check took ~3)
    if q.ndim == 1:
        n2 = float(np.vdot(q, q))  # vdot raises no floating-point warning on overflow
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            n2 = float(np.einsum("ij,ij->i", q, q).max(initial=0.0))
    if not math.isfinite(n2):
        q64 = q.astype(np.float64)  # only to name the problem
        if not np.isfinite(q64).all():
            raise ValueError("query contains NaN or Inf")
        big = float(np.einsum("...i,...i->...", q64, q64).max(initial=0.0))
        raise ValueError(f"query is too large for float32 Lorentz arithmetic: |q|^2 = {big:.3g} > {_F32_MAX:.3g}")
    return q[None] if q.ndim == 1 else q


def _check_k(k: int) -> int:
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return k


def _resolve_tree(source: Any) -> ConeTree:
    if isinstance(source, ConeTree):
        return source
    if isinstance(source, LiveConeTree):  # the current published view (read once per search)
        return source.live_view()  # type: ignore[return-value]
    tree = getattr(source, "tree", None)  # a MemoryBank: read the current version at every search
    if isinstance(tree, ConeTree):
        return tree
    raise ValueError(f"expected a ConeTree or a MemoryBank, got {type(source).__name__}")


def _finish(table: EntryTable, rows_list: list[np.ndarray], scores_list: list[np.ndarray],
            traces: list[dict], count_hits: bool, vectors: list[np.ndarray] | None = None) -> SearchResult:
    """Assemble the batched SearchResult from per-query rows and scores; ``vectors`` are the hits' rows of
    ``table.z`` where the search already has them (else they are gathered here)."""
    if count_hits:
        for rows in rows_list:
            table.hits[rows] += 1
    if vectors is None:
        vectors = [table.z[rows] for rows in rows_list]
    return SearchResult.stack([EntryList(table, rows) for rows in rows_list], scores_list, traces, vectors,
                              table.dim)


_KERNEL: list = []


def _numba_kernel():
    """The compiled beam search of :mod:`._beam_nb`, or None when numba is not installed or cannot build it.

    The first call compiles (or loads from numba's cache) the kernel on a tiny tree, so that a kernel numba
    cannot build -- its ``np.dot`` needs scipy's BLAS -- means the numpy search, with a warning, instead of
    a failing first search.
    """
    if not _KERNEL:
        try:
            from ._beam_nb import beam_search
        except ImportError:
            beam_search = None
        _KERNEL.append(beam_search)
        if beam_search is not None:
            try:
                _probe_kernel()
            except Exception as exc:  # numba's TypingError / LoweringError, e.g. "scipy 0.16+ is required"
                import warnings

                _KERNEL[0] = None
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                warnings.warn(f"the numba beam-search kernel cannot be built ({first[:200]}); searching with "
                              "numpy instead (pip install scipy, or echo-vla[fast], for the kernel)",
                              RuntimeWarning, stacklevel=3)
    return _KERNEL[0]


def _probe_kernel() -> None:
    tree = ConeTree.build(EntryTable.from_arrays(_PROBE_Z))
    ConeTreeRetriever(tree, count_hits=False, trace=False).search(_PROBE_Z[0], 2)


def warm_up_kernels() -> str:
    """Compile or load every numba kernel of the memory search now (before serving); returns the backend
    searches will use, ``"numba"`` or ``"numpy"``."""
    return "numba" if _numba_kernel() is not None else "numpy"


class ConeTreeRetriever:
    r"""Hierarchical beam search over a :class:`ConeTree` (Sec. 3.3, App. C.1).

    From the root, the children of every node in the beam are ranked and the best ``beam_width`` are kept;
    leaves that enter the beam are collected. The collected leaves' entries are re-ranked by exact Lorentz
    distance. ``source`` is a tree, a :class:`~echo_vla.memory.live.LiveConeTree` (searched while it grows),
    or a :class:`~echo_vla.memory.store.MemoryBank` (whose current tree is read at each search, so a
    consolidation swap is picked up without locks). When the collected leaves hold fewer than ``k`` entries
    the search falls back to an exact scan (``trace["fallback"]``).
    ``rank`` orders a node's children:

    * ``"cone"`` (default): children whose cone contains the query (``phi(z_mu, q) <= omega(z_mu)``) first,
      then the rest, each group by the Lorentz distance to the child's centroid (:func:`.beam.cone_rank_key`);
    * ``"phi"``: contained first, then by ``phi`` (App. C.1 as written);
    * ``"distance"``: by the distance to the centroid alone.

    On the project's benchmark data no child cone ever contains a query (``omega`` is ~0.05 rad at radius 3),
    so ``"cone"`` returns exactly the hits of ``"distance"``; both reach recall@10 0.975 at 1e5 with beam 4
    where ``"phi"`` needs beam 6-8 (docs/memory.md, BENCHMARKS.md).
    ``max_leaves``: scan only the best ``max_leaves`` of the collected leaves by the same key (and more while
    they hold fewer than ``k`` entries; :func:`.beam.select_leaves`); ``None`` scans every collected leaf, as
    App. C.1. A wide beam with a small budget descends more paths and scans fewer entries: on the 1e6
    benchmark memories beam 16 with 16 leaves reaches the recall of beam 12 over all its leaves with half the
    entries scanned (BENCHMARKS.md).
    ``backend``: ``"numba"`` runs the whole search in one compiled kernel (needs numba, the ``fast`` extra),
    ``"numpy"`` in numpy; ``"auto"`` picks numba when it is installed. Both return the same hits.
    """

    def __init__(self, source: ConeTree | Any, beam_width: int = 3, *, count_hits: bool = True,
                 trace: bool = True, backend: str = "auto", rank: str = "cone", max_leaves: int | None = None) -> None:
        if int(beam_width) < 1:
            raise ValueError(f"beam_width must be >= 1, got {beam_width}")
        if max_leaves is not None and int(max_leaves) < 1:
            raise ValueError(f"max_leaves must be >= 1 (or None to scan every collected leaf), got {max_leaves}")
        self.max_leaves = None if max_leaves is None else int(max_leaves)
        if rank not in RANK_MODES:
            raise ValueError(f"rank must be 'phi', 'distance' or 'cone', got {rank!r}")
        self.rank = rank
        if backend not in ("auto", "numpy", "numba"):
            raise ValueError(f"backend must be auto, numpy or numba, got {backend!r}")
        kernel = _numba_kernel() if backend in ("auto", "numba") else None
        if backend == "numba" and kernel is None:
            raise ValueError("backend='numba' needs numba (pip install echo-vla[bench])")
        self._kernel = kernel
        self.backend = "numba" if kernel is not None else "numpy"
        _resolve_tree(source)
        self.source = source
        self.beam_width = int(beam_width)
        self.count_hits = count_hits
        self.trace = trace

    @property
    def tree(self) -> ConeTree:
        return _resolve_tree(self.source)

    def warmup(self) -> None:
        """Load (or compile) the numba kernel now instead of in the first control step (about 1 s once per
        process); counts no hits."""
        tree = self.tree
        if len(tree) and self._kernel is not None:
            self._search_one(tree, tree.table.z[0].copy(), 1)

    def search(self, query: Tensor | np.ndarray, k: int = 10) -> SearchResult:
        tree = self.tree  # one read: the whole search sees one version
        k = _check_k(k)
        qs = _as_query(query, tree.dim)
        if len(qs) == 1 and not isinstance(tree, LiveView):  # the control-loop case: ~3 us less than the loop
            rows, scores, tr, vec = self._search_one(tree, qs[0], k)
            return _finish(tree.table, [rows], [scores], [tr], self.count_hits, [vec])
        rows_list, scores_list, traces, vectors = [], [], [], []
        for q in qs:
            rows, scores, tr, vec = self._search_one(tree, q, k)
            rows_list.append(rows)
            scores_list.append(scores)
            traces.append(tr)
            vectors.append(vec)
        if isinstance(tree, LiveView):  # rows are slots of the view: the live tree maps them to entries
            return tree.owner.finish_search(tree, rows_list, scores_list, traces, self.count_hits, vectors)
        return _finish(tree.table, rows_list, scores_list, traces, self.count_hits, vectors)

    def _search_one(self, tree: TreeView, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
        """One query's (rows, similarities, trace, the rows of ``tree.table.z``)."""
        if self._kernel is None or len(tree) == 0:
            rows, scores, tr = beam_search_numpy(tree, q, k, beam_width=self.beam_width, rank=self.rank,
                                                 trace=self.trace, max_leaves=self.max_leaves or 0)
            return rows, scores, tr, tree.table.z[rows]
        return beam_search_kernel(self._kernel, tree, q, k, beam_width=self.beam_width, rank=self.rank,
                                  trace=self.trace, max_leaves=self.max_leaves or 0)


class HyperbolicKNN:
    """Exact Lorentz kNN over the tree's entries (the "Hyperbolic Memory" ablation).

    ``source``: a :class:`ConeTree`, a :class:`MemoryBank`, or an :class:`EntryTable`. Exact Lorentz kNN is
    a maximum-inner-product search with the query's time coordinate negated, ``q' = (-q_0, q_1..q_n)``.
    """

    def __init__(self, source: ConeTree | EntryTable | Any, *, c: float | None = None, count_hits: bool = True) -> None:
        if not isinstance(source, EntryTable):
            _resolve_tree(source)
        self.source = source
        self._c = c
        self.count_hits = count_hits

    def _table_c(self) -> tuple[EntryTable, float]:
        if isinstance(self.source, EntryTable):
            return self.source, float(self._c or 1.0)
        tree = _resolve_tree(self.source)
        return tree.table, float(self._c or tree.c)

    def search(self, query: Tensor | np.ndarray, k: int = 10) -> SearchResult:
        table, c = self._table_c()
        k = _check_k(k)
        qs = _as_query(query, table.dim)
        q0 = np.sqrt(1.0 / c + (qs[:, 1:] ** 2).sum(1))
        qf = qs.copy()
        qf[:, 0] = -q0
        z = table.z
        kk = min(k, len(table))
        if len(table) == 0:
            top = np.zeros((len(qs), 0), np.int64)
        elif len(qs) == 1:
            top = exact_rows(z, qf[0], kk)[None]
        else:  # one matrix product for the batch, in chunks that keep [B, N] small
            zt = torch.from_numpy(z)
            tops = []
            for s in range(0, len(qs), 64):
                ip = zt @ torch.from_numpy(qf[s: s + 64]).T
                tops.append(torch.topk(ip, kk, dim=0).indices.T.numpy())
            top = np.concatenate(tops)
        rows_list, scores_list = [], []
        for q, rows in zip(qs, top, strict=True):
            r, s = rank_by_distance(z, rows, q, c)
            rows_list.append(r)
            scores_list.append(s)
        traces = [{"candidates": len(table)} for _ in qs]
        return _finish(table, rows_list, scores_list, traces, self.count_hits)


class EuclideanKNN:
    """Exact Euclidean kNN on caller-supplied vectors ``[N, D]`` (the "Flat Memory" ablation).

    ``table`` gives the entries (row ``i`` of ``vectors`` belongs to row ``i`` of the table); scores are
    ``exp(-||q - x||_2)`` in (0, 1]; ``SearchResult.vectors`` holds the hits' stored Lorentz ``z``.
    """

    def __init__(self, vectors: Tensor | np.ndarray, table: EntryTable | ConeTree | Any, *,
                 count_hits: bool = True) -> None:
        v = vectors.detach().cpu().numpy() if isinstance(vectors, Tensor) else np.asarray(vectors)
        v = np.ascontiguousarray(v, dtype=np.float32)
        self.table = table if isinstance(table, EntryTable) else _resolve_tree(table).table
        if v.ndim != 2 or v.shape[0] != len(self.table):
            raise ValueError(f"vectors must be [N={len(self.table)}, D], got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("vectors contain NaN or Inf")
        self.vectors = v
        self.sq = (v.astype(np.float64) ** 2).sum(1)
        self.count_hits = count_hits

    def search(self, query: Tensor | np.ndarray, k: int = 10) -> SearchResult:
        k = _check_k(k)
        qs = _as_query(query, self.vectors.shape[1])
        kk = min(k, len(self.table))
        rows_list, scores_list = [], []
        for q in qs:
            d2 = self.sq - 2.0 * (self.vectors @ q) + float(q.astype(np.float64) @ q)
            if kk == 0:
                rows = np.zeros(0, np.int64)
            elif kk >= d2.size:
                rows = np.arange(d2.size)
            else:
                rows = np.argpartition(d2, kk - 1)[:kk]
            exact = np.sqrt(((self.vectors[rows].astype(np.float64) - q) ** 2).sum(1))
            order = np.argsort(exact, kind="stable")
            rows_list.append(rows[order])
            scores_list.append(np.exp(-exact[order]))
        traces = [{"candidates": len(self.table)} for _ in qs]
        return _finish(self.table, rows_list, scores_list, traces, self.count_hits)


def outcome_rows(episode_id: Sequence[str], step: np.ndarray) -> np.ndarray:
    """Row ``i`` -> the row of the last memory (largest ``step``) of row ``i``'s episode, ``[N]`` int64.

    A row without an episode (``""``) is its own outcome. Ties in ``step`` go to the later row.
    """
    eps = np.asarray(list(episode_id), dtype=object)
    step = np.asarray(step, dtype=np.int64)
    if eps.shape != step.shape:
        raise ValueError(f"episode_id and step must have one value per row, got {eps.shape} and {step.shape}")
    n = eps.size
    if n == 0:
        return np.zeros(0, np.int64)
    _, code = np.unique(eps, return_inverse=True)
    order = np.lexsort((np.arange(n), step, code))  # by episode, then step, then row
    ends = np.r_[np.nonzero(np.diff(code[order]))[0], n - 1]
    last = np.empty(code.max() + 1, np.int64)
    last[code[order[ends]]] = order[ends]
    out = last[code]
    lone = eps == ""
    out[lone] = np.nonzero(lone)[0]
    return out


class OutcomeRetriever:
    r"""Episodic look-ahead: the memories of how the experiences nearest the query *ended*.

    ``base`` (any :class:`Retriever`, e.g. the cone tree's beam search) ranks the stored sub-goal memories by
    their match to the present; each hit is replaced by the last sub-goal memory its episode recorded (the
    verified success frame), one per episode, in the order ``base`` ranked the episodes. The score stays the
    matched hit's similarity (how well the present matches that experience); ``vectors`` are the outcome
    memories' ``z``. ``base`` is asked for ``overfetch * k`` hits so that ``k`` distinct episodes are found
    where an episode holds several memories; fewer come back when the bank has fewer episodes.

    Why: nearest-state retrieval returns the memory of the stage the robot is in now, while what it cannot
    see (a hidden goal) lives in the memory of the stage still ahead: on the memory-matters benchmark the
    configuration's success memory was among the top 4 hits in 82 / 29 / 45 % of lookups (reach / push /
    pick-place) although a memory of that configuration was in 73 % (docs/eval.md "Where the goal is lost").
    The tree, its search and the fusion are the paper's; only the memory read from a matched experience
    differs (docs/architecture.md, "Departures").
    """

    def __init__(self, base: Retriever, *, overfetch: int = 4) -> None:
        if int(overfetch) < 1:
            raise ValueError(f"overfetch must be >= 1, got {overfetch}")
        self.base, self.overfetch = base, int(overfetch)
        self._cache: tuple[int, int, np.ndarray] | None = None

    def _outcomes(self, table: Any) -> np.ndarray:
        """``outcome_rows`` of ``table``, recomputed when the table (or its length) changes."""
        n = len(table)
        if self._cache is not None and self._cache[0] == id(table) and self._cache[1] == n:
            return self._cache[2]
        if isinstance(table, EntryTable):
            eps, steps = table.episode_id.to_list(), table.step
        else:  # a live tree's table: read the rows' entries
            entries = [table.entry(i) for i in range(n)]
            eps, steps = [e.episode_id for e in entries], np.array([e.step for e in entries], np.int64)
        last = outcome_rows(eps, steps)
        self._cache = (id(table), n, last)
        return last

    def search(self, query: Tensor | np.ndarray, k: int = 10) -> SearchResult:
        k = _check_k(k)
        res = self.base.search(query, k * self.overfetch)
        entries, scores_list, vectors, traces = [], [], [], []
        for b, hits in enumerate(res.entries):
            if not isinstance(hits, EntryList):
                raise ValueError(f"OutcomeRetriever needs a base retriever returning EntryList hits, got "
                                 f"{type(hits).__name__}")
            table, last = hits.table, self._outcomes(hits.table)
            picked, matched, scores = [], [], []
            for r, sc in zip(hits.rows.tolist(), res.scores[b].tolist(), strict=True):
                o = int(last[r])
                if o not in picked:
                    picked.append(o)
                    matched.append(r)
                    scores.append(sc)
                    if len(picked) == k:
                        break
            rows = np.asarray(picked, np.int64)
            entries.append(EntryList(table, rows))
            scores_list.append(np.asarray(scores, np.float32))
            if isinstance(table, EntryTable):
                vectors.append(table.z[rows])
            else:  # a live tree's table
                vectors.append(np.stack([table.entry(o).z.detach().cpu().numpy() for o in picked]).astype(np.float32)
                               if picked else np.zeros((0, table.dim), np.float32))
            traces.append({**res.trace[b], "matched_rows": matched})
        # a SearchResult has one k' for the batch: the fewest distinct episodes any query found
        m = min((len(e) for e in entries), default=0)
        if any(len(e) != m for e in entries):
            entries = [EntryList(e.table, e.rows[:m]) for e in entries]
            scores_list = [s[:m] for s in scores_list]
            vectors = [v[:m] for v in vectors]
        return SearchResult.stack(entries, scores_list, traces, vectors,
                                  0 if res.vectors is None else int(res.vectors.shape[-1]))
