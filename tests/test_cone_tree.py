"""Cone tree structure: Eq. 4 insertion, Eq. 5 splits, compaction, de-duplication, read API."""

import math

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable, opens_new_branch, violation_ratio
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

DIM = 33


def _e(i, scale=1.0):
    v = torch.zeros(DIM - 1)
    v[i] = scale
    return v


def _cluster(direction, radius, n, seed):
    g = torch.Generator().manual_seed(seed)
    v = radius * (direction + 0.02 * torch.randn(n, DIM - 1, generator=g))
    return G.expmap0(v).numpy()


def _two_leaf_tree():
    za, zb = _cluster(_e(0), 2.0, 10, 1), _cluster(_e(1), 2.0, 10, 2)
    table = EntryTable.from_arrays(np.concatenate([za, zb]), subgoal=["a"] * 10 + ["b"] * 10,
                                   ids=[f"a{i}" for i in range(10)] + [f"b{i}" for i in range(10)])
    cfg = ConeTreeConfig(leaf_capacity=11, min_split_size=2, tau_split=1.0, max_children=8)
    tree = ConeTree.build(table, cfg)
    tree.check()
    return tree, cfg


def _leaf_ids(tree, node):
    return {tree.table.ids[r] for r in tree.leaf_rows(node)}


def test_build_separates_the_two_clusters():
    tree, _ = _two_leaf_tree()
    kids = list(tree.children(0))
    assert len(kids) == 2 and all(tree.is_leaf[k] for k in kids)
    groups = sorted(sorted(_leaf_ids(tree, k)) for k in kids)
    assert groups == [[f"a{i}" for i in range(10)], [f"b{i}" for i in range(10)]]
    labels = sorted(tree.labels[k] for k in kids)
    assert labels == ["a", "b"]


def _insert(tree, cfg, z, eid):
    return tree.consolidated(EntryTable.from_arrays(z[None], ids=[eid], subgoal=["new"]), cfg)


def test_point_inside_a_cone_descends_and_does_not_open_a_branch():
    tree, cfg = _two_leaf_tree()
    kids = list(tree.children(0))
    a = next(k for k in kids if "a0" in _leaf_ids(tree, k))
    mu = torch.from_numpy(tree.centroid[a].copy())
    p = G.expmap0(1.5 * G.logmap0(mu))  # straight on from the centroid, away from the origin
    cents = torch.from_numpy(tree.centroid[kids].copy())
    phi = G.exterior_angle(cents, p.expand_as(cents))
    omega = G.half_aperture(cents)
    assert bool((phi <= omega).any())  # Eq. 4 does not hold
    assert not opens_new_branch(cents.numpy(), p.numpy())
    new = _insert(tree, cfg, p.numpy(), "p_in")
    new.check()
    assert new.child_count[0] == 2
    holder = next(k for k in new.children(0) if "p_in" in _leaf_ids(new, k))
    assert "a0" in _leaf_ids(new, holder)


def test_point_outside_every_cone_opens_a_new_branch():
    tree, cfg = _two_leaf_tree()
    kids = list(tree.children(0))
    p = G.expmap0(_e(2, 2.0))
    cents = torch.from_numpy(tree.centroid[kids].copy())
    assert bool((G.exterior_angle(cents, p.expand_as(cents)) > G.half_aperture(cents)).all())  # Eq. 4 holds
    assert opens_new_branch(cents.numpy(), p.numpy())
    new = _insert(tree, cfg, p.numpy(), "p_out")
    new.check()
    assert new.child_count[0] == 3
    holder = next(k for k in new.children(0) if "p_out" in _leaf_ids(new, k))
    assert _leaf_ids(new, holder) == {"p_out"}


def _leaf_set(n_in, n_pairs):
    """Points on one ray (inside the cone at their centroid) plus mirrored pairs off the ray (outside);
    the mirror symmetry keeps the centroid on the ray."""
    u = _e(0)
    pts = [G.expmap0((4.0 + 0.01 * i) * u) for i in range(n_in)]
    for k in range(n_pairs):
        v = _e(1 + k)
        for sgn in (1.0, -1.0):
            pts.append(G.expmap0(3.0 * (math.cos(1.0) * u + sgn * math.sin(1.0) * v)))
    return torch.stack(pts)


@pytest.mark.parametrize("n_pairs", [2, 4, 5, 6])
def test_split_happens_exactly_when_violation_ratio_exceeds_tau(n_pairs):
    z = _leaf_set(20, n_pairs)
    mu = G.lorentz_centroid(z)
    r_ref = float((G.exterior_angle(mu.expand_as(z), z) > G.half_aperture(mu)).float().mean())
    assert r_ref == pytest.approx(2 * n_pairs / (20 + 2 * n_pairs))
    assert violation_ratio(mu.numpy(), z.numpy()) == pytest.approx(r_ref)
    cfg = ConeTreeConfig(leaf_capacity=1000, min_split_size=2, tau_split=0.3, max_depth=2)
    tree = ConeTree.build(EntryTable.from_arrays(z.numpy()), cfg)
    tree.check()
    split = tree.num_nodes > 2  # root + one leaf when not split
    assert split == (r_ref > 0.3)


