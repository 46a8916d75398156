"""`echo-vla memory build|consolidate|inspect|search`."""

import json

from typer.testing import CliRunner

from cli_text import words
from echo_vla.cli import app
from echo_vla.memory import MemoryBank

runner = CliRunner()


def test_build_inspect_search_consolidate(tmp_path):
    bank = tmp_path / "bank"
    res = runner.invoke(app, ["memory", "build", str(bank), "--synthetic", "400", "--dim", "33",
                              "--leaf-capacity", "32", "--min-split-size", "8", "--seed", "1"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["entries"] == 400 and summary["version"] == 1
    res = runner.invoke(app, ["memory", "inspect", str(bank), "--depth", "1"])
    assert res.exit_code == 0, res.output
    assert "counts:" in res.output and "node 0: 400 entries" in res.output
    res = runner.invoke(app, ["memory", "inspect", str(bank), "--json"])
    tree = json.loads(res.output)["tree"]
    assert tree["num_entries"] == 400
    with MemoryBank.open(bank) as b:
        some_id = b.tree.table.ids[5]
    res = runner.invoke(app, ["memory", "search", str(bank), "--like", some_id, "--k", "3"])
    assert res.exit_code == 0, res.output
    hits = [ln for ln in res.output.splitlines() if ln.strip().startswith("1 ")]
    assert hits and some_id in hits[0] and "1.0000" in hits[0]  # the entry finds itself first
    res = runner.invoke(app, ["memory", "search", str(bank), "--synthetic", "--method", "hyperbolic_knn"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["memory", "search", str(bank), "--like", some_id, "--beam-width", "8",
                              "--max-leaves", "1"])  # a budget: one leaf of those the beam collects, more if < k
    assert res.exit_code == 0, res.output
    assert "more collected, skipped" in res.output
    assert [ln for ln in res.output.splitlines() if ln.strip().startswith("1 ")][0] == hits[0]
    res = runner.invoke(app, ["memory", "search", str(bank), "--like", some_id, "--max-leaves", "0"])
    assert res.exit_code != 0 and "max-leaves" in words(res.output)
    res = runner.invoke(app, ["memory", "consolidate", str(bank)])
    assert res.exit_code == 0 and json.loads(res.output)["drained"] == 0


def test_bad_arguments_give_clear_errors(tmp_path):
    res = runner.invoke(app, ["memory", "inspect", str(tmp_path / "missing")])
    assert res.exit_code != 0 and "no memory bank" in words(res.output)
    res = runner.invoke(app, ["memory", "build", str(tmp_path / "b")])
    assert res.exit_code != 0 and "exactly one" in words(res.output)


def test_partitioned_build_of_vectors_and_of_synthetic_memories(tmp_path):
    """`memory build --partitioned WORKDIR` builds a new bank out of core (a .npy memory-mapped), leaves the
    working directory empty, and refuses an existing bank or a non-empty working directory."""
    import numpy as np

    from echo_vla.memory.synthetic import synthetic_memories

    z, _ = synthetic_memories(3000, seed=4)
    np.save(tmp_path / "z.npy", z)
    work = tmp_path / "work"
    res = runner.invoke(app, ["memory", "build", str(tmp_path / "b"), "--vectors", str(tmp_path / "z.npy"),
                              "--partitioned", str(work), "--part-rows", "1024", "--leaf-capacity", "256",
                              "--min-split-size", "64"])
    assert res.exit_code == 0, res.output
    assert "partitions of ~" in res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["entries"] == 3000 and summary["version"] == 1
    assert work.exists() and not any(work.iterdir())
    with MemoryBank.open(tmp_path / "b") as b:
        b.tree.check()
        assert sorted(map(tuple, b.tree.table.z[:, :3].tolist())) == sorted(map(tuple, z[:, :3].tolist()))
    for mode in ("quick", "none", "full"):
        res = runner.invoke(app, ["memory", "inspect", str(tmp_path / "b"), "--verify", mode])
        assert res.exit_code == 0 and "node 0: 3000 entries" in res.output, res.output
    res = runner.invoke(app, ["memory", "search", str(tmp_path / "b"), "--synthetic", "--verify", "quick"])
    assert res.exit_code == 0 and "cone_tree:" in res.output, res.output
    res = runner.invoke(app, ["memory", "inspect", str(tmp_path / "b"), "--verify", "fast"])
    assert res.exit_code != 0 and "--verify must be one of full, quick, none" in words(res.output)
    res = runner.invoke(app, ["memory", "build", str(tmp_path / "b"), "--vectors", str(tmp_path / "z.npy"),
                              "--partitioned", str(work)])
    assert res.exit_code == 1 and "already holds one" in words(res.output)
    (work / "x").write_text("keep")
    res = runner.invoke(app, ["memory", "build", str(tmp_path / "c"), "--synthetic", "100", "--partitioned", str(work)])
    assert res.exit_code == 1 and "needs an empty working directory" in words(res.output)
    assert (work / "x").read_text() == "keep"
    res = runner.invoke(app, ["memory", "build", str(tmp_path / "d"), "--synthetic", "2500", "--dim", "33",
                              "--partitioned", str(tmp_path / "w2"), "--part-rows", "1024", "--leaf-capacity", "256",
                              "--min-split-size", "64"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.strip().splitlines()[-1])["entries"] == 2500
    assert not any((tmp_path / "w2").iterdir())


def test_consolidate_out_of_core_from_the_command_line(tmp_path):
    import numpy as np
    import torch

    from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable, MemoryEntry
    from echo_vla.memory.synthetic import synthetic_memories

    z, _ = synthetic_memories(2500, seed=8)
    cfg = ConeTreeConfig(leaf_capacity=256, min_split_size=64)
    bank = MemoryBank.from_tree(tmp_path / "b", ConeTree.build(EntryTable.from_arrays(z[:2000]), cfg))
    for i in range(500):
        bank.append(MemoryEntry(id=f"n{i}", z=torch.from_numpy(np.ascontiguousarray(z[2000 + i])), episode_id="e"))
    bank.commit("e")
    bank.close()
    res = runner.invoke(app, ["memory", "consolidate", str(tmp_path / "b"), "--workdir", str(tmp_path / "w"),
                              "--part-rows", "1024"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["drained"] == 500 and out["entries_after"] == 2500 and out["pool_after"]["committed"] == 0
