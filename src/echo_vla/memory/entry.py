"""Memory entries (Sec. 3.1, M_i = (z_i, g_i, s_i, a_i)) and the columnar table that stores many of them.

A :class:`MemoryEntry` is the user-facing record. Inside the tree and the store, entries live in an
:class:`EntryTable`: one contiguous ``float32`` matrix of Lorentz vectors plus flat columns for the rest, so
that a search touches only arrays and builds ``MemoryEntry`` objects for its ``k`` hits alone.
"""

from __future__ import annotations

import mmap
import os
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["MemoryEntry", "SearchResult", "EntryList", "StringColumn", "EntryTable", "new_entry_id", "new_entry_ids",
           "take_rows", "is_mapped"]


def new_entry_id() -> str:
    """A fresh stable entry id (32 hex characters)."""
    return uuid.uuid4().hex


_HEX = np.frombuffer(b"0123456789abcdef", np.uint8)


def new_entry_ids(n: int) -> StringColumn:
    """``n`` fresh ids in the form of :func:`new_entry_id` (random UUID version 4 as 32 hex characters), made
    as one byte matrix: 1e7 of them in about a second instead of ~50 s of ``uuid.uuid4()`` calls."""
    raw = np.frombuffer(os.urandom(16 * n), np.uint8).reshape(n, 16).copy()
    raw[:, 6] = (raw[:, 6] & 0x0F) | 0x40  # version 4
    raw[:, 8] = (raw[:, 8] & 0x3F) | 0x80  # RFC 4122 variant
    hexed = np.empty((n, 32), np.uint8)
    hexed[:, 0::2] = _HEX[raw >> 4]
    hexed[:, 1::2] = _HEX[raw & 0x0F]
    return StringColumn(hexed.reshape(-1), np.arange(n + 1, dtype=np.int64) * 32)


