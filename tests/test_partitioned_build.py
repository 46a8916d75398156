"""The partitioned build (a tree over more entries than fit in memory twice) and the file paths it needs:
windowed row gathers from memory maps, the streamed safetensors writer, the quick bank check (issue 17)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable, MemoryBank
from echo_vla.memory import entry as entry_mod
from echo_vla.memory.entry import StringColumn, is_mapped, take_rows
from echo_vla.memory.synthetic import synthetic_memories

CFG = ConeTreeConfig(leaf_capacity=256, min_split_size=64)


def _mapped_input(tmp_path, n, seed=0):
    z, _ = synthetic_memories(n, seed=seed)
    f = tmp_path / "input.npy"
    m = np.lib.format.open_memmap(f, mode="w+", dtype=np.float32, shape=z.shape)
    m[:] = z
    m.flush()
    del m
    return z, np.load(f, mmap_mode="r")


def _recall(tree, z, ids, q, beam):
    """recall@10 against exact Lorentz kNN (time-flipped inner product) of the input rows ``z`` (ids ``ids``)."""
    qf = q.copy()
    qf[:, 0] *= -1
    gt = np.argsort(-(z @ qf.T), axis=0, kind="stable")[:10].T
    row_of = {s: i for i, s in enumerate(ids)}
    orig = np.array([row_of[s] for s in tree.table.ids.to_list()])
    r = ConeTreeRetriever(tree, beam_width=beam, count_hits=False)
    return float(np.mean([len(set(orig[r.search(x, 10).entries[0].rows].tolist()) & set(g.tolist())) / 10
                          for x, g in zip(q, gt, strict=True)]))


def test_partitioned_build_holds_every_entry_once_in_a_mapped_file(tmp_path):
    """Every input entry (id, vector, count) is in exactly one leaf; the tree's invariants hold; its z is a
    memory map of workdir/z.npy holding the entries in leaf order; the routed copy is gone; several
    partitions were built (the top really was fitted on a sample and routed)."""
    z, zm = _mapped_input(tmp_path, 6000)
    ids = [f"e{i}" for i in range(len(z))]
    table = EntryTable.from_arrays(zm, ids=ids)
    assert is_mapped(table.z)
    said = []
    tree = ConeTree.build_partitioned(table, CFG, workdir=tmp_path / "w", part_rows=1000, progress=said.append)
    tree.check()
    assert len(tree) == 6000 and sorted(tree.table.ids.to_list()) == sorted(ids)
    row = {s: i for i, s in enumerate(ids)}
    orig = np.array([row[s] for s in tree.table.ids.to_list()])
    np.testing.assert_array_equal(tree.table.z, z[orig])
    assert is_mapped(tree.table.z)
    np.testing.assert_array_equal(np.load(tmp_path / "w" / "z.npy"), tree.table.z)
    assert not (tmp_path / "w" / "routed.f32").exists()
    parts = int(said[0].split(": ")[1].split()[0])
    assert parts >= 6, said[0]
    assert sum("built" in s and "partition" in s for s in said) == parts
    # centroids are the refreshed Lorentzian means of their subtrees (freeze), as in the in-memory build
    from echo_vla.memory.lorentz_np import centroid_from_sum

    for i in (0, 1, tree.num_nodes - 1):
        lo, hi = int(tree.sub_lo[i]), int(tree.sub_hi[i])
        want = centroid_from_sum(tree.table.z[lo:hi].astype(np.float64).sum(0), 1.0)
        np.testing.assert_allclose(tree.centroid[i], want, rtol=1e-4, atol=1e-4)
    # the int8 codes were made from the mapped z (x0 from the same pass)
    codes = tree.search_codes()
    np.testing.assert_array_equal(codes.x0, tree.table.z[:, 0])


def test_partitioned_build_finds_neighbours_as_the_in_memory_build_does(tmp_path):
    """recall@10 at small N against exact kNN: the partitioned tree (23 partitions) is within 0.02 of the
    in-memory one at beams 2 and 4 (0.966 / 0.996 vs 0.964 / 0.999 when this test was written), and above 0.95
    at beam 4."""
    z, zm = _mapped_input(tmp_path, 20000)
    q, _ = synthetic_memories(100, seed=1)
    ids = [f"e{i}" for i in range(len(z))]
    part = ConeTree.build_partitioned(EntryTable.from_arrays(zm, ids=ids), workdir=tmp_path / "w", part_rows=2048)
    mem = ConeTree.build(EntryTable.from_arrays(z, ids=ids))
    for beam in (2, 4):
        rp, rm = _recall(part, z, ids, q, beam), _recall(mem, z, ids, q, beam)
        assert rp >= rm - 0.02, (beam, rp, rm)
    assert _recall(part, z, ids, q, 4) >= 0.95


def test_partitioned_build_refuses_bad_settings_without_touching_files(tmp_path):
    z, _ = synthetic_memories(3000, seed=0)
    with pytest.raises(ValueError, match=r"part_rows \(100\) must be at least leaf_capacity \(256\)"):
        ConeTree.build_partitioned(z, CFG, workdir=tmp_path / "w", part_rows=100)
    (tmp_path / "w2").mkdir()
    (tmp_path / "w2" / "z.npy").write_bytes(b"precious")
    with pytest.raises(ValueError, match=r"z.npy exists: give a partitioned build an empty working directory"):
        ConeTree.build_partitioned(z, CFG, workdir=tmp_path / "w2", part_rows=1000)
    assert (tmp_path / "w2" / "z.npy").read_bytes() == b"precious"


def test_a_table_that_fits_one_partition_builds_one(tmp_path):
    z, _ = synthetic_memories(1500, seed=3)
    said = []
    tree = ConeTree.build_partitioned(z, CFG, workdir=tmp_path / "w", part_rows=4096, progress=said.append)
    tree.check()
    assert len(tree) == 1500 and "1 partitions" in said[0]


def test_take_rows_reads_a_memory_map_in_windows_and_gets_the_same_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(entry_mod, "_MAPPED_CHUNK", 500)
    f = tmp_path / "m.npy"
    m = np.lib.format.open_memmap(f, mode="w+", dtype=np.float32, shape=(20000, 9))
    m[:] = np.random.default_rng(0).standard_normal((20000, 9))
    m.flush()
    src = np.ascontiguousarray(np.load(f, mmap_mode="r"))
    assert is_mapped(src) and not is_mapped(np.zeros(3))
    rng = np.random.default_rng(1)
    clustered = np.concatenate([rng.permutation(np.arange(a, a + 1000)) for a in range(0, 20000, 1000)])
    scattered = rng.integers(0, 20000, 7000)
    for idx in (clustered, scattered):
        out = np.empty((idx.size, 9), np.float32)
        np.testing.assert_array_equal(take_rows(src, idx, out), np.asarray(m)[idx])
    with pytest.raises(IndexError, match=r"row indices must lie in \[0, 20000\)"):
        take_rows(src, np.array([0, 20000]), np.empty((2, 9), np.float32))


def test_string_column_take_of_one_width_matches_the_general_gather():
    same = StringColumn.from_list([f"{i:08d}" for i in range(50)])
    mixed = StringColumn.from_list([str(i) * (i % 3) for i in range(50)])
    idx = np.array([49, 0, 0, 7, 23])
    assert same.take(idx).to_list() == [f"{i:08d}" for i in idx]
    assert mixed.take(idx).to_list() == [str(i) * (i % 3) for i in idx]
    assert same.take(np.zeros(0, np.int64)).to_list() == []


def test_synthetic_memories_fill_a_given_array_with_the_same_values():
    z, path = synthetic_memories(3000, seed=5)
    out = np.empty_like(z)
    z2, path2 = synthetic_memories(3000, seed=5, out=out)
    assert z2 is out
    np.testing.assert_array_equal(z2, z)
    np.testing.assert_array_equal(path2, path)
    with pytest.raises(ValueError, match=r"out must be float32 of shape \(10, 513\)"):
        synthetic_memories(10, out=np.empty((10, 512), np.float32))


def _bank(tmp_path):
    z, _ = synthetic_memories(2000, seed=2)
    tree = ConeTree.build(EntryTable.from_arrays(z), CFG)
    MemoryBank.from_tree(tmp_path / "b", tree).close()
    d = tmp_path / "b" / "tree-000001"
    return d / "tree.safetensors", json.loads((d / "tree.json").read_text())


def _flip_byte_of(path, name):
    raw = bytearray(path.read_bytes())
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8: 8 + n])
    a, b = header[name]["data_offsets"]
    raw[8 + n + (a + b) // 2] ^= 0x40
    path.write_bytes(bytes(raw))


def test_quick_verify_hashes_what_is_read_and_full_verify_everything(tmp_path):
    """verify="quick" refuses a bank whose small arrays (here the entries' counts) changed, and opens one whose
    mapped z changed (it does not read z: documented); the full check refuses both. Both checks find a good
    bank good; the file's arrays are aligned to their item size and safetensors' own reader agrees."""
    from safetensors import safe_open

    arr, info = _bank(tmp_path)
    assert info["mapped"] == ["codes.codes", "entry.z"] and len(info["sha256_unmapped"]) == 64
    raw = arr.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert n % 8 == 0
    with safe_open(str(arr), "np") as f:
        for name, spec in json.loads(raw[8: 8 + n]).items():
            a = spec["data_offsets"][0]
            assert a % f.get_tensor(name).dtype.itemsize == 0, name
    for mode in ("quick", True, "full"):
        MemoryBank.open(tmp_path / "b", verify=mode).close()
    with pytest.raises(ValueError, match=r"verify must be True, False, 'full' or 'quick', got 'fast'"):
        MemoryBank.open(tmp_path / "b", verify="fast")
    _flip_byte_of(arr, "entry.count")
    with pytest.raises(ValueError, match=r"the SHA-256 of its header and small arrays does not match"):
        MemoryBank.open(tmp_path / "b", verify="quick")
    with pytest.raises(ValueError, match=r"its SHA-256 does not match tree.json"):
        MemoryBank.open(tmp_path / "b")
    arr.write_bytes(raw)
    _flip_byte_of(arr, "entry.z")
    MemoryBank.open(tmp_path / "b", verify="quick").close()
    with pytest.raises(ValueError, match=r"its SHA-256 does not match tree.json"):
        MemoryBank.open(tmp_path / "b", verify="full")


@pytest.mark.parametrize("change", ["older", "other_mapped"])
def test_quick_verify_of_an_older_snapshot_hashes_the_whole_file(tmp_path, change):
    """A snapshot without sha256_unmapped (written before it), or one whose mapped arrays are not this
    version's, is hashed whole by verify="quick": a changed byte of z is found."""
    arr, info = _bank(tmp_path)
    tj = arr.parent / "tree.json"
    if change == "older":
        old = {k: v for k, v in info.items() if k not in ("sha256_unmapped", "mapped")}
    else:
        old = dict(info, mapped=["entry.z"])
    tj.write_text(json.dumps(old, indent=1))
    import hashlib

    cur = tmp_path / "b" / "CURRENT"
    pointer = json.loads(cur.read_text())
    pointer["tree_json_sha256"] = hashlib.sha256(tj.read_bytes()).hexdigest()
    cur.write_text(json.dumps(pointer))
    MemoryBank.open(tmp_path / "b", verify="quick").close()
    _flip_byte_of(arr, "entry.z")
    with pytest.raises(ValueError, match=r"its SHA-256 does not match tree.json"):
        MemoryBank.open(tmp_path / "b", verify="quick")


def test_codes_of_format_1_are_read_with_x0_from_z(tmp_path):
    """A tree file written before the codes carried x0 (codes.format 1) is searched on its stored codes."""
    from safetensors.numpy import load_file

    pytest.importorskip("numba")
    arr, info = _bank(tmp_path)
    stored = load_file(str(arr))
    assert int(stored["codes.format"][0]) == ConeTree.CODES_FORMAT == 2
    v1 = {k: v for k, v in stored.items() if k != "codes.x0"}
    v1["codes.format"] = np.array([1], np.int64)
    tree = ConeTree.from_arrays(v1, ConeTreeConfig(**info["config"]))
    assert tree._codes is not None
    np.testing.assert_array_equal(tree._codes.x0, stored["entry.z"][:, 0])
    np.testing.assert_array_equal(tree._codes.codes, stored["codes.codes"])


def test_bulk_ids_are_uuid4_hex_like_single_ids():
    import uuid

    from echo_vla.memory.entry import new_entry_id, new_entry_ids

    col = new_entry_ids(5000)
    ids = col.to_list()
    assert len(set(ids)) == 5000 and all(len(s) == 32 for s in ids)
    for s in ids[:500]:
        u = uuid.UUID(s)
        assert u.hex == s and u.version == 4 and u.variant == uuid.RFC_4122
    one = uuid.UUID(new_entry_id())
    assert one.version == 4 and len(one.hex) == 32
    assert len(EntryTable.from_arrays(synthetic_memories(10)[0]).ids.to_list()[0]) == 32


def test_an_empty_table_builds_the_empty_tree(tmp_path):
    tree = ConeTree.build_partitioned(EntryTable.empty(9), CFG, workdir=tmp_path / "w", part_rows=1024)
    tree.check()
    assert len(tree) == 0 and tree.num_nodes == 1


def _bank_with_pool(tmp_path, n_tree=4000, n_new=600):
    from echo_vla.memory import MemoryEntry

    z, _ = synthetic_memories(n_tree + n_new, seed=6)
    tree = ConeTree.build(EntryTable.from_arrays(z[:n_tree], ids=[f"t{i}" for i in range(n_tree)]), CFG)
    bank = MemoryBank.from_tree(tmp_path / "b", tree)
    import torch

    for i in range(n_new):
        bank.append(MemoryEntry(id=f"n{i}", z=torch.from_numpy(z[n_tree + i]), instruction="x", subgoal=f"g{i % 5}",
                                actions=torch.zeros(2, 3), episode_id=f"ep{i // 100}"))
    for e in range(n_new // 100):
        bank.commit(f"ep{e}")
    return bank, z


def test_out_of_core_consolidation_drains_the_pool_into_a_rebuilt_tree(tmp_path):
    """MemoryBank.consolidate(workdir=...) rebuilds the tree in partitions over the stored and the committed
    entries: every id is in the tree once, the pool is drained, the new version is read from the bank's own file
    (the working directory is empty afterwards), the vectors are the ones stored, and a reopened bank agrees."""
    bank, z = _bank_with_pool(tmp_path)
    said = []
    rep = bank.consolidate(workdir=tmp_path / "w", part_rows=1024, progress=said.append)
    assert rep.drained == 600 and rep.entries_after == 4600 and bank.counts() == {"pool": 0, "committed": 0,
                                                                                   "tree": 4600}
    assert any("partitions" in s for s in said)
    assert not any((tmp_path / "w").iterdir())
    t = bank.tree
    t.check()
    ids = t.table.ids.to_list()
    assert sorted(ids) == sorted([f"t{i}" for i in range(4000)] + [f"n{i}" for i in range(600)])
    want = {**{f"t{i}": z[i] for i in range(4000)}, **{f"n{i}": z[4000 + i] for i in range(600)}}
    for r in range(0, 4600, 7):  # stored rows bit for bit; pooled ones as the pool keeps them (x0 re-derived)
        if ids[r].startswith("t"):
            np.testing.assert_array_equal(t.table.z[r], want[ids[r]])
        else:
            np.testing.assert_allclose(t.table.z[r], want[ids[r]], rtol=1e-6)
    assert is_mapped(t.table.z)  # the bank's own file, not the working copy
    hit = ConeTreeRetriever(t, beam_width=4).search(want["n7"], 1).entries[0][0]
    assert hit.id == "n7" and hit.subgoal == "g2"
    v = bank.version
    bank.close()
    with MemoryBank.open(tmp_path / "b") as b2:
        assert b2.version == v and sorted(b2.tree.table.ids.to_list()) == sorted(ids)


def test_a_consolidation_that_would_not_fit_in_memory_is_refused_and_changes_nothing(tmp_path, monkeypatch):
    """With too little memory for two copies of z, consolidate() (and a rebuild, and a live tree) refuse by name
    before touching anything: the committed entries stay in the pool, the tree version stays; the out-of-core
    path, which needs no such memory, then drains them."""
    from echo_vla.memory import LiveConeTree, resources

    bank, _ = _bank_with_pool(tmp_path, 3000, 300)
    v, counts = bank.version, bank.counts()
    monkeypatch.setattr(resources, "available_bytes", lambda: 1_000_000)
    with pytest.raises(ValueError, match=r"consolidating 300 entries into a tree of 3000 in memory needs ~0.0 GB of "
                                         r"memory and 0.0 GB is available; consolidate out of core instead"):
        bank.consolidate()
    with pytest.raises(ValueError, match=r"building a tree over 3000 entries in memory needs .* build it out of core"):
        bank.rebuild()
    with pytest.raises(ValueError, match=r"a live tree over 3000 entries needs"):
        LiveConeTree.from_tree(bank.tree)
    assert bank.version == v and bank.counts() == counts
    rep = bank.consolidate(workdir=tmp_path / "w", part_rows=1024)
    assert rep.drained == 300 and bank.counts()["committed"] == 0
    rep = bank.rebuild(workdir=tmp_path / "w", part_rows=1024)
    assert rep.entries_after == 3300 and bank.version == v + 2
    bank.tree.check()
    bank.close()
