"""MemoryBank: pool / commit / discard semantics, durability, on-disk format checks."""

import json
import sqlite3

import numpy as np
import pytest
import torch

from cli_text import words
from echo_vla import geometry as G
from echo_vla.memory import ConeTreeConfig, MemoryBank, MemoryEntry
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

DIM = 33
CFG = ConeTreeConfig(leaf_capacity=32, min_split_size=8)
Z, PATH = synthetic_memories(400, SyntheticConfig(dim=DIM), seed=0)


def entry(i, ep, **kw):
    return MemoryEntry(z=torch.from_numpy(Z[i]), instruction=f"task {PATH[i, 1]}", subgoal=f"sg {PATH[i, 2]}",
                       actions=torch.full((4, 7), float(i)), episode_id=ep, step=i, source="synthetic/x",
                       id=f"id{i}", **kw)


def test_commit_and_discard_semantics(tmp_path):
    bank = MemoryBank(tmp_path / "b", dim=DIM, config=CFG)
    bank.append_many([entry(i, "good") for i in range(0, 20)])
    bank.append_many([entry(i, "bad") for i in range(20, 30)])
    bank.append_many([entry(i, "open") for i in range(30, 35)])
    assert bank.counts() == {"pool": 35, "committed": 0, "tree": 0}
    assert bank.consolidate().drained == 0 and len(bank.tree) == 0  # nothing committed yet
    assert bank.commit("good") == 20
    assert bank.discard("bad") == 10
    assert bank.counts() == {"pool": 5, "committed": 20, "tree": 0}
    with pytest.raises(ValueError, match="already committed"):
        bank.discard("good")
    rep = bank.consolidate()
    assert rep.drained == 20 and rep.version == 1
    ids = set(bank.tree.table.ids.to_list())
    assert ids == {f"id{i}" for i in range(20)}
    assert bank.get("id25") is None  # discarded entries are gone for good
    assert bank.get("id31").episode_id == "open"  # still in the pool
    got = bank.get("id3")
    assert torch.equal(got.actions, torch.full((4, 7), 3.0)) and got.subgoal == f"sg {PATH[3, 2]}"
    bank.close()


def test_everything_survives_reopening(tmp_path):
    with MemoryBank(tmp_path / "b", dim=DIM, config=CFG) as bank:
        bank.append_many([entry(i, f"ep{i // 10}") for i in range(100)])
        for e in range(5):
            bank.commit(f"ep{e}")
        bank.consolidate()
        bank.commit("ep5")
        r = bank.retriever("cone_tree").search(torch.from_numpy(Z[0]), 3)
        assert r.entries[0][0].id == "id0"
        bank.save()  # persists the hit counts
    with MemoryBank.open(tmp_path / "b") as bank:
        assert bank.counts() == {"pool": 40, "committed": 10, "tree": 50}
        assert bank.get("id0").hits == 1
        bank.tree.check()
        bank.consolidate()
        assert sorted(bank.tree.table.ids.to_list()) == sorted(f"id{i}" for i in range(60))


def test_save_copies_the_bank(tmp_path):
    with MemoryBank(tmp_path / "b", dim=DIM, config=CFG) as bank:
        bank.append_many([entry(i, "a") for i in range(30)])
        bank.commit("a")
        bank.consolidate()
        bank.append(entry(30, "b"))
        bank.save(tmp_path / "copy")
    with MemoryBank.open(tmp_path / "copy") as c:
        assert c.counts() == {"pool": 1, "committed": 0, "tree": 30}
        c.tree.check()


def test_invalid_entries_are_refused_and_store_nothing(tmp_path):
    bank = MemoryBank(tmp_path / "b", dim=DIM, config=CFG)
    bank.append(entry(0, "a"))
    with pytest.raises(ValueError, match="shape"):
        bank.append(MemoryEntry(z=torch.zeros(5), episode_id="a"))
    off = Z[1].copy()
    off[0] *= 2.0
    with pytest.raises(ValueError, match="manifold"):
        bank.append(MemoryEntry(z=torch.from_numpy(off), episode_id="a"))
    bad = Z[2].copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        bank.append(MemoryEntry(z=torch.from_numpy(bad), episode_id="a"))
    with pytest.raises(ValueError, match="already stored"):
        bank.append(entry(0, "a"))
    with pytest.raises(ValueError, match="episode_id"):
        bank.append(MemoryEntry(z=torch.from_numpy(Z[3])))
    with pytest.raises(ValueError, match="duplicate"):
        bank.append_many([entry(5, "a"), entry(5, "a")])
    assert bank.counts()["pool"] == 1
    bank.commit("a")
    bank.consolidate()
    with pytest.raises(ValueError, match="already in the memory tree"):
        bank.append(entry(0, "a"))
    bank.close()


