r"""The durable memory bank: unconsolidated pool, commit/discard, consolidation, versioned tree snapshots.

On-disk format (``format_version`` 1; see docs/memory.md)::

    bank/
      bank.json              {"format": "echo-vla-memory-bank", "format_version": 1, "dim", "c", "tree_config"}
      pool.sqlite            SQLite, WAL journal, synchronous=FULL, application_id 'ECHO': the pool and the
                             committed-but-not-yet-consolidated entries, one row each (z and the action chunk
                             as float32 BLOBs with a CRC32)
      CURRENT                {"version": v, "dir": "tree-<v>", "tree_json_sha256": ...}, replaced atomically
      tree-<v>/tree.safetensors   node arrays + entry columns (z one contiguous float32 matrix)
      tree-<v>/tree.json          {"format": "echo-vla-memory-tree", "format_version": 1, "version", "sha256", ...}

Durability: ``append`` / ``commit`` / ``discard`` return after the SQLite transaction is on disk.
``consolidate`` writes a complete new snapshot directory, fsyncs it, then replaces ``CURRENT``, and only then
deletes the drained rows from SQLite; a crash anywhere leaves either the old tree plus the rows, or the new
tree (whose ``drained`` list lets ``open`` finish the interrupted clean-up). No pickle anywhere.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import shutil
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .entry import EntryTable, MemoryEntry, StringColumn
from .retrieval import ConeTreeRetriever, EuclideanKNN, HyperbolicKNN, Retriever
from .tree import ConeTree, ConeTreeConfig

__all__ = ["MemoryBank", "ConsolidationReport", "BANK_FORMAT", "TREE_FORMAT", "FORMAT_VERSION"]

BANK_FORMAT = "echo-vla-memory-bank"
TREE_FORMAT = "echo-vla-memory-tree"
FORMAT_VERSION = 1
_APP_ID = 0x4543484F  # 'ECHO'
_POOL_FILES = ("pool.sqlite", "pool.sqlite-wal", "pool.sqlite-shm", "pool.sqlite-journal")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS entries (
  seq INTEGER PRIMARY KEY AUTOINCREMENT,
  id TEXT NOT NULL UNIQUE,
  episode_id TEXT NOT NULL,
  state TEXT NOT NULL CHECK (state IN ('pool', 'committed')),
  step INTEGER NOT NULL,
  instruction TEXT NOT NULL,
  subgoal TEXT NOT NULL,
  source TEXT NOT NULL,
  created REAL NOT NULL,
  hits INTEGER NOT NULL,
  count INTEGER NOT NULL,
  z BLOB NOT NULL,
  actions BLOB NOT NULL,
  act_h INTEGER NOT NULL,
  act_w INTEGER NOT NULL,
  crc INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS entries_episode ON entries (episode_id, state);
CREATE INDEX IF NOT EXISTS entries_state ON entries (state);
"""


@dataclass
class ConsolidationReport:
    """What one :meth:`MemoryBank.consolidate` did."""

    version: int
    drained: int
    entries_before: int
    entries_after: int
    nodes: int
    depth: int
    seconds: float


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(1 << 24)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{what} not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} is not valid JSON ({path}): {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} is not a JSON object: {path}")
    return data


# safetensors dtype names (https://github.com/huggingface/safetensors, the file format's README)
_ST_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
              "I16": np.int16, "I8": np.int8, "U64": np.uint64, "U32": np.uint32, "U16": np.uint16, "U8": np.uint8,
              "BOOL": np.bool_}
# the tree file's big arrays: mapped from the file instead of read into memory
_MAPPED = frozenset({"entry.z", "codes.codes"})


_ST_NAMES = {np.dtype(v): k for k, v in _ST_DTYPES.items()}
_WRITE_BLOCK = 1 << 26  # bytes per write: big arrays are written (and hashed) from their memory in 64 MB steps