@dataclass(eq=False)
class MemoryEntry:
    """One long-term memory ``M_i = (z_i, g_i, s_i, a_i)`` (Sec. 3.1) plus bookkeeping.

    ``z`` is a Lorentz point ``[n+1]`` (time coordinate first); ``actions`` the action chunk
    ``[H, action_dim]``. ``count`` is how many near-duplicates consolidation merged into this entry (1 for
    a fresh one); ``hits`` how often retrieval returned it.
    """

    z: Tensor
    instruction: str = ""
    subgoal: str = ""
    actions: Tensor = field(default_factory=lambda: torch.zeros(0, 0))
    episode_id: str = ""
    step: int = 0
    source: str = ""
    id: str = field(default_factory=new_entry_id)
    created: float = field(default_factory=time.time)
    hits: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        self.z = torch.as_tensor(self.z, dtype=torch.float32)
        self.actions = torch.as_tensor(self.actions, dtype=torch.float32)
        if self.z.dim() != 1 or self.z.shape[0] < 2:
            raise ValueError(f"MemoryEntry.z must be a 1-d Lorentz vector [n+1], got shape {tuple(self.z.shape)}")
        if self.actions.dim() == 1:
            self.actions = self.actions.unsqueeze(0)
        if self.actions.dim() != 2:
            raise ValueError(
                f"MemoryEntry.actions must be an action chunk [H, action_dim], got shape {tuple(self.actions.shape)}"
            )
        if not isinstance(self.id, str) or not self.id:
            raise ValueError("MemoryEntry.id must be a non-empty string")
        if int(self.count) < 1:
            raise ValueError(f"MemoryEntry.count must be >= 1, got {self.count}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MemoryEntry):
            return NotImplemented
        return (
            (self.id, self.instruction, self.subgoal, self.episode_id, self.step, self.source, self.count)
            == (other.id, other.instruction, other.subgoal, other.episode_id, other.step, other.source, other.count)
            and torch.equal(self.z, other.z)
            and torch.equal(self.actions, other.actions)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable record


def _as_tensor(a: Tensor | np.ndarray | None) -> Tensor | None:
    """A float32 tensor of ``a`` (no copy where ``a`` is already a writable C-contiguous float32 array)."""
    if a is None or isinstance(a, Tensor):
        return a
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not a.flags.writeable:  # torch.from_numpy warns on read-only memory: hand it a copy
        a = a.copy()
    return torch.from_numpy(a)


class SearchResult:
    """What every retriever's ``search(query, k)`` returns, always batched (as FAISS's ``search``): a single
    query ``[n+1]`` is a batch of one.

    For ``B`` queries: ``entries`` a list of ``B`` :class:`EntryList` (best first), ``scores [B, k']``
    (similarity in (0, 1], higher is better; a float32 tensor), ``trace`` a list of ``B`` dicts (the cone
    tree lists its visited nodes per depth), ``vectors [B, k', n+1]`` the stored ``z`` of the hits as a float32
    tensor (so callers need not stack ``entries``), or None where a retriever cannot give them.
    ``k' = min(k, N)`` for every query. ``entries, scores, trace = result[:3]``, unpacking into four names,
    and attribute access all work.

    ``scores`` and ``vectors`` may be given as numpy arrays: each becomes a tensor when first read. A
    control-loop search whose caller reads only ``entries`` (the retrieval benchmark, an id lookup) then
    never pays for two tensor constructions (~8 us of a ~130 us search at 1e5 memories, BENCHMARKS.md).
    """

    __slots__ = ("entries", "trace", "_scores", "_vectors")

    def __init__(self, entries: list[EntryList], scores: Tensor | np.ndarray, trace: list[dict],
                 vectors: Tensor | np.ndarray | None = None) -> None:
        self.entries = entries
        self.trace = trace
        self._scores = scores
        self._vectors = vectors

    @property
    def scores(self) -> Tensor:
        s = self._scores
        if not isinstance(s, Tensor):
            s = self._scores = _as_tensor(s)
        return s

    @property
    def vectors(self) -> Tensor | None:
        v = self._vectors
        if v is not None and not isinstance(v, Tensor):
            v = self._vectors = _as_tensor(v)
        return v

    def __iter__(self) -> Iterator[Any]:
        return iter((self.entries, self.scores, self.trace, self.vectors))

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int | slice) -> Any:
        return tuple(self)[i]

    def __repr__(self) -> str:
        return (f"SearchResult(entries={self.entries!r}, scores={self.scores!r}, trace={self.trace!r}, "
                f"vectors={self.vectors!r})")

    def __reduce__(self) -> tuple:
        return SearchResult, tuple(self)

    @classmethod
    def stack(cls, entries: list[EntryList], scores: list[np.ndarray], trace: list[dict],
              vectors: list[np.ndarray], dim: int) -> SearchResult:
        """Assemble a result from per-query hits: ``scores[b] [k']``, ``vectors[b] [k', n+1]`` (every query
        has the same ``k'``); ``dim`` is ``n+1`` (the shape of an empty batch)."""
        if len(scores) == 1:  # the control-loop case: no copies
            sc, vec = scores[0][None], vectors[0][None]
        elif scores:
            sc, vec = np.stack(scores), np.stack(vectors)
        else:
            sc, vec = np.zeros((0, 0)), np.zeros((0, 0, dim), np.float32)
        return cls(entries, sc, trace, vec)


class EntryList(Sequence):
    """The hits of one search: a read-only list of :class:`MemoryEntry`, each built on first access.

    A control-loop search usually needs only ``SearchResult.vectors``; building ``k`` entry objects (strings,
    action tensors) would cost more than the search itself, so it happens on demand. Compares equal to a
    list of the same entries; ``list(result.entries)`` materialises all of them.
    """

    __slots__ = ("_table", "_rows", "_cache")

    def __init__(self, table: EntryTable, rows: np.ndarray) -> None:
        self._table = table
        self._rows = np.asarray(rows, dtype=np.int64)
        self._cache: dict[int, MemoryEntry] = {}

    def __len__(self) -> int:
        return int(self._rows.size)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError("entry index out of range")
        e = self._cache.get(i)
        if e is None:
            e = self._cache[i] = self._table.entry(int(self._rows[i]))
        return e

    def __iter__(self) -> Iterator[MemoryEntry]:
        return (self[i] for i in range(len(self)))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (EntryList, list, tuple)):
            return len(self) == len(other) and all(a is b or a == b for a, b in zip(self, other, strict=True))
        return NotImplemented

    def __repr__(self) -> str:
        return f"EntryList({len(self)} entries)"

    @property
    def table(self) -> EntryTable:
        """The table the hits are rows of."""
        return self._table

    @property
    def rows(self) -> np.ndarray:
        """The hits' rows in :attr:`table` (read-only), best first."""
        view = self._rows.view()
        view.flags.writeable = False
        return view

    @property
    def ids(self) -> list[str]:
        """The hits' ids without building the entries."""
        return [self._table.ids[int(r)] for r in self._rows]