def test_second_process_open_is_refused(tmp_path):
    bank = MemoryBank(tmp_path / "b", dim=DIM)
    with pytest.raises(ValueError, match="open in another"):
        MemoryBank.open(tmp_path / "b")
    bank.close()
    MemoryBank.open(tmp_path / "b").close()


def _bank_with_tree(path):
    with MemoryBank(path, dim=DIM, config=CFG) as bank:
        bank.append_many([entry(i, "a") for i in range(40)])
        bank.commit("a")
        bank.consolidate()
        bank.append(entry(50, "b"))
    return path


def test_corrupt_tree_file_is_refused_and_kept(tmp_path):
    p = _bank_with_tree(tmp_path / "b")
    arr = p / "tree-000001" / "tree.safetensors"
    raw = bytearray(arr.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    arr.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="corrupt"):
        MemoryBank.open(p)
    assert arr.read_bytes() == bytes(raw)  # nothing was deleted or rewritten
    arr.write_bytes(bytes(raw[:-10]))
    with pytest.raises(ValueError, match="wrong size"):
        MemoryBank.open(p)


def test_foreign_and_future_files_are_refused(tmp_path):
    p = _bank_with_tree(tmp_path / "b")
    meta = json.loads((p / "bank.json").read_text())
    (p / "bank.json").write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(ValueError, match="format_version"):
        MemoryBank.open(p)
    (p / "bank.json").write_text(json.dumps({**meta, "format": "something-else"}))
    with pytest.raises(ValueError, match="not an echo-vla memory bank"):
        MemoryBank.open(p)
    (p / "bank.json").write_text(json.dumps(meta))
    tj = p / "tree-000001" / "tree.json"
    tj.write_text(tj.read_text().replace('"echo-vla-memory-tree"', '"other"'))
    with pytest.raises(ValueError, match="checksum|not an echo-vla memory tree"):
        MemoryBank.open(p)
    q = _bank_with_tree(tmp_path / "c")
    (q / "pool.sqlite").unlink()
    for extra in ("pool.sqlite-wal", "pool.sqlite-shm"):
        (q / extra).unlink(missing_ok=True)
    db = sqlite3.connect(q / "pool.sqlite")
    db.execute("CREATE TABLE t (x)")
    db.commit()
    db.close()
    with pytest.raises(ValueError, match="not an echo-vla memory pool"):
        MemoryBank.open(q)
    (q / "pool.sqlite").write_bytes(b"garbage" * 100)
    with pytest.raises(ValueError, match="SQLite"):
        MemoryBank.open(q)
    with pytest.raises(ValueError, match="no memory bank"):
        MemoryBank.open(tmp_path / "nothing")


def test_crash_between_swap_and_pool_cleanup_is_finished_on_open(tmp_path, monkeypatch):
    bank = MemoryBank(tmp_path / "b", dim=DIM, config=CFG)
    bank.append_many([entry(i, "a") for i in range(30)])
    bank.commit("a")

    def boom(*a, **k):
        raise RuntimeError("simulated crash after CURRENT moved")

    monkeypatch.setattr(bank, "_meta_set", boom)
    with pytest.raises(RuntimeError):
        bank.consolidate()
    bank.close()
    monkeypatch.undo()
    with MemoryBank.open(tmp_path / "b") as b2:
        assert b2.counts() == {"pool": 0, "committed": 0, "tree": 30}
        assert sorted(b2.tree.table.ids.to_list()) == sorted(f"id{i}" for i in range(30))


def test_retrievers_follow_the_current_version(tmp_path):
    with MemoryBank(tmp_path / "b", dim=DIM, config=CFG) as bank:
        r = bank.retriever("cone_tree", beam_width=2)
        knn = bank.retriever("hyperbolic_knn")
        assert len(r.search(torch.from_numpy(Z[0]), 3).entries[0]) == 0
        bank.append_many([entry(i, "a") for i in range(50)])
        bank.commit("a")
        bank.consolidate()
        q = torch.from_numpy(Z[7])
        assert r.search(q, 3).entries[0][0].id == "id7"
        assert knn.search(q, 3).entries[0][0].id == "id7"
        flat = bank.retriever("flat_knn")
        assert flat.search(G.logmap0(q), 1).entries[0][0].id == "id7"
        with pytest.raises(ValueError, match="unknown retriever"):
            bank.retriever("nope")


def test_corrupt_pool_row_is_refused(tmp_path):
    bank = MemoryBank(tmp_path / "b", dim=DIM, config=CFG)
    bank.append_many([entry(i, "a") for i in range(5)])
    bank.commit("a")
    with bank._db_lock:  # flip bytes of one stored vector behind the bank's back
        bank._db.execute("UPDATE entries SET z = ? WHERE id = 'id2'", (np.ones(DIM, np.float32).tobytes(),))
    with pytest.raises(ValueError, match="corrupt"):
        bank.consolidate()
    assert bank.counts() == {"pool": 0, "committed": 5, "tree": 0}  # nothing was lost or half-applied
    bank.close()


