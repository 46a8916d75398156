"""The leaf budget of the beam search (``ConeTreeRetriever(max_leaves=...)``, ``beam.select_leaves``)."""

import numpy as np
import pytest
import torch

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable, HyperbolicKNN
from echo_vla.memory.beam import cone_rank_key, select_leaves
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories
from search_backends import backends

CFG = SyntheticConfig(dim=129)


@pytest.fixture(scope="module")
def tree():
    z, _ = synthetic_memories(30000, CFG, seed=0)
    return ConeTree.build(EntryTable.from_arrays(z), ConeTreeConfig())  # the default leaves: ~140 entries


@pytest.fixture(scope="module")
def queries():
    return synthetic_memories(60, CFG, seed=1)[0]


def test_select_leaves_keeps_the_best_keys_then_more_until_k_entries():
    keys = np.array([3.0, 1.0, 2.0, 1.0, 0.5])
    counts = np.array([10, 1, 1, 5, 2])
    # the 2 best keys: leaf 4 (0.5), then leaf 1 (1.0, collected before leaf 3 at the same key)
    assert select_leaves(keys, counts, 2, k=3).tolist() == [False, True, False, False, True]
    # they hold 3 entries; k = 9 takes leaf 3 (5 more: 8) and leaf 2 (9), not leaf 0
    assert select_leaves(keys, counts, 2, k=9).tolist() == [False, True, True, True, True]
    assert select_leaves(keys, counts, 0, k=3).all() and select_leaves(keys, counts, 5, k=3).all()
    assert select_leaves(keys, counts, 1, k=100).all()  # never enough: every leaf, then the caller's fallback


@pytest.mark.parametrize("rank", ["cone", "phi", "distance"])
def test_scanned_leaves_are_the_best_collected_and_hits_their_exact_top_k(tree, queries, rank):
    full = ConeTreeRetriever(tree, beam_width=8, count_hits=False, backend="numpy", rank=rank)
    for backend in backends():
        budget = ConeTreeRetriever(tree, beam_width=8, count_hits=False, backend=backend, rank=rank, max_leaves=3)
        for q in queries[:20]:
            a, b = full.search(q, 10).trace[0], budget.search(q, 10)
            tr = b.trace[0]
            collected = a["leaves"]
            assert tr["depths"] == a["depths"] or backend == "numba"  # the same descent
            assert sorted(tr["leaves"] + tr["skipped_leaves"]) == sorted(collected)
            assert len(tr["leaves"]) == 3 < len(collected)
            assert tr["leaves"] == [leaf for leaf in collected if leaf in tr["leaves"]]  # collection order
            qf = q.copy()
            qf[0] = -np.sqrt(1.0 + float(q[1:] @ q[1:]))
            rows = np.concatenate([np.arange(tree.entry_start[x], tree.entry_start[x] + tree.entry_count[x])
                                   for x in tr["leaves"]])
            assert tr["candidates"] == rows.size
            exact = rows[np.argsort(-(tree.table.z[rows].astype(np.float64) @ qf.astype(np.float64)))[:10]]
            assert set(b.entries[0].rows.tolist()) == set(exact.tolist())
            if rank == "phi":
                continue  # phi's key needs the cone angles; cone and distance are checked below
            # the kept leaves rank before every skipped one by the descent's key
            ip = tree.centroid[collected] @ qf
            inside = np.zeros(len(ip), bool) if rank == "distance" else np.array(
                [leaf in inside_nodes(a) for leaf in collected])
            key = dict(zip(collected, (-ip.astype(np.float64) if rank == "distance" else cone_rank_key(ip, inside)),
                           strict=True))
            worst_kept = max(key[x] for x in tr["leaves"])
            assert worst_kept <= min(key[x] for x in tr["skipped_leaves"]) + 1e-5 * abs(worst_kept)


def inside_nodes(trace: dict) -> set:
    return {n for d in trace["depths"] for n, ins in zip(d["nodes"], d["inside"], strict=True) if ins}