def _write_safetensors(path: Path, arrays: dict[str, np.ndarray], mapped: frozenset[str] = _MAPPED) -> tuple[str, str]:
    """Write ``arrays`` as a safetensors file (8-byte little-endian header length, a JSON header padded to 8
    bytes, then the data; arrays ordered by item size, largest first, then name, so every array starts
    aligned to its item size) without building the file in memory: a tree of 1e7 entries is ~27 GB and its
    ``z`` a memory map. Returns the SHA-256 of the whole file and that of the header and the arrays not in
    ``mapped`` (the quick check of :meth:`MemoryBank.open`, ``verify="quick"``), both computed while writing."""
    items = []
    for name in sorted(arrays, key=lambda k: (-np.dtype(arrays[k].dtype).itemsize, k)):
        a = np.asarray(arrays[name])
        if a.dtype not in _ST_NAMES:
            raise ValueError(f"array {name!r} has dtype {a.dtype}, which a safetensors file cannot hold")
        items.append((name, a))
    header, pos = {}, 0
    for name, a in items:
        header[name] = {"dtype": _ST_NAMES[a.dtype], "shape": list(a.shape), "data_offsets": [pos, pos + a.nbytes]}
        pos += a.nbytes
    hb = json.dumps(header, separators=(",", ":")).encode()
    hb += b" " * (-len(hb) % 8)
    head = len(hb).to_bytes(8, "little") + hb
    full, quick = hashlib.sha256(head), hashlib.sha256(head)
    with open(path, "wb") as f:
        f.write(head)
        for name, a in items:
            flat = a.reshape(-1) if a.flags.c_contiguous else np.ascontiguousarray(a).reshape(-1)
            raw = flat.view(np.uint8) if flat.size else np.zeros(0, np.uint8)
            for k in range(0, raw.size, _WRITE_BLOCK):
                block = memoryview(np.ascontiguousarray(raw[k: k + _WRITE_BLOCK]))
                f.write(block)
                full.update(block)
                if name not in mapped:
                    quick.update(block)
        f.flush()
        os.fsync(f.fileno())
    return full.hexdigest(), quick.hexdigest()


def _read_safetensors(path: Path, mapped: frozenset[str] = _MAPPED) -> tuple[dict[str, np.ndarray], str]:
    """The arrays of a safetensors file (8-byte little-endian header length, JSON header of ``dtype``,
    ``shape``, ``data_offsets``, then the data) and the SHA-256 of its header and the arrays read into memory
    (the quick check). Those named in ``mapped`` are copy-on-write memory maps of the file
    (``np.memmap(mode="c")``: pages are read when a search touches them and shared through the page cache,
    and a write changes only this process's copy, never the file); the rest are read into memory, in file
    order. A header that does not describe the file raises ``ValueError``."""
    size = path.stat().st_size
    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f:
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        if not 0 < n <= size - 8:
            raise ValueError(f"{path} is not a safetensors file (header length {n}, file {size} bytes)")
        hb = f.read(n)
        try:
            header = json.loads(hb)
        except ValueError:
            raise ValueError(f"{path} has an unreadable safetensors header") from None
        if not isinstance(header, dict):
            raise ValueError(f"{path} has an unreadable safetensors header")
        quick = hashlib.sha256(head + hb)
        base = 8 + n
        entries = []
        for name, info in header.items():
            if name == "__metadata__":
                continue
            try:
                dtype = np.dtype(_ST_DTYPES[info["dtype"]])
                shape = tuple(int(d) for d in info["shape"])
                a, b = (int(x) for x in info["data_offsets"])
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{path}: tensor {name!r} has an invalid header entry") from None
            count = math.prod(shape)
            if b - a != count * dtype.itemsize or a < 0 or base + b > size:
                raise ValueError(f"{path}: tensor {name!r} does not fit the file (offsets {a}..{b})")
            entries.append((a, name, dtype, shape, count))
        for a, name, dtype, shape, count in sorted(entries, key=lambda e: e[0]):
            if name in mapped and count:
                out[name] = np.memmap(path, dtype=dtype, mode="c", offset=base + a, shape=shape)
            else:
                f.seek(base + a)
                buf = bytearray(count * dtype.itemsize)
                if f.readinto(buf) != len(buf):
                    raise ValueError(f"{path}: tensor {name!r} is truncated")
                if name not in mapped:
                    quick.update(buf)
                out[name] = np.frombuffer(buf, dtype=dtype).reshape(shape)
    return out, quick.hexdigest()


def _crc(z: bytes, a: bytes) -> int:
    return zlib.crc32(a, zlib.crc32(z))