def _bank_with_pool(path):
    """40 entries in the tree, 50 committed awaiting consolidation, 50 in the pool."""
    _bank_with_tree(path)
    with MemoryBank.open(path) as bank:
        bank.discard("b")
        bank.append_many([entry(i, "c") for i in range(100, 150)])
        bank.commit("c")
        bank.append_many([entry(i, "d") for i in range(150, 200)])
        assert bank.counts() == {"pool": 50, "committed": 50, "tree": 40}
    return path


def test_deleted_pool_is_refused_never_recreated(tmp_path):
    """Defect 6: open silently made a new, empty pool; 50 committed and 50 pooled entries vanished."""
    p = _bank_with_pool(tmp_path / "b")
    for name in ("pool.sqlite", "pool.sqlite-wal", "pool.sqlite-shm"):
        (p / name).unlink(missing_ok=True)
    before = sorted(x.name for x in p.iterdir())
    for opener in (lambda: MemoryBank.open(p), lambda: MemoryBank(p, dim=DIM)):
        with pytest.raises(ValueError, match=r"pool.sqlite is missing.*never recreated silently.*Restore "
                                             r"pool.sqlite .* from a backup.*tree version 1.*echo-vla memory new-pool"):
            opener()
    assert sorted(x.name for x in p.iterdir()) == before  # nothing was created
    with MemoryBank.open(p, new_pool=True) as bank:  # the explicit way on, keeping the tree
        assert bank.counts() == {"pool": 0, "committed": 0, "tree": 40}
    with MemoryBank.open(p) as bank:
        assert bank.counts()["tree"] == 40


def test_a_creation_that_crashed_before_bank_json_can_be_retried(tmp_path):
    p = tmp_path / "b"
    p.mkdir()
    (p / ".lock").touch()
    db = sqlite3.connect(p / "pool.sqlite")  # the pool is created first, bank.json last
    db.execute(f"PRAGMA application_id = {0x4543484F}")
    db.commit()
    db.close()
    with MemoryBank(p, dim=DIM) as bank:
        assert bank.counts() == {"pool": 0, "committed": 0, "tree": 0}


def test_corrupt_pool_row_is_refused_at_open(tmp_path):
    """Defect 7: a bad CRC passed open and inspect, then every consolidation failed."""
    p = _bank_with_pool(tmp_path / "b")
    db = sqlite3.connect(p / "pool.sqlite")
    db.execute("UPDATE entries SET z = ? WHERE id = 'id120'", (np.ones(DIM, np.float32).tobytes(),))
    db.commit()
    db.close()
    raw = (p / "pool.sqlite").read_bytes()
    with pytest.raises(ValueError, match=r"pool entry 'id120' \(episode 'c', committed\) in .*pool.sqlite is corrupt: "
                                         r"its CRC does not match.*DELETE FROM entries WHERE id = 'id120'"):
        MemoryBank.open(p)
    assert (p / "pool.sqlite").read_bytes() == raw  # refused, not repaired behind the user's back
    db = sqlite3.connect(p / "pool.sqlite")  # the fix the message spells out
    db.execute("DELETE FROM entries WHERE id = 'id120'")
    db.commit()
    db.close()
    with MemoryBank.open(p) as bank:
        assert bank.counts() == {"pool": 50, "committed": 49, "tree": 40}
        assert bank.consolidate().drained == 49


def test_memory_cli_reports_bank_problems_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from echo_vla.cli import app

    runner = CliRunner()
    p = _bank_with_pool(tmp_path / "b")
    db = sqlite3.connect(p / "pool.sqlite")
    db.execute("UPDATE entries SET crc = crc + 1 WHERE id = 'id101'")
    db.commit()
    db.close()
    for args in (["memory", "consolidate", str(p)], ["memory", "inspect", str(p)]):
        res = runner.invoke(app, args)
        assert res.exit_code == 1 and res.exception is None or isinstance(res.exception, SystemExit)
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.output, res.output
        assert lines[0].startswith(f"echo-vla memory {args[1]}: error: pool entry 'id101'") and "corrupt" in lines[0]
    q = _bank_with_tree(tmp_path / "q")
    (q / "pool.sqlite").unlink()
    res = runner.invoke(app, ["memory", "consolidate", str(q)])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1 and "is missing" in words(res.output)
    res = runner.invoke(app, ["memory", "new-pool", str(q)])
    assert res.exit_code == 0 and "new empty pool; tree version 1 with 40 entries kept" in res.output
    res = runner.invoke(app, ["memory", "new-pool", str(q)])
    assert res.exit_code == 1 and "only replaces a missing pool" in words(res.output)