class StringColumn:
    """Many strings as one UTF-8 byte buffer plus offsets (decoded one at a time, on demand)."""

    __slots__ = ("blob", "offsets")

    def __init__(self, blob: np.ndarray, offsets: np.ndarray) -> None:
        self.blob = np.ascontiguousarray(blob, dtype=np.uint8)
        self.offsets = np.ascontiguousarray(offsets, dtype=np.int64)
        if self.offsets.ndim != 1 or self.offsets.size < 1 or self.offsets[0] != 0:
            raise ValueError("string column offsets must be a 1-d array starting at 0")
        if int(self.offsets[-1]) != self.blob.size:
            raise ValueError("string column offsets do not match its byte buffer")

    @classmethod
    def from_list(cls, strings: Iterable[str]) -> StringColumn:
        encoded = [s.encode("utf-8") for s in strings]
        offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
        if encoded:
            np.cumsum([len(b) for b in encoded], out=offsets[1:])
        blob = np.frombuffer(b"".join(encoded), dtype=np.uint8).copy()
        return cls(blob, offsets)

    def __len__(self) -> int:
        return self.offsets.size - 1

    def __getitem__(self, i: int) -> str:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.blob[a:b].tobytes().decode("utf-8")

    def to_list(self) -> list[str]:
        raw = self.blob.tobytes()
        off = self.offsets.tolist()
        return [raw[off[i] : off[i + 1]].decode("utf-8") for i in range(len(off) - 1)]

    def _width(self) -> int | None:
        """The byte length every row has, or None when they differ (or the column is empty)."""
        if len(self) == 0:
            return None
        width = int(self.offsets[1])
        return width if self.blob.size == len(self) * width and bool((np.diff(self.offsets) == width).all()) \
            else None

    def uniform(self) -> str | None:
        """The one string every row holds (``""`` for an empty column), or None when they differ."""
        n = len(self)
        if n == 0:
            return ""
        width = self._width()
        if width is None:
            return None
        if width and not bool((self.blob.reshape(n, width) == self.blob[:width]).all()):
            return None
        return self[0]

    def take(self, idx: np.ndarray) -> StringColumn:
        """Rows ``idx`` as a new column (vectorised byte gather, no per-string Python work; strings of one
        width, such as entry ids, are gathered as the rows of a byte matrix, without an index per byte)."""
        idx = np.asarray(idx, dtype=np.int64)
        width = self._width() if idx.size else None
        if width:  # numpy's own IndexError names an index out of range
            blob = self.blob.reshape(len(self), width)[idx].reshape(-1)
            return StringColumn(blob, np.arange(idx.size + 1, dtype=np.int64) * width)
        starts = self.offsets[idx]
        lens = self.offsets[idx + 1] - starts
        new_off = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(lens, out=new_off[1:])
        total = int(new_off[-1])
        if total == 0:
            return StringColumn(np.zeros(0, np.uint8), new_off)
        gather = np.repeat(starts - new_off[:-1], lens) + np.arange(total, dtype=np.int64)
        return StringColumn(self.blob[gather], new_off)

    @staticmethod
    def concat(cols: Sequence[StringColumn]) -> StringColumn:
        blobs = [c.blob for c in cols]
        parts = [np.zeros(1, np.int64)]
        base = 0
        for c in cols:
            parts.append(c.offsets[1:] + base)
            base += c.blob.size
        return StringColumn(np.concatenate(blobs) if blobs else np.zeros(0, np.uint8), np.concatenate(parts))