class MemoryBank:
    """Durable long-term memory (Sec. 3.2, App. B.3): pool -> commit -> consolidate -> cone tree.

    ``MemoryBank(path, dim=513)`` creates the bank when ``path`` holds none, otherwise opens it (``dim`` must
    then match). The online loop only calls :meth:`append`; :meth:`commit` / :meth:`discard` follow the
    episode's consistency check; :meth:`consolidate` (directly or through a
    :class:`~echo_vla.memory.consolidation.BackgroundConsolidator`) moves committed entries into a new tree
    version and swaps it in. Searches (:meth:`retriever`) read :attr:`tree` without locks.
    One process at a time may open a bank (an exclusive lock on ``bank/.lock``).
    """

    def __init__(self, path: str | os.PathLike, dim: int | None = None, *, c: float = 1.0,
                 config: ConeTreeConfig | None = None, create: bool = True, verify: bool | str = True,
                 new_pool: bool = False) -> None:
        if verify not in (True, False, "full", "quick"):
            raise ValueError(f"verify must be True, False, 'full' or 'quick', got {verify!r}")
        verify = True if verify == "full" else verify
        self.path = Path(path)
        self._db_lock = threading.RLock()
        self._consolidate_lock = threading.Lock()
        meta_path = self.path / "bank.json"
        if not meta_path.exists():
            if not create:
                raise ValueError(f"no memory bank at {self.path} (bank.json missing)")
            if dim is None:
                raise ValueError("creating a memory bank needs its vector dimension (dim = n+1)")
            if int(dim) < 2:
                raise ValueError(f"dim must be >= 2 (time coordinate + space), got {dim}")
            # leftovers of a creation that crashed before bank.json landed are not a foreign directory
            leftovers = {".lock", "bank.json.tmp", *_POOL_FILES}
            if self.path.exists() and any(p.name not in leftovers for p in self.path.iterdir()):
                raise ValueError(f"{self.path} exists, is not empty and holds no memory bank")
            self.path.mkdir(parents=True, exist_ok=True)
            cfg = config or ConeTreeConfig(c=c)
            if cfg.c != c:
                raise ValueError(f"config.c={cfg.c} differs from c={c}")
            self._lock_file()
            try:  # the pool first: a bank.json always has its pool, so a missing pool is never "new"
                self._open_db(create=True).close()
            except Exception:
                self._unlock()
                raise
            _atomic_write_text(meta_path, json.dumps({
                "format": BANK_FORMAT, "format_version": FORMAT_VERSION, "dim": int(dim), "c": float(c),
                "tree_config": cfg.to_dict(), "created": time.time()}, indent=1))
        else:
            self._lock_file()
        meta = _read_json(meta_path, "bank metadata")
        if meta.get("format") != BANK_FORMAT:
            self._unlock()
            raise ValueError(f"{meta_path} is not an echo-vla memory bank (format={meta.get('format')!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            self._unlock()
            raise ValueError(f"unsupported memory bank format_version {meta.get('format_version')!r} "
                             f"(this echo-vla reads {FORMAT_VERSION})")
        self.dim = int(meta["dim"])
        self.c = float(meta["c"])
        if dim is not None and int(dim) != self.dim:
            self._unlock()
            raise ValueError(f"bank at {self.path} has dim {self.dim}, not {dim}")
        self.config = config or ConeTreeConfig(**meta["tree_config"])
        self._drained_ids = StringColumn.from_list([])
        self._tree_ids: set[str] | None = None  # ids ever consolidated (built on first use)
        try:
            self._db = self._open_db(create=False, new_pool=new_pool)
            if verify:
                self._verify_pool_rows()
            self._version, self._tree = self._load_current(verify)
            self._finish_interrupted()
            self._remove_stale_snapshots()
        except Exception:
            if getattr(self, "_db", None) is not None:
                self._db.close()
            self._unlock()
            raise
        self._closed = False

    # ------------------------------------------------------------------ open / create / close
    @classmethod
    def open(cls, path: str | os.PathLike, *, verify: bool | str = True, new_pool: bool = False) -> MemoryBank:
        """Open an existing bank (refuses a missing, foreign, corrupt or newer-format one).

        ``verify=True`` (or ``"full"``) checks the tree file's SHA-256 and every pool row's CRC;
        ``verify="quick"`` hashes only what is read into memory -- the file's header and every array but the
        memory-mapped ``entry.z`` and ``codes.codes`` (whose sizes the header fixes) -- so a bank of 1e7
        entries opens in seconds instead of hashing 27 GB; ``verify=False`` checks neither.

        A bank whose ``pool.sqlite`` is gone is refused too; ``new_pool=True`` is the explicit way to go on
        with the consolidated tree and an empty pool (the lost pool's entries stay lost).
        """
        return cls(path, create=False, verify=verify, new_pool=new_pool)

    @classmethod
    def create(cls, path: str | os.PathLike, dim: int, *, c: float = 1.0,
               config: ConeTreeConfig | None = None) -> MemoryBank:
        if (Path(path) / "bank.json").exists():
            raise ValueError(f"a memory bank already exists at {path}")
        return cls(path, dim, c=c, config=config)

    @classmethod
    def from_tree(cls, path: str | os.PathLike, tree: ConeTree) -> MemoryBank:
        """Create a bank at ``path`` whose first version is the prebuilt ``tree`` (offline builds)."""
        bank = cls.create(path, tree.dim, c=tree.c, config=tree.config)
        with bank._consolidate_lock:
            bank._write_snapshot(tree, 1, [])
            bank._swap(tree, 1, [])
            with bank._db_lock:
                bank._meta_set("applied_version", "1")
        return bank

    def _lock_file(self) -> None:
        self._lockf = open(self.path / ".lock", "a+")  # noqa: SIM115 - held for the bank's lifetime
        try:
            fcntl.flock(self._lockf.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lockf.close()
            raise ValueError(f"memory bank {self.path} is open in another process") from None

    def _unlock(self) -> None:
        lf = getattr(self, "_lockf", None)
        if lf is not None and not lf.closed:
            fcntl.flock(lf.fileno(), fcntl.LOCK_UN)
            lf.close()

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        with self._consolidate_lock, self._db_lock:
            self._db.close()
            self._closed = True
            self._unlock()

    def __enter__(self) -> MemoryBank:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _missing_pool(self, db_path: Path) -> ValueError:
        try:
            version = f"tree version {int(_read_json(self.path / 'CURRENT', 'tree pointer CURRENT')['version'])}"
        except (ValueError, KeyError, TypeError):
            version = "no consolidated tree yet"
        return ValueError(
            f"{db_path} is missing: this bank's pool (entries not yet consolidated: pending and committed ones) "
            f"is gone, and it is never recreated silently. Restore pool.sqlite (with pool.sqlite-wal, if it had "
            f"one) from a backup and open the bank again; or, to go on with the consolidated tree only ({version}) "
            f"and an empty pool, accepting that the pool's entries are lost, run: echo-vla memory new-pool "
            f"{self.path}  (Python: MemoryBank.open(path, new_pool=True))")

    def _open_db(self, create: bool, new_pool: bool = False) -> sqlite3.Connection:
        db_path = self.path / "pool.sqlite"
        fresh = not db_path.exists()
        if create and not fresh and db_path.stat().st_size == 0:
            fresh = True  # a creation killed between connect and its first write leaves an empty file
        if fresh and not (create or new_pool):
            raise self._missing_pool(db_path)
        if fresh and new_pool:
            # a WAL left without its database must not be replayed into the new one; keep it, aside
            for extra in ("pool.sqlite-wal", "pool.sqlite-shm"):
                if (self.path / extra).exists():
                    os.replace(self.path / extra, self.path / f"{extra}.orphaned-{int(time.time())}")
        db = sqlite3.connect(db_path, check_same_thread=False, isolation_level=None, timeout=30.0)
        try:
            if fresh:
                db.execute(f"PRAGMA application_id = {_APP_ID}")
            else:
                try:
                    app = db.execute("PRAGMA application_id").fetchone()[0]
                except sqlite3.DatabaseError as exc:
                    raise ValueError(f"{db_path} is not a valid SQLite database: {exc}") from None
                if app != _APP_ID:
                    raise ValueError(f"{db_path} is not an echo-vla memory pool (application_id {app:#x})")
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = FULL")
            db.executescript(_SCHEMA)
            check = db.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise ValueError(f"{db_path} failed SQLite's integrity check: {check}")
            if create and not fresh and db.execute("SELECT COUNT(*) FROM entries").fetchone()[0]:
                raise ValueError(f"{db_path} holds entries but {self.path} has no bank.json: not a new bank")
        except sqlite3.DatabaseError as exc:
            db.close()
            raise ValueError(f"{db_path} is not a valid SQLite database: {exc}") from None
        except Exception:
            db.close()
            raise
        return db

    def _verify_pool_rows(self) -> None:
        """Check every pool row's CRC (and blob sizes) now, so a corrupt row is refused at open instead of
        failing every later consolidation."""
        db_path = self.path / "pool.sqlite"
        with self._db_lock:
            rows = self._db.execute("SELECT id, episode_id, state, z, actions, act_h, act_w, crc FROM entries")
            bad = next(((r, p) for r in rows if (p := self._row_problem(r)) is not None), None)
        if bad is not None:
            (eid, ep, state, *_), problem = bad
            raise ValueError(
                f"pool entry {eid!r} (episode {ep!r}, {state}) in {db_path} is corrupt: {problem}. Nothing was "
                f"changed. Restore pool.sqlite from a backup, or drop that one entry and open again: sqlite3 "
                f"{db_path} \"DELETE FROM entries WHERE id = '{eid}'\"")

    def _row_problem(self, row: tuple) -> str | None:
        eid, ep, state, zb, ab, h, w, crc = row
        if _crc(zb, ab) != crc:
            return "its CRC does not match its stored vector and actions"
        if len(zb) != 4 * self.dim or len(ab) != 4 * h * w:
            return f"its blobs have {len(zb)} and {len(ab)} bytes, expected {4 * self.dim} and {4 * h * w}"
        return None

    # ------------------------------------------------------------------ snapshots
    def _load_current(self, verify: bool | str) -> tuple[int, ConeTree]:
        cur = self.path / "CURRENT"
        if not cur.exists():
            return 0, ConeTree.empty(self.dim, self.config)
        pointer = _read_json(cur, "tree pointer CURRENT")
        try:
            version, dirname = int(pointer["version"]), str(pointer["dir"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{cur} is not a valid tree pointer") from None
        return version, self._load_snapshot(self.path / dirname, version, pointer.get("tree_json_sha256"), verify)

    def _load_snapshot(self, d: Path, version: int, json_sha: str | None, verify: bool | str) -> ConeTree:
        tj = d / "tree.json"
        if json_sha is not None and tj.exists() and hashlib.sha256(tj.read_bytes()).hexdigest() != json_sha:
            raise ValueError(f"{tj} does not match the checksum recorded in CURRENT")
        info = _read_json(tj, "tree snapshot metadata")
        if info.get("format") != TREE_FORMAT:
            raise ValueError(f"{tj} is not an echo-vla memory tree (format={info.get('format')!r})")
        if info.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"unsupported memory tree format_version {info.get('format_version')!r}")
        if int(info.get("version", -1)) != version:
            raise ValueError(f"{tj} holds version {info.get('version')}, CURRENT points at {version}")
        if int(info.get("dim", -1)) != self.dim:
            raise ValueError(f"{tj} has dim {info.get('dim')}, the bank {self.dim}")
        arr_path = d / "tree.safetensors"
        if not arr_path.exists():
            raise ValueError(f"tree arrays missing: {arr_path}")
        if arr_path.stat().st_size != int(info.get("bytes", -1)):
            raise ValueError(f"{arr_path} has the wrong size (truncated or replaced)")
        # older snapshots (no sha256_unmapped), or ones whose mapped arrays differ from this version's: hashed whole
        quick = verify == "quick" and "sha256_unmapped" in info and info.get("mapped") == sorted(_MAPPED)
        if verify and not quick and _sha256_file(arr_path) != info.get("sha256"):
            raise ValueError(f"{arr_path} is corrupt: its SHA-256 does not match tree.json")
        arrays, digest = _read_safetensors(arr_path)
        if quick and digest != info["sha256_unmapped"]:
            raise ValueError(f"{arr_path} is corrupt: the SHA-256 of its header and small arrays does not match "
                             "tree.json")
        config = ConeTreeConfig(**info["config"])
        tree = ConeTree.from_arrays(arrays, config)
        self._drained_ids = StringColumn(arrays["drained.ids.bytes"], arrays["drained.ids.offsets"]) \
            if "drained.ids.bytes" in arrays else StringColumn.from_list([])
        return tree

    def _write_snapshot(self, tree: ConeTree, version: int, drained_ids: Sequence[str]) -> None:
        name = f"tree-{version:06d}"
        final = self.path / name
        tmp = self.path / (name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        arrays = tree.to_arrays()
        dcol = StringColumn.from_list(drained_ids)
        arrays["drained.ids.bytes"] = dcol.blob
        arrays["drained.ids.offsets"] = dcol.offsets
        arr_path = tmp / "tree.safetensors"
        sha, sha_unmapped = _write_safetensors(arr_path, arrays)
        info = {
            "format": TREE_FORMAT, "format_version": FORMAT_VERSION, "version": version, "dim": self.dim,
            "c": self.c, "config": tree.config.to_dict(), "num_entries": len(tree), "num_nodes": tree.num_nodes,
            "drained": len(drained_ids), "bytes": arr_path.stat().st_size, "sha256": sha,
            "sha256_unmapped": sha_unmapped, "mapped": sorted(_MAPPED), "written": time.time(),
        }
        text = json.dumps(info, indent=1)
        _atomic_write_text(tmp / "tree.json", text)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(self.path)
        _atomic_write_text(self.path / "CURRENT", json.dumps({
            "version": version, "dir": name, "tree_json_sha256": hashlib.sha256(text.encode()).hexdigest()}))

    def _finish_interrupted(self) -> None:
        """A crash after CURRENT moved but before the drained rows left SQLite: delete them now."""
        applied = int(self._meta_get("applied_version", "0"))
        if applied > self._version:
            raise ValueError(f"{self.path}: pool records tree version {applied} but CURRENT is {self._version}")
        if applied < self._version:
            ids = self._drained_ids.to_list()
            with self._db_lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    for a in range(0, len(ids), 500):
                        chunk = ids[a: a + 500]
                        self._db.execute(f"DELETE FROM entries WHERE state = 'committed' AND id IN "
                                         f"({','.join('?' * len(chunk))})", chunk)
                    self._meta_set("applied_version", str(self._version))
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise

    def _remove_stale_snapshots(self) -> None:
        keep = f"tree-{self._version:06d}"
        for p in self.path.glob("tree-*"):
            if p.is_dir() and p.name != keep:
                shutil.rmtree(p, ignore_errors=True)

    def _meta_get(self, key: str, default: str) -> str:
        with self._db_lock:
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else default

    def _meta_set(self, key: str, value: str) -> None:
        self._db.execute("INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = "
                         "excluded.value", (key, value))

    # ------------------------------------------------------------------ state
    @property
    def tree(self) -> ConeTree:
        """The current (immutable) tree version; replaced atomically by :meth:`consolidate`."""
        return self._tree

    @property
    def version(self) -> int:
        return self._version

    def __len__(self) -> int:
        return len(self._tree)

    def _check_open(self) -> None:
        if getattr(self, "_closed", True):
            raise ValueError("the memory bank is closed")

    def counts(self) -> dict[str, int]:
        """Entries per state: ``pool``, ``committed`` (awaiting consolidation) and ``tree``."""
        self._check_open()
        with self._db_lock:
            rows = dict(self._db.execute("SELECT state, COUNT(*) FROM entries GROUP BY state").fetchall())
        return {"pool": int(rows.get("pool", 0)), "committed": int(rows.get("committed", 0)),
                "tree": len(self._tree)}

    def pending(self) -> int:
        """Committed entries waiting for consolidation."""
        return self.counts()["committed"]

    # ------------------------------------------------------------------ online writes
    def _ids_in_tree(self) -> set[str]:
        ids = self._tree_ids
        if ids is None:
            ids = self._tree_ids = set(self._tree.table.ids.to_list())
        return ids

    def _swap(self, tree: ConeTree, version: int, added_ids: Sequence[str]) -> None:
        """Make ``tree`` the current version (readers pick it up with their next search)."""
        if self._tree_ids is not None:
            ids = self._tree_ids | set(added_ids)  # a new set: appends may be reading the old one
        else:
            ids = None
        self._tree, self._version, self._tree_ids = tree, version, ids

    def _validate(self, e: MemoryEntry) -> tuple:
        if not isinstance(e, MemoryEntry):
            raise ValueError(f"append expects a MemoryEntry, got {type(e).__name__}")
        z = e.z.detach().cpu().numpy().astype(np.float64)
        if z.shape != (self.dim,):
            raise ValueError(f"entry {e.id}: z has shape {z.shape}, the bank stores ({self.dim},)")
        if not np.isfinite(z).all():
            raise ValueError(f"entry {e.id}: z contains NaN or Inf")
        x0 = math.sqrt(1.0 / self.c + float(z[1:] @ z[1:]))
        if z[0] <= 0 or abs(z[0] - x0) > 1e-3 * x0:
            raise ValueError(f"entry {e.id}: z is not on the Lorentz manifold (x0={z[0]:.6g}, expected "
                             f"{x0:.6g}); map vectors with geometry.expmap0 or project them first")
        z[0] = x0
        acts = e.actions.detach().cpu().numpy().astype(np.float32)
        if not np.isfinite(acts).all():
            raise ValueError(f"entry {e.id}: actions contain NaN or Inf")
        if not e.episode_id:
            raise ValueError(f"entry {e.id}: episode_id is empty (commit/discard work per episode)")
        if e.id in self._ids_in_tree():
            raise ValueError(f"entry id {e.id!r} is already in the memory tree")
        zb, ab = z.astype(np.float32).tobytes(), acts.tobytes()
        return (e.id, e.episode_id, "pool", int(e.step), e.instruction, e.subgoal, e.source, float(e.created),
                int(e.hits), int(e.count), zb, ab, int(acts.shape[0]), int(acts.shape[1]), _crc(zb, ab))

    def append(self, entry: MemoryEntry) -> str:
        """Add one entry to the unconsolidated pool; durable when this returns. Returns its id."""
        return self.append_many([entry])[0]

    def append_many(self, entries: Iterable[MemoryEntry]) -> list[str]:
        """Add entries to the pool in one transaction (all or none); durable when this returns."""
        self._check_open()
        rows = [self._validate(e) for e in entries]
        ids = [r[0] for r in rows]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate ids within one append")
        with self._db_lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.executemany(
                    "INSERT INTO entries (id, episode_id, state, step, instruction, subgoal, source, created, "
                    "hits, count, z, actions, act_h, act_w, crc) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
                self._db.execute("COMMIT")
            except sqlite3.IntegrityError as exc:
                self._db.execute("ROLLBACK")
                raise ValueError(f"entry id already stored in the pool: {exc}") from None
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
        return ids

    def commit(self, episode_id: str) -> int:
        """The episode passed its consistency check: its pool entries become eligible for the tree.
        Returns how many entries were committed."""
        self._check_open()
        with self._db_lock:
            cur = self._db.execute("UPDATE entries SET state = 'committed' WHERE episode_id = ? AND state = 'pool'",
                                   (episode_id,))
        return cur.rowcount

    def discard(self, episode_id: str) -> int:
        """The episode failed its check: delete its pool entries (they never reach the tree).
        Refuses an episode that was already committed."""
        self._check_open()
        with self._db_lock:
            n_comm = self._db.execute("SELECT COUNT(*) FROM entries WHERE episode_id = ? AND state = 'committed'",
                                      (episode_id,)).fetchone()[0]
            if n_comm:
                raise ValueError(f"episode {episode_id!r} is already committed ({n_comm} entries); cannot discard")
            cur = self._db.execute("DELETE FROM entries WHERE episode_id = ? AND state = 'pool'", (episode_id,))
        return cur.rowcount

    def _rows_to_table(self, rows: list[tuple]) -> EntryTable:
        entries = []
        for (eid, ep, step, instr, sub, src, created, hits, count, zb, ab, h, w, crc) in rows:
            if _crc(zb, ab) != crc:
                raise ValueError(f"pool entry {eid} is corrupt (CRC mismatch)")
            entries.append(MemoryEntry(
                z=np.frombuffer(zb, dtype=np.float32).copy(),
                actions=np.frombuffer(ab, dtype=np.float32).reshape(h, w).copy(),
                instruction=instr, subgoal=sub, episode_id=ep, step=step, source=src, id=eid, created=created,
                hits=hits, count=count))
        return EntryTable.from_entries(entries, dim=self.dim)

    _ROW_COLS = "id, episode_id, step, instruction, subgoal, source, created, hits, count, z, actions, act_h, act_w, crc"

    def pool_entries(self, state: str = "pool") -> list[MemoryEntry]:
        """Entries in the pool (``state="pool"``) or committed and awaiting consolidation."""
        if state not in ("pool", "committed"):
            raise ValueError(f"state must be 'pool' or 'committed', got {state!r}")
        self._check_open()
        with self._db_lock:
            rows = self._db.execute(f"SELECT {self._ROW_COLS} FROM entries WHERE state = ? ORDER BY seq",
                                    (state,)).fetchall()
        return self._rows_to_table(rows).entries()

    def get(self, entry_id: str) -> MemoryEntry | None:
        """The entry with this id, from the tree or the pool, or None."""
        i = self._tree.table.index_of(entry_id)
        if i is not None:
            return self._tree.table.entry(i)
        with self._db_lock:
            rows = self._db.execute(f"SELECT {self._ROW_COLS} FROM entries WHERE id = ?", (entry_id,)).fetchall()
        return self._rows_to_table(rows).entry(0) if rows else None

    # ------------------------------------------------------------------ consolidation
    def consolidate(self, *, workdir: str | os.PathLike | None = None, part_rows: int = 1 << 20,
                    progress: Callable[[str], None] | None = None) -> ConsolidationReport:
        """Drain committed entries into a new tree version (App. B.3) and swap it in.

        Readers keep using the old version until the swap; a crash before ``CURRENT`` moves leaves the old
        tree and every committed row intact. In memory this holds two copies of the tree's ``z``, and a tree
        that would not fit is refused (``ValueError``, nothing changed); ``workdir`` consolidates out of core
        instead (:meth:`ConeTree.consolidated_partitioned`: the tree rebuilt in partitions, up to ~3x ``z`` of
        disk there, freed when the new version is written).
        """
        self._check_open()
        t0 = time.perf_counter()
        with self._consolidate_lock:
            with self._db_lock:
                rows = self._db.execute(
                    f"SELECT {self._ROW_COLS} FROM entries WHERE state = 'committed' ORDER BY seq").fetchall()
            old = self._tree
            if not rows:
                return ConsolidationReport(self._version, 0, len(old), len(old), old.num_nodes, old.max_depth,
                                           time.perf_counter() - t0)
            new_table = self._rows_to_table(rows)
            version = self._version + 1
            drained = [r[0] for r in rows]
            if workdir is None:
                tree = old.consolidated(new_table, self.config)
                self._write_snapshot(tree, version, drained)
            else:
                tree = self._write_partitioned(
                    lambda work: old.consolidated_partitioned(new_table, self.config, workdir=work,
                                                              part_rows=part_rows, progress=progress),
                    Path(workdir), version, drained)
            self._swap(tree, version, drained)
            with self._db_lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    for a in range(0, len(drained), 500):
                        chunk = drained[a: a + 500]
                        self._db.execute(f"DELETE FROM entries WHERE state = 'committed' AND id IN "
                                         f"({','.join('?' * len(chunk))})", chunk)
                    self._meta_set("applied_version", str(version))
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
            self._remove_stale_snapshots()
            return ConsolidationReport(version, len(rows), len(old), len(tree), tree.num_nodes, tree.max_depth,
                                       time.perf_counter() - t0)

    def _write_partitioned(self, make: Callable[[Path], ConeTree], work: Path, version: int,
                           drained: Sequence[str]) -> ConeTree:
        """Build a tree out of core in ``work/echo-build`` (``make``), write it as ``version`` and return it as
        read back from the bank's own file (so that the working copy can go at once)."""
        work = work / "echo-build"
        if work.exists() and any(work.iterdir()):
            raise ValueError(f"{work} exists and is not empty: give the out-of-core build an empty directory")
        try:
            built = make(work)
            self._write_snapshot(built, version, drained)
            del built
            name = f"tree-{version:06d}"
            tree = self._load_snapshot(self.path / name, version, None, False)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return tree

    def rebuild(self, config: ConeTreeConfig | None = None, *, workdir: str | os.PathLike | None = None,
                part_rows: int = 1 << 20, progress: Callable[[str], None] | None = None) -> ConsolidationReport:
        """Rebuild the whole tree from its entries (e.g. with a new configuration) as a new version;
        ``workdir``: out of core (:meth:`ConeTree.build_partitioned`), for a tree too big for memory."""
        self._check_open()
        t0 = time.perf_counter()
        with self._consolidate_lock:
            cfg = config or self.config
            old = self._tree
            version = self._version + 1
            if workdir is None:
                tree = ConeTree.build(old.table, cfg)
                self._write_snapshot(tree, version, [])
            else:
                tree = self._write_partitioned(
                    lambda work: ConeTree.build_partitioned(old.table, cfg, workdir=work, part_rows=part_rows,
                                                            progress=progress), Path(workdir), version, [])
            self._swap(tree, version, [])
            self.config = cfg
            with self._db_lock:
                self._meta_set("applied_version", str(version))
            self._remove_stale_snapshots()
            return ConsolidationReport(version, 0, len(old), len(tree), tree.num_nodes, tree.max_depth,
                                       time.perf_counter() - t0)

    def add_to_tree(self, table: EntryTable) -> ConsolidationReport:
        """Bulk path for offline builds: consolidate ``table`` straight into the tree (no pool rows)."""
        self._check_open()
        t0 = time.perf_counter()
        with self._consolidate_lock:
            old = self._tree
            ids = table.ids.to_list()
            if len(set(ids)) != len(ids) or not self._ids_in_tree().isdisjoint(ids):
                raise ValueError("add_to_tree: duplicate entry ids")
            if table.dim != self.dim:
                raise ValueError(f"add_to_tree: table has dim {table.dim}, the bank {self.dim}")
            tree = old.consolidated(table, self.config)
            version = self._version + 1
            self._write_snapshot(tree, version, [])
            self._swap(tree, version, ids)
            with self._db_lock:
                self._meta_set("applied_version", str(version))
            self._remove_stale_snapshots()
            return ConsolidationReport(version, len(table), len(old), len(tree), tree.num_nodes, tree.max_depth,
                                       time.perf_counter() - t0)

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Persist the bank. Without ``path``: write the current tree again as a new version (this stores the
        in-memory hit counts). With a new ``path``: copy the bank there (pool via SQLite's backup API)."""
        self._check_open()
        if path is None or Path(path).resolve() == self.path.resolve():
            with self._consolidate_lock:
                version = self._version + 1
                self._write_snapshot(self._tree, version, [])
                self._version = version
                with self._db_lock:
                    self._meta_set("applied_version", str(version))
                self._remove_stale_snapshots()
            return self.path
        dest = Path(path)
        if dest.exists() and any(dest.iterdir()):
            raise ValueError(f"save target {dest} exists and is not empty")
        dest.mkdir(parents=True, exist_ok=True)
        with self._consolidate_lock:
            shutil.copyfile(self.path / "bank.json", dest / "bank.json")
            with self._db_lock:
                out = sqlite3.connect(dest / "pool.sqlite")
                try:
                    self._db.backup(out)
                    out.execute("INSERT INTO meta (key, value) VALUES ('applied_version', '1') "
                                "ON CONFLICT(key) DO UPDATE SET value = excluded.value")
                    out.commit()
                finally:
                    out.close()
            other = MemoryBank.__new__(MemoryBank)
            other.path, other.dim, other.c = dest, self.dim, self.c
            MemoryBank._write_snapshot(other, self._tree, 1, [])
        return dest

    # ------------------------------------------------------------------ retrieval
    def retriever(self, kind: str = "cone_tree", **kwargs: Any) -> Retriever:
        """A retriever over the bank's current tree: ``"cone_tree"`` (``beam_width=3``), ``"hyperbolic_knn"``,
        or ``"flat_knn"`` (Euclidean kNN on ``vectors=`` if given, else on ``logmap0(z)``)."""
        if kind == "cone_tree":
            return ConeTreeRetriever(self, **kwargs)
        if kind == "hyperbolic_knn":
            return HyperbolicKNN(self, **kwargs)
        if kind == "flat_knn":
            vectors = kwargs.pop("vectors", None)
            tree = self._tree
            if vectors is None:
                vectors = _logmap0_np(tree.z, self.c)
            return EuclideanKNN(vectors, tree, **kwargs)
        raise ValueError(f"unknown retriever kind {kind!r}; expected cone_tree, hyperbolic_knn or flat_knn")


def _logmap0_np(z: np.ndarray, c: float) -> np.ndarray:
    """Tangent vectors at the origin of many points (mirrors ``geometry.logmap0``)."""
    xs = z[:, 1:].astype(np.float64)
    r = np.maximum(np.linalg.norm(xs, axis=1, keepdims=True), 1e-12)
    sc = math.sqrt(c)
    return (np.arcsinh(sc * r) / (sc * r) * xs).astype(np.float32)