def test_leaf_codes_are_stored_with_the_tree_and_read_back(tmp_path):
    """A bank keeps the tree's int8 leaf codes (codes.*): a tree read back searches on exactly those codes
    without making them again; a file without them (older banks) or with another codes.format makes them on
    first search; codes that do not fit the tree are refused by name."""
    from safetensors.numpy import load_file

    from echo_vla.memory import ConeTree, ConeTreeRetriever, EntryTable
    from echo_vla.memory.beam import leaf_codes

    pytest.importorskip("numba")
    tree = ConeTree.build(EntryTable.from_arrays(Z, ids=[f"id{i}" for i in range(len(Z))]), CFG)
    made = tree.search_codes()
    bank = MemoryBank.from_tree(tmp_path / "b", tree)
    bank.close()
    arr = tmp_path / "b" / "tree-000001" / "tree.safetensors"
    stored = load_file(str(arr))
    assert int(stored["codes.format"][0]) == ConeTree.CODES_FORMAT
    with MemoryBank.open(tmp_path / "b") as b:
        back = b.tree
        assert back._codes is not None  # read, not made
        for k in ("codes", "scale", "slack", "x0", "leaf_mu"):
            np.testing.assert_array_equal(getattr(back._codes, k), getattr(made, k))
        fresh = leaf_codes(back.table.z, back.is_leaf, back.entry_start, back.entry_count)
        np.testing.assert_array_equal(fresh.codes, back._codes.codes)
        q = Z[:20]
        r0, r1 = ConeTreeRetriever(tree, beam_width=3, count_hits=False), ConeTreeRetriever(back, beam_width=3, count_hits=False)
        for x in q:
            np.testing.assert_array_equal(r0.search(x, 5).entries[0].rows, r1.search(x, 5).entries[0].rows)
    config = ConeTreeConfig(**json.loads((tmp_path / "b" / "tree-000001" / "tree.json").read_text())["config"])
    old = {k: v for k, v in stored.items() if not k.startswith("codes.")}  # a file from before the codes
    t_old = ConeTree.from_arrays(old, config)
    assert t_old._codes is None
    np.testing.assert_array_equal(t_old.search_codes().codes, made.codes)
    other = dict(stored, **{"codes.format": np.array([ConeTree.CODES_FORMAT + 1], np.int64)})
    assert ConeTree.from_arrays(other, config)._codes is None
    bad = dict(stored, **{"codes.scale": stored["codes.scale"][:-1]})
    with pytest.raises(ValueError, match=r"leaf codes do not match its tree: codes.scale is float32\[399\]"):
        ConeTree.from_arrays(bad, config)


def test_tree_file_is_memory_mapped_copy_on_write_and_a_bad_header_is_refused(tmp_path):
    """The opened tree's z and int8 codes are copy-on-write maps of tree.safetensors (no copy at open; a
    write stays in the process); every array equals safetensors' own reader's; a header that does not
    describe the file is refused by name even without the SHA-256 check."""
    from safetensors.numpy import load_file

    from echo_vla.memory.store import _read_safetensors

    p = _bank_with_tree(tmp_path / "b")
    arr = p / "tree-000001" / "tree.safetensors"
    ref = load_file(str(arr))
    got, _ = _read_safetensors(arr)
    assert sorted(got) == sorted(ref)
    for k, v in ref.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape, k
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    assert isinstance(got["entry.z"], np.memmap) and got["entry.z"].mode == "c"
    raw = arr.read_bytes()
    with MemoryBank.open(p) as b:
        z = b.tree.table.z
        base = z
        while not isinstance(base, np.memmap) and getattr(base, "base", None) is not None:
            base = base.base
        assert isinstance(base, np.memmap)  # the table's z is the map, not a copy
        z[0, 1] += 1.0  # copy-on-write: this process only
    assert arr.read_bytes() == raw
    n = int.from_bytes(raw[:8], "little")
    for bad in (raw[:8] + b"{" * n + raw[8 + n:], (10 ** 12).to_bytes(8, "little") + raw[8:]):
        arr.write_bytes(bad)
        with pytest.raises(ValueError, match=r"tree.safetensors (has an unreadable safetensors header|is not a "
                                             r"safetensors file)"):
            MemoryBank.open(p, verify=False)
    header = json.loads(raw[8: 8 + n])
    header["entry.z"]["data_offsets"][1] += 4  # a tensor that claims more bytes than its shape
    text = json.dumps(header, separators=(",", ":")).encode()
    assert len(text) <= n
    arr.write_bytes(raw[:8] + text + b" " * (n - len(text)) + raw[8 + n:])  # same size: only the header lies
    with pytest.raises(ValueError, match=r"tensor 'entry.z' does not fit the file"):
        MemoryBank.open(p, verify=False)