def test_near_duplicates_are_merged_with_a_count():
    tree, cfg = _two_leaf_tree()
    dup = tree.table.z[tree.table.index_of("a3")].copy()
    new = _insert(tree, cfg, dup, "dup")
    assert len(new) == len(tree)
    assert new.table.index_of("dup") is None
    assert int(new.table.count[new.table.index_of("a3")]) == 2
    assert int(new.weight[0]) == 21


def test_capacity_bound_and_invariants_on_hierarchical_data():
    z, path = synthetic_memories(3000, SyntheticConfig(dim=65), seed=0)
    cfg = ConeTreeConfig(leaf_capacity=128, min_split_size=32, max_children=8)
    tree = ConeTree.build(EntryTable.from_arrays(z, subgoal=[f"sg{p}" for p in path[:, 1]]), cfg)
    tree.check()
    st = tree.stats()
    assert st["entries"] == 3000 and st["leaf_size_max"] <= 128
    assert int(tree.child_count.max()) <= 8
    nodes = list(tree.nodes())
    assert nodes[0].size == 3000 and nodes[0].parent == -1
    for nd in nodes:
        if not nd.is_leaf:
            assert nd.size == sum(nodes[c].size for c in nd.children)
            assert all(nodes[c].depth == nd.depth + 1 for c in nd.children)
        # the label is the subtree's most frequent sub-goal
        counts = dict(tree.top_labels(nd.index, 1000))
        assert counts[nd.label] == max(counts.values())
        # the stored centroid is the Lorentzian centroid of the subtree's entries
    for nd in nodes[:5]:
        ref = G.lorentz_centroid(torch.from_numpy(tree.z[tree.sub_lo[nd.index]:tree.sub_hi[nd.index]]))
        assert float(G.dist(ref, nd.centroid)) < 1e-3
    d = tree.to_dict()
    assert d["num_nodes"] == tree.num_nodes and len(d["nodes"]) == tree.num_nodes


def test_consolidation_keeps_every_entry_once_and_leaves_the_old_tree_untouched():
    z, _ = synthetic_memories(1200, SyntheticConfig(dim=65), seed=1)
    cfg = ConeTreeConfig(leaf_capacity=64, min_split_size=16)
    t1 = ConeTree.build(EntryTable.from_arrays(z[:800], ids=[f"e{i}" for i in range(800)]), cfg)
    before = (t1.num_nodes, len(t1), t1.z.copy())
    t2 = t1.consolidated(EntryTable.from_arrays(z[800:], ids=[f"e{i}" for i in range(800, 1200)]))
    t2.check()
    assert (t1.num_nodes, len(t1)) == before[:2] and np.array_equal(t1.z, before[2])
    assert sorted(t2.table.ids.to_list()) == sorted(f"e{i}" for i in range(1200))


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="tau_split"):
        ConeTreeConfig(tau_split=1.5)
    with pytest.raises(ValueError, match="min_split_size"):
        ConeTreeConfig(leaf_capacity=8, min_split_size=16)
    with pytest.raises(ValueError, match="kmeans_iters"):
        ConeTreeConfig(kmeans_iters=0)
    with pytest.raises(ValueError, match="kmeans_sample"):
        ConeTreeConfig(kmeans_sample=1)


def test_empty_tree():
    t = ConeTree.empty(DIM)
    assert len(t) == 0 and t.num_nodes == 1
    t.check()


def test_segment_sums_match_float64_sums():
    from echo_vla.memory.builder import segment_sums

    z, _ = synthetic_memories(500, SyntheticConfig(dim=DIM), seed=2)
    w = np.arange(1, 501) % 7 + 1
    starts, counts = np.array([0, 10, 10, 300]), np.array([10, 0, 290, 200])
    ref = np.stack([(w[a:a + n, None] * z[a:a + n].astype(np.float64)).sum(0) for a, n in zip(starts, counts, strict=True)])
    np.testing.assert_allclose(segment_sums(z, starts, counts, w), ref, rtol=1e-5, atol=1e-4)


def _lift(space: np.ndarray, c: float = 1.0) -> np.ndarray:
    x0 = np.sqrt(1.0 / c + (space.astype(np.float64) ** 2).sum(1, keepdims=True))
    return np.concatenate([x0, space], 1).astype(np.float32)