try:  # a compiled row gather (the numpy fallback gives the same rows)
    from ._build_nb import gather_rows as _gather_rows_nb
except ImportError:  # pragma: no cover - numba is an optional extra
    _gather_rows_nb = None


def _gather(src: np.ndarray, idx: np.ndarray, out: np.ndarray) -> None:
    if _gather_rows_nb is not None and src.dtype == out.dtype and src.flags.c_contiguous \
            and out.flags.c_contiguous:
        _gather_rows_nb(src, idx, out)
    else:
        np.take(src, idx, axis=0, out=out)


# the rows a memory-mapped gather reads at once: 256k rows of 513 float32 are 0.5 GB
_MAPPED_CHUNK = 1 << 18


def is_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` is (a view of) a memory-mapped file (``np.ascontiguousarray`` of a memmap is a plain
    ndarray whose ``base`` is the map)."""
    b: Any = a
    while b is not None:
        if isinstance(b, np.memmap | mmap.mmap):
            return True
        b = getattr(b, "base", None)
    return False


def take_rows(src: np.ndarray, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[:] = src[idx]`` for the rows of 2-d ``src``; returns ``out``.

    A memory-mapped ``src`` (a tree too big for memory, :func:`~echo_vla.memory.builder.build_layout_partitioned`)
    is read in windows: for each chunk of ``idx`` whose rows lie within a few chunks' span of ``src``, that
    span is read once, in order, and the rows are gathered from the copy, instead of one page fault (a random
    read from disk) per row."""
    idx = np.asarray(idx, np.int64)
    if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= src.shape[0]):
        raise IndexError(f"row indices must lie in [0, {src.shape[0]}), got [{int(idx.min())}, {int(idx.max())}]")
    if idx.size <= _MAPPED_CHUNK or not is_mapped(src):
        _gather(src, idx, out)
        return out
    for a in range(0, idx.size, _MAPPED_CHUNK):
        part = idx[a: a + _MAPPED_CHUNK]
        lo, hi = int(part.min()), int(part.max()) + 1
        if hi - lo <= 8 * _MAPPED_CHUNK:
            _gather(np.array(src[lo:hi]), part - lo, out[a: a + part.size])
        else:
            _gather(src, part, out[a: a + part.size])
    return out


_STRING_FIELDS = ("ids", "instruction", "subgoal", "episode_id", "source")
_NUMERIC_FIELDS = {"step": np.int64, "created": np.float64, "hits": np.int64, "count": np.int64}


class EntryTable:
    """Columnar storage of ``N`` entries: ``z [N, n+1] float32`` and one flat column per field.

    Action chunks of any shape are stored flat (``actions``) with ``action_offsets [N+1]`` and
    ``action_shapes [N, 2]``. ``entry(i)`` builds the :class:`MemoryEntry` of row ``i``.
    """

    def __init__(
        self,
        z: np.ndarray,
        ids: StringColumn,
        instruction: StringColumn,
        subgoal: StringColumn,
        episode_id: StringColumn,
        source: StringColumn,
        step: np.ndarray,
        created: np.ndarray,
        hits: np.ndarray,
        count: np.ndarray,
        actions: np.ndarray,
        action_offsets: np.ndarray,
        action_shapes: np.ndarray,
    ) -> None:
        self.z = np.ascontiguousarray(z, dtype=np.float32)
        if self.z.ndim != 2:
            raise ValueError(f"entry table z must be [N, n+1], got shape {self.z.shape}")
        n = self.z.shape[0]
        self.ids, self.instruction, self.subgoal = ids, instruction, subgoal
        self.episode_id, self.source = episode_id, source
        self.step = np.ascontiguousarray(step, dtype=np.int64)
        self.created = np.ascontiguousarray(created, dtype=np.float64)
        self.hits = np.array(hits, dtype=np.int64)  # writable: searches count hits in place
        self.count = np.ascontiguousarray(count, dtype=np.int64)
        self.actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(-1)
        self.action_offsets = np.ascontiguousarray(action_offsets, dtype=np.int64)
        self.action_shapes = np.ascontiguousarray(action_shapes, dtype=np.int64).reshape(-1, 2)
        for name in _STRING_FIELDS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"entry table column {name!r} has {len(getattr(self, name))} rows, expected {n}")
        for name in ("step", "created", "hits", "count", "action_shapes"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"entry table column {name!r} has the wrong number of rows")
        if self.action_offsets.shape != (n + 1,) or int(self.action_offsets[-1]) != self.actions.size:
            raise ValueError("entry table action offsets do not match the action buffer")
        self._id_index: dict[str, int] | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(cls, dim: int) -> EntryTable:
        return cls.from_entries([], dim=dim)

    @classmethod
    def from_entries(cls, entries: Sequence[MemoryEntry], dim: int | None = None) -> EntryTable:
        if not entries and dim is None:
            raise ValueError("an empty entry table needs its vector dimension")
        d = int(dim if dim is not None else entries[0].z.shape[0])
        z = np.zeros((len(entries), d), dtype=np.float32)
        for i, e in enumerate(entries):
            if e.z.shape[0] != d:
                raise ValueError(f"entry {e.id} has z of dimension {e.z.shape[0]}, expected {d}")
            z[i] = e.z.detach().cpu().numpy()
        acts = [e.actions.detach().cpu().numpy().astype(np.float32, copy=False) for e in entries]
        off = np.zeros(len(entries) + 1, dtype=np.int64)
        if acts:
            np.cumsum([a.size for a in acts], out=off[1:])
        return cls(
            z=z,
            ids=StringColumn.from_list(e.id for e in entries),
            instruction=StringColumn.from_list(e.instruction for e in entries),
            subgoal=StringColumn.from_list(e.subgoal for e in entries),
            episode_id=StringColumn.from_list(e.episode_id for e in entries),
            source=StringColumn.from_list(e.source for e in entries),
            step=np.array([e.step for e in entries], dtype=np.int64),
            created=np.array([e.created for e in entries], dtype=np.float64),
            hits=np.array([e.hits for e in entries], dtype=np.int64),
            count=np.array([e.count for e in entries], dtype=np.int64),
            actions=np.concatenate([a.reshape(-1) for a in acts]) if acts else np.zeros(0, np.float32),
            action_offsets=off,
            action_shapes=np.array([a.shape for a in acts], dtype=np.int64).reshape(-1, 2),
        )

    @classmethod
    def from_arrays(
        cls,
        z: np.ndarray,
        *,
        subgoal: Sequence[str] | None = None,
        instruction: Sequence[str] | None = None,
        ids: Sequence[str] | None = None,
        source: Sequence[str] | None = None,
        episode_id: Sequence[str] | None = None,
        actions: np.ndarray | None = None,
    ) -> EntryTable:
        """A table from a ``z`` matrix and optional per-row columns (fast path for bulk builds)."""
        z = np.ascontiguousarray(z, dtype=np.float32)
        n = z.shape[0]

        def col(values: Sequence[str] | None, default: str = "") -> StringColumn:
            if values is None:
                return StringColumn(np.zeros(0, np.uint8), np.zeros(n + 1, np.int64)) if not default else \
                    StringColumn.from_list([default] * n)
            if len(values) != n:
                raise ValueError(f"a column has {len(values)} values for {n} vectors")
            return StringColumn.from_list(values)

        if actions is None:
            acts = np.zeros((n, 0, 0), np.float32)
        else:
            acts = np.asarray(actions, dtype=np.float32)
            if acts.ndim != 3 or acts.shape[0] != n:
                raise ValueError(f"actions must be [N, H, action_dim] with N={n}, got shape {acts.shape}")
        per = acts.shape[1] * acts.shape[2]
        return cls(
            z=z,
            ids=col(ids) if ids is not None else new_entry_ids(n),
            instruction=col(instruction),
            subgoal=col(subgoal),
            episode_id=col(episode_id),
            source=col(source),
            step=np.zeros(n, np.int64),
            created=np.full(n, time.time(), np.float64),
            hits=np.zeros(n, np.int64),
            count=np.ones(n, np.int64),
            actions=acts.reshape(-1),
            action_offsets=np.arange(n + 1, dtype=np.int64) * per,
            action_shapes=np.tile(np.array(acts.shape[1:], np.int64), (n, 1)),
        )

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return self.z.shape[0]

    @property
    def dim(self) -> int:
        return self.z.shape[1]

    def entry(self, i: int) -> MemoryEntry:
        i = int(i)
        a, b = int(self.action_offsets[i]), int(self.action_offsets[i + 1])
        h, w = (int(v) for v in self.action_shapes[i])
        return MemoryEntry(
            z=torch.from_numpy(self.z[i].copy()),
            instruction=self.instruction[i],
            subgoal=self.subgoal[i],
            actions=torch.from_numpy(self.actions[a:b].reshape(h, w).copy()),
            episode_id=self.episode_id[i],
            step=int(self.step[i]),
            source=self.source[i],
            id=self.ids[i],
            created=float(self.created[i]),
            hits=int(self.hits[i]),
            count=int(self.count[i]),
        )

    def entries(self) -> list[MemoryEntry]:
        return [self.entry(i) for i in range(len(self))]

    def index_of(self, entry_id: str) -> int | None:
        """Row of ``entry_id`` (the id index is built on first use)."""
        if self._id_index is None:
            self._id_index = {s: i for i, s in enumerate(self.ids.to_list())}
        return self._id_index.get(entry_id)

    # ------------------------------------------------------------------ whole-table operations
    def take(self, idx: np.ndarray, *, z_out: np.ndarray | None = None, z_filled: bool = False) -> EntryTable:
        """Rows ``idx`` as a new table; ``z_out`` (``[len(idx), dim]`` float32, not a view of ``z``) receives
        and becomes the new ``z``, for a caller with a spare buffer (fresh pages cost more than the copy) or
        a memory-mapped file. ``z_filled=True``: the caller has already written ``z[idx]`` into ``z_out``
        (a file-backed ``z`` copied in its own order), so only the other columns are gathered."""
        idx = np.asarray(idx, dtype=np.int64)
        if z_out is None:
            if z_filled:
                raise ValueError("z_filled needs the z_out the caller filled")
            z = self.z[idx]
        else:
            if z_out.shape != (idx.size, self.dim) or z_out.dtype != np.float32:
                raise ValueError(f"z_out must be float32 of shape {(idx.size, self.dim)}, got {z_out.dtype} "
                                 f"{z_out.shape}")
            if np.shares_memory(z_out, self.z):
                raise ValueError("z_out must not share memory with the table's z")
            z = z_out if z_filled else take_rows(self.z, idx, z_out)
        starts = self.action_offsets[idx]
        lens = self.action_offsets[idx + 1] - starts
        new_off = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(lens, out=new_off[1:])
        total = int(new_off[-1])
        if total:
            gather = np.repeat(starts - new_off[:-1], lens) + np.arange(total, dtype=np.int64)
            acts = self.actions[gather]
        else:
            acts = np.zeros(0, np.float32)
        return EntryTable(
            z=z,
            ids=self.ids.take(idx),
            instruction=self.instruction.take(idx),
            subgoal=self.subgoal.take(idx),
            episode_id=self.episode_id.take(idx),
            source=self.source.take(idx),
            step=self.step[idx],
            created=self.created[idx],
            hits=self.hits[idx],
            count=self.count[idx],
            actions=acts,
            action_offsets=new_off,
            action_shapes=self.action_shapes[idx],
        )

    @staticmethod
    def concat(tables: Sequence[EntryTable], *, z_out: np.ndarray | None = None) -> EntryTable:
        """The tables' rows one after the other; ``z_out`` (``[total, dim]`` float32, e.g. a memory-mapped
        file) receives the vectors chunk by chunk instead of a concatenated copy in memory."""
        if not tables:
            raise ValueError("concat needs at least one table")
        dims = {t.dim for t in tables}
        if len(dims) != 1:
            raise ValueError(f"cannot concatenate entry tables of dimensions {sorted(dims)}")
        if z_out is not None:
            total = sum(len(t) for t in tables)
            if z_out.shape != (total, tables[0].dim) or z_out.dtype != np.float32:
                raise ValueError(f"z_out must be float32 of shape {(total, tables[0].dim)}, got {z_out.dtype} "
                                 f"{z_out.shape}")
            pos = 0
            for t in tables:
                for a in range(0, len(t), _MAPPED_CHUNK):
                    block = t.z[a: a + _MAPPED_CHUNK]
                    z_out[pos: pos + len(block)] = block
                    pos += len(block)
        off_parts = [np.zeros(1, np.int64)]
        base = 0
        for t in tables:
            off_parts.append(t.action_offsets[1:] + base)
            base += t.actions.size
        return EntryTable(
            z=z_out if z_out is not None else np.concatenate([t.z for t in tables]),
            ids=StringColumn.concat([t.ids for t in tables]),
            instruction=StringColumn.concat([t.instruction for t in tables]),
            subgoal=StringColumn.concat([t.subgoal for t in tables]),
            episode_id=StringColumn.concat([t.episode_id for t in tables]),
            source=StringColumn.concat([t.source for t in tables]),
            step=np.concatenate([t.step for t in tables]),
            created=np.concatenate([t.created for t in tables]),
            hits=np.concatenate([t.hits for t in tables]),
            count=np.concatenate([t.count for t in tables]),
            actions=np.concatenate([t.actions for t in tables]),
            action_offsets=np.concatenate(off_parts),
            action_shapes=np.concatenate([t.action_shapes for t in tables]),
        )

    def to_arrays(self, prefix: str = "entry.") -> dict[str, np.ndarray]:
        """All columns as named numpy arrays (the safetensors layout of docs/memory.md)."""
        out: dict[str, np.ndarray] = {f"{prefix}z": self.z}
        for name in _STRING_FIELDS:
            c: StringColumn = getattr(self, name)
            out[f"{prefix}{name}.bytes"] = c.blob
            out[f"{prefix}{name}.offsets"] = c.offsets
        for name in _NUMERIC_FIELDS:
            out[f"{prefix}{name}"] = getattr(self, name)
        out[f"{prefix}actions"] = self.actions
        out[f"{prefix}action_offsets"] = self.action_offsets
        out[f"{prefix}action_shapes"] = self.action_shapes
        return out

    @classmethod
    def from_arrays_dict(cls, arrays: dict[str, Any], prefix: str = "entry.") -> EntryTable:
        def get(key: str) -> np.ndarray:
            if f"{prefix}{key}" not in arrays:
                raise ValueError(f"memory file is missing the array {prefix}{key!s}")
            return arrays[f"{prefix}{key}"]

        cols = {name: StringColumn(get(f"{name}.bytes"), get(f"{name}.offsets")) for name in _STRING_FIELDS}
        return cls(
            z=get("z"),
            step=get("step"),
            created=get("created"),
            hits=get("hits"),
            count=get("count"),
            actions=get("actions"),
            action_offsets=get("action_offsets"),
            action_shapes=get("action_shapes"),
            **cols,
        )