def test_backends_agree_with_a_budget(tree, queries):
    if "numba" not in backends():
        pytest.skip("numba not installed")
    for rank in ("cone", "phi"):
        a = ConeTreeRetriever(tree, beam_width=6, count_hits=False, backend="numba", rank=rank, max_leaves=4)
        b = ConeTreeRetriever(tree, beam_width=6, count_hits=False, backend="numpy", rank=rank, max_leaves=4)
        same = 0
        for q in queries:
            x, y = a.search(q, 10), b.search(q, 10)
            same += x.entries[0].ids == y.entries[0].ids and x.trace[0]["leaves"] == y.trace[0]["leaves"]
            assert x.trace[0]["skipped_leaves"] == y.trace[0]["skipped_leaves"] or len(x.trace[0]["leaves"]) != 4
        assert same >= len(queries) - 1  # float32 summation order may flip one near-tie


def test_a_budget_at_least_the_collected_leaves_changes_nothing(tree, queries):
    for backend in backends():
        full = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend=backend)
        big = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend=backend, max_leaves=10_000)
        for q in queries[:20]:
            a, b = full.search(q, 10), big.search(q, 10)
            assert a.entries[0].ids == b.entries[0].ids
            assert a.trace[0]["leaves"] == b.trace[0]["leaves"] and b.trace[0]["skipped_leaves"] == []


def test_a_wide_beam_with_a_budget_matches_a_narrow_beam_on_fewer_entries(tree, queries):
    """What the budget is for: a wide descent scanning its best leaves finds as many of the exact top 10 as
    a narrow one scanning every collected leaf, on a fifth fewer scanned entries (here 0.982 on 675 entries vs
    0.980 on 865)."""
    exact = HyperbolicKNN(tree, count_hits=False)
    gt = [set(exact.search(torch.from_numpy(q), 10).entries[0].ids) for q in queries]

    def run(r):
        res = [r.search(q, 10) for q in queries]
        rec = np.mean([len(set(x.entries[0].ids) & g) / 10 for x, g in zip(res, gt, strict=True)])
        return rec, np.mean([x.trace[0]["candidates"] for x in res])

    narrow_rec, narrow_rows = run(ConeTreeRetriever(tree, beam_width=3, count_hits=False))
    wide_rec, wide_rows = run(ConeTreeRetriever(tree, beam_width=8, count_hits=False, max_leaves=4))
    assert wide_rec >= narrow_rec >= 0.95, (wide_rec, narrow_rec)
    assert wide_rows <= 0.8 * narrow_rows, (wide_rows, narrow_rows)


def test_a_budget_below_k_entries_scans_more_leaves_not_the_fallback():
    z, _ = synthetic_memories(400, CFG, seed=3)
    t = ConeTree.build(z, ConeTreeConfig(leaf_capacity=8, min_split_size=2))
    for backend in backends():
        r = ConeTreeRetriever(t, beam_width=8, count_hits=False, backend=backend, max_leaves=1)
        res = r.search(z[7], 10)
        tr = res.trace[0]
        assert not tr["fallback"] and len(res.entries[0]) == 10
        assert tr["candidates"] >= 10 and len(tr["leaves"]) > 1
        sizes = t.entry_count[tr["leaves"]]
        assert sizes.sum() - sizes.max() < 10  # the leaves but the last taken hold fewer than k: none more


def test_bad_budget_is_refused(tree):
    for bad in (0, -3):
        with pytest.raises(ValueError, match="max_leaves"):
            ConeTreeRetriever(tree, max_leaves=bad)


def test_a_live_tree_searches_with_the_budget_as_the_frozen_tree(tree, queries):
    """A LiveConeTree (scanned on z, not on codes) keeps the same leaves and finds the same entries as the
    frozen tree it was made from, budget included."""
    from echo_vla.memory import LiveConeTree

    live = LiveConeTree.from_tree(tree)
    for backend in backends():
        a = ConeTreeRetriever(tree, beam_width=8, count_hits=False, backend=backend, max_leaves=3)
        b = ConeTreeRetriever(live, beam_width=8, count_hits=False, backend=backend, max_leaves=3)
        same = 0
        for q in queries[:20]:
            x, y = a.search(q, 10), b.search(q, 10)
            assert y.trace[0]["candidates"] == x.trace[0]["candidates"] and len(y.trace[0]["leaves"]) == 3
            same += set(x.entries[0].ids) == set(y.entries[0].ids)
        assert same >= 19  # float32 summation order may flip one near-tie