@pytest.mark.parametrize("c", [1.0, 0.3])
@pytest.mark.parametrize("crowded", [False, True])
def test_near_duplicate_candidates_hold_every_pair_closer_than_tol(c, crowded):
    from echo_vla.memory.builder import near_duplicate_candidates
    from echo_vla.memory.lorentz_np import dist_rows

    rng = np.random.default_rng(7)
    tol = 1e-4
    for trial in range(12):
        n, d = int(rng.integers(2, 300)), int(rng.choice([3, 16, 256]))
        # crowded: all rows within ~1e-4 of each other (the Gram fallback); else spread, with planted near-copies
        space = rng.standard_normal((n, d)) * (1e-5 if crowded else rng.choice([0.05, 0.5, 3.0]))
        if not crowded:
            k = max(1, n // 4)
            space[rng.integers(0, n, k)] = space[rng.integers(0, n, k)] + rng.standard_normal((k, d)) * 10 ** rng.uniform(
                -7, -3.3, (k, 1)) / np.sqrt(d)
        z = _lift(space, c)
        ci, cj = near_duplicate_candidates(z[:, 1:], tol, c)
        pairs = list(zip(ci.tolist(), cj.tolist(), strict=True))
        assert pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
        d_all = np.stack([dist_rows(z, z[i], c) for i in range(n)])
        close = {(i, j) for i, j in zip(*np.nonzero(np.triu(d_all < tol, 1)), strict=True)}
        assert close <= set(pairs), f"trial {trial}: missed {sorted(close - set(pairs))[:3]}"
        if not crowded:  # and the screen is tight: few pairs beyond those that are close
            assert len(pairs) <= 2 * len(close) + 5


def _digest(tree) -> str:
    import hashlib

    h = hashlib.sha256()
    for key in ConeTree.ARRAY_KEYS:
        h.update(np.ascontiguousarray(getattr(tree, key)).tobytes())
    h.update("\n".join(tree.table.ids).encode())
    h.update(tree.table.z.tobytes() + tree.table.count.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("parallel_rows", [1 << 16, 64])
def test_build_without_the_compiled_row_moves_gives_the_same_tree(monkeypatch, parallel_rows):
    pytest.importorskip("numba")
    from echo_vla.memory import builder, entry

    z, _ = synthetic_memories(4000, SyntheticConfig(dim=65), seed=3)
    z = np.concatenate([z, z[:300]])  # exact duplicates: de-duplication runs and drops rows
    ids = [str(i) for i in range(len(z))]
    cfg = ConeTreeConfig(leaf_capacity=128, min_split_size=32)
    # 64: every node of more than 64 rows is moved by two threads (odd sizes included)
    monkeypatch.setattr(builder, "_PARALLEL_ROWS", parallel_rows)
    fast = ConeTree.build(EntryTable.from_arrays(z, ids=ids), cfg)
    monkeypatch.setattr(builder, "_partition_range_nb", None)
    monkeypatch.setattr(entry, "_gather_rows_nb", None)
    slow = ConeTree.build(EntryTable.from_arrays(z, ids=ids), cfg)
    fast.check()
    assert len(fast) == 4000 and int(fast.table.count.sum()) == 4300
    assert _digest(fast) == _digest(slow)


def test_take_into_a_spare_buffer_checks_it():
    from echo_vla.memory.entry import take_rows

    t = EntryTable.from_arrays(_cluster(_e(0), 1.0, 6, 0))
    idx = np.array([4, 0, 2])
    out = np.empty((3, DIM), np.float32)
    sub = t.take(idx, z_out=out)
    assert sub.z is out and np.array_equal(out, t.z[idx]) and sub.ids.to_list() == [t.ids[i] for i in idx]
    with pytest.raises(ValueError, match="shape"):
        t.take(idx, z_out=np.empty((2, DIM), np.float32))
    with pytest.raises(ValueError, match="share memory"):
        t.take(np.array([0, 1]), z_out=t.z[3:5])
    with pytest.raises(IndexError, match="row indices"):
        take_rows(t.z, np.array([0, 6]), np.empty((2, DIM), np.float32))


def test_string_column_knows_when_every_row_holds_one_string():
    from echo_vla.memory.entry import StringColumn

    assert StringColumn.from_list(["pick", "pick", "pick"]).uniform() == "pick"
    assert StringColumn.from_list(["", ""]).uniform() == ""
    assert StringColumn.from_list([]).uniform() == ""
    assert StringColumn.from_list(["ab", "ba"]).uniform() is None
    assert StringColumn.from_list(["a", "aa"]).uniform() is None
    # one sub-goal text everywhere: every non-empty node is labelled with it
    z, _ = synthetic_memories(600, SyntheticConfig(dim=DIM), seed=5)
    tree = ConeTree.build(EntryTable.from_arrays(z, subgoal=["reach"] * 600), ConeTreeConfig(leaf_capacity=64,
                                                                                          min_split_size=16))
    assert set(tree.labels.to_list()) == {"reach"}


def test_two_thread_moves_work_in_a_forked_child():
    """The shared worker of the two-thread row moves is forgotten in a forked child (its thread is not there):
    a child that splits work in two after the parent did gets both halves done instead of waiting forever."""
    import multiprocessing as mp

    from echo_vla.memory import _threads

    done = []
    _threads.in_two_halves(lambda: done.append(1), lambda: done.append(2))
    assert sorted(done) == [1, 2] and _threads._worker is not None
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_halves, args=(q,))
    p.start()
    p.join(60)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive, "the child hung on the parent's worker"
    assert q.get(timeout=5) == [1, 2]


def _child_halves(q) -> None:
    from echo_vla.memory import _threads

    out = []
    _threads.in_two_halves(lambda: out.append(1), lambda: out.append(2))
    q.put(sorted(out))
