"""LiveConeTree: single-entry insertion (Eq. 4) into a live tree, its invariants, recall after growth against
a fresh build, searches during insertion, freezing back into a ConeTree; the rank="cone" ordering."""

import threading

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.memory import (
    ConeTree,
    ConeTreeConfig,
    ConeTreeRetriever,
    EntryTable,
    HyperbolicKNN,
    LiveConeTree,
    MemoryEntry,
)
from echo_vla.memory.beam import cone_rank_key
from echo_vla.memory.live import cos_exterior_angle, eq4_choose_child
from echo_vla.memory.lorentz_np import exterior_angle_from_inner, flip_time
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

SMALL = ConeTreeConfig(leaf_capacity=96, min_split_size=24, max_children=4, seed=0)
SYN = SyntheticConfig(dim=65, branching=(4, 4, 4, 8))


@pytest.fixture(scope="module")
def data():
    z, _ = synthetic_memories(3000, SYN, seed=0)
    q, _ = synthetic_memories(100, SYN, seed=1)
    return z, q


def _recall(src, queries, gt, **kw):
    r = ConeTreeRetriever(src, count_hits=False, trace=False, **kw)
    return float(np.mean([len(set(r.search(x, 10).entries[0].ids) & g) / 10 for x, g in zip(queries, gt, strict=True)]))


def test_cos_exterior_angle_matches_the_geometry_module():
    z, _ = synthetic_memories(20, SYN, seed=3)
    mu, x = z[:10].astype(np.float64), z[10:].astype(np.float64)
    ip = np.einsum("ij,ij->i", mu, flip_time(x).astype(np.float64))
    snorm = np.linalg.norm(mu[:, 1:], axis=1)
    ours = np.arccos(np.clip(cos_exterior_angle(ip, mu[:, 0], snorm, x[:, 0]), -1, 1))
    ref = G.exterior_angle(torch.from_numpy(mu), torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    np.testing.assert_allclose(ours, exterior_angle_from_inner(ip, mu[:, 0], snorm, x[:, 0]), atol=1e-5)


def test_eq4_rule_contained_first_new_branch_else_nearest():
    ip = np.array([-3.0, -1.5, -2.0])
    cos_omega = np.cos(np.array([0.1, 0.1, 0.1]))
    # child 2 contains the point (phi 0.05 <= 0.1), child 0 too but with a larger phi: smallest phi wins
    assert eq4_choose_child(ip, np.cos(np.array([0.08, 0.5, 0.05])), cos_omega, True) == 2
    outside = np.cos(np.array([0.5, 0.4, 0.3]))
    assert eq4_choose_child(ip, outside, cos_omega, True) == -1  # Eq. 4: a new branch
    assert eq4_choose_child(ip, outside, cos_omega, False) == 1  # fan-out bound: the nearest centroid


def test_cone_rank_key_puts_contained_children_first_then_orders_by_distance():
    ip = np.array([-1.2, -5.0, -1.01, -3.0])  # distances increase with -ip
    inside = np.array([False, True, False, True])
    order = np.argsort(cone_rank_key(ip, inside), kind="stable").tolist()
    assert order == [3, 1, 2, 0]


@pytest.mark.parametrize("new_branches", [False, True])
def test_single_inserts_from_empty_keep_every_invariant(data, new_branches):
    z, _ = data
    live = LiveConeTree(z.shape[1], SMALL, new_branches=new_branches)
    live.check()
    rows = []
    for i in range(1500):
        rows.append(live.insert(MemoryEntry(z=torch.from_numpy(z[i]), subgoal=f"s{i % 7}", id=f"e{i}")))
        if i % 100 == 99:
            live.check()
    live.check()
    assert rows == list(range(1500))
    st = live.stats()
    assert st["entries"] == 1500 and st["leaves"] > 15 and st["depth"] >= 2  # splits and branches happened
    assert st["leaf_size_max"] <= SMALL.leaf_capacity
    tree = live.to_tree()
    tree.check()
    assert len(tree) == 1500 and sorted(tree.table.ids.to_list()) == sorted(f"e{i}" for i in range(1500))
    assert live.table.entry(7).subgoal == "s0" and live.table.entry(7).id == "e7"


def test_every_inserted_entry_is_found_by_its_own_vector(data):
    z, _ = data
    live = LiveConeTree.from_tree(ConeTree.build(EntryTable.from_arrays(z[:1000], ids=[str(i) for i in range(1000)]),
                                                 SMALL))
    live.insert_arrays(z[1000:1400], ids=[str(i) for i in range(1000, 1400)])
    live.check()
    r = ConeTreeRetriever(live, beam_width=1, count_hits=False, rank="distance")
    found = [r.search(z[i], 1).entries[0].ids[0] == str(i) for i in range(1000, 1400)]
    assert np.mean(found) >= 0.99  # beam 1: the entry sits where the search descends
    res = r.search(z[1234], 3)
    np.testing.assert_allclose(res.vectors[0, 0].numpy(), z[1234], atol=1e-6)
    assert res.entries[0][0].id == "1234"


@pytest.mark.parametrize("rank", ["distance", "cone"])
def test_recall_after_growing_the_last_tenth_matches_a_fresh_build(rank):
    """Grow the last 10% one entry at a time; recall@10 against exact kNN, averaged over beam widths 2-6
    (one tree's 2-means draws move a single beam width's recall by +-0.03 either way), stays within 0.005
    of a tree built from scratch over all entries."""
    cfg = ConeTreeConfig(leaf_capacity=256, min_split_size=64, max_children=4, seed=0)
    z, _ = synthetic_memories(4000, SYN, seed=0)
    q, _ = synthetic_memories(200, SYN, seed=10)
    n, n0 = len(z), int(0.9 * len(z))
    ids = [str(i) for i in range(n)]
    fresh = ConeTree.build(EntryTable.from_arrays(z, ids=ids), cfg)
    live = LiveConeTree.from_tree(ConeTree.build(EntryTable.from_arrays(z[:n0], ids=ids[:n0]), cfg))
    for i in range(n0, n):
        live.insert(MemoryEntry(z=torch.from_numpy(z[i]), id=ids[i]))
    live.check()
    gt = [set(HyperbolicKNN(fresh, count_hits=False).search(x, 10).entries[0].ids) for x in q]
    beams = (2, 3, 4, 6)
    a = np.mean([_recall(fresh, q, gt, beam_width=bw, rank=rank) for bw in beams])
    b = np.mean([_recall(live, q, gt, beam_width=bw, rank=rank) for bw in beams])
    assert b >= a - 0.005, (a, b)
    assert a > 0.85  # the comparison is made where the tree is useful
    frozen = live.to_tree()
    frozen.check()
    c = np.mean([_recall(frozen, q, gt, beam_width=bw, rank=rank) for bw in beams])
    assert c >= a - 0.005, (a, c)


def test_eq4_new_branch_rule_opens_a_leaf_for_a_point_outside_every_cone():
    """With new_branches=True a point that no child cone contains opens a one-entry leaf where the fan-out
    allows; by default it joins the leaf with the nearest centroid."""
    dim = 33
    g = torch.Generator().manual_seed(0)

    def cluster(axis: int, n: int) -> np.ndarray:
        d = torch.zeros(n, dim - 1)
        d[:, axis] = 1.0
        return G.expmap0(2.0 * (d + 0.02 * torch.randn(n, dim - 1, generator=g))).numpy()

    cfg = ConeTreeConfig(leaf_capacity=11, min_split_size=2, tau_split=1.0, max_children=8)
    tree = ConeTree.build(EntryTable.from_arrays(np.concatenate([cluster(0, 10), cluster(1, 10)])), cfg)
    far = G.expmap0(2.0 * torch.eye(dim - 1)[2]).numpy()
    for new_branches, leaves in ((True, 3), (False, 2)):
        live = LiveConeTree.from_tree(tree, new_branches=new_branches)
        live.insert(MemoryEntry(z=torch.from_numpy(far), id="far"))
        live.check()
        v = live.live_view()
        assert len(v.leaves()) == leaves
        holder = next(i for i in v.leaves() if 20 in v.slot_row[v.entry_start[i]: v.entry_start[i] + v.entry_count[i]])
        assert (v.entry_count[holder] == 1) == new_branches


def test_near_duplicate_grows_the_stored_count(data):
    z, _ = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:200])
    again = z[17].copy()
    again[1] += 1e-6
    again[0] = np.sqrt(1.0 + float(again[1:].astype(np.float64) @ again[1:]))
    row = live.insert(MemoryEntry(z=torch.from_numpy(again), id="dup"))
    assert row == 17 and live.table.count[17] == 2 and len(live) == 200
    live.check()
    assert live.to_tree().table.count.sum() == 201


def test_numba_and_numpy_searches_agree_on_a_live_tree(data):
    pytest.importorskip("numba")
    z, q = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:1200])
    for rank in ("phi", "distance", "cone"):
        a = ConeTreeRetriever(live, beam_width=2, count_hits=False, backend="numba", rank=rank)
        b = ConeTreeRetriever(live, beam_width=2, count_hits=False, backend="numpy", rank=rank)
        same = sum(a.search(x, 10).entries[0].ids == b.search(x, 10).entries[0].ids for x in q)
        assert same >= len(q) - 1


def test_fewer_entries_than_k_falls_back_to_the_occupied_slots(data):
    z, q = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:5], ids=list("abcde"))
    res = ConeTreeRetriever(live, count_hits=True).search(q[0], 10)
    assert sorted(res.entries[0].ids) == list("abcde") and res.trace[0]["fallback"]
    assert int(live.table.hits.sum()) == 5


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_searches_run_and_stay_valid_while_entries_are_inserted(data, backend, batched):
    z, q = data
    live = LiveConeTree.from_tree(ConeTree.build(EntryTable.from_arrays(z[:500], ids=[str(i) for i in range(500)]),
                                                 SMALL))
    errors: list[str] = []
    done = threading.Event()
    searches = [0]

    def reader() -> None:
        try:
            read()
        except Exception as exc:  # noqa: BLE001 - reported by the test
            errors.append(repr(exc))

    def read() -> None:
        r = ConeTreeRetriever(live, beam_width=2, count_hits=False, backend=backend)
        while not done.is_set():
            for x in q[:20]:
                res = r.search(x, 10)
                ids = res.entries[0].ids
                if len(set(ids)) != len(ids) or len(ids) != 10:
                    errors.append(f"bad hit list {ids}")
                for e_id, vec in zip(ids, res.vectors[0].numpy(), strict=True):
                    if not np.allclose(vec, z[int(e_id)], atol=1e-6):
                        errors.append(f"vector of {e_id} is not its entry's")
                searches[0] += 1

    th = threading.Thread(target=reader)
    th.start()
    try:
        if batched:  # insert_arrays: on the numba backend runs of rows in one GIL-free kernel call
            for a in range(500, 2500, 50):
                live.insert_arrays(z[a:a + 50], ids=[str(i) for i in range(a, a + 50)])
        else:
            for i in range(500, 2500):
                live.insert(MemoryEntry(z=torch.from_numpy(z[i]), id=str(i)))
    finally:
        done.set()
        th.join()
    assert not errors, errors[:3]
    assert searches[0] > 0
    live.check()
    assert len(live) == 2500


def test_from_tree_of_small_and_empty_trees(data):
    z, q = data
    for n in (0, 1, 3):
        tree = ConeTree.build(EntryTable.from_arrays(z[:n], ids=[str(i) for i in range(n)]), SMALL) if n else \
            ConeTree.empty(z.shape[1], SMALL)
        live = LiveConeTree.from_tree(tree)
        live.check()
        assert len(live) == n
        live.insert_arrays(z[10:40], ids=[str(i) for i in range(10, 40)])
        live.check()
        assert len(ConeTreeRetriever(live, count_hits=False).search(q[0], 10).entries[0]) == 10
        assert len(live.to_tree()) == n + 30


def test_numba_and_numpy_insertion_build_the_same_tree(data):
    pytest.importorskip("numba")
    z, _ = data
    trees = []
    for backend in ("numba", "numpy"):
        live = LiveConeTree(z.shape[1], SMALL, backend=backend)
        assert live.backend == backend
        live.insert_arrays(z[:1500], ids=[str(i) for i in range(1500)])
        live.check()
        v = live.live_view()
        trees.append(([sorted(v.slot_row[v.entry_start[i]: v.entry_start[i] + v.entry_count[i]].tolist())
                       for i in v.leaves()], v.centroid[: v.num_nodes].copy()))
    assert trees[0][0] == trees[1][0]
    np.testing.assert_allclose(trees[0][1], trees[1][1], atol=1e-5)


def _leaf_blocks(z, sizes, seed):
    """Contiguous runs of ``z`` in a random order (mixtures of a few branches, like an over-full leaf)."""
    rng = np.random.default_rng(seed)
    out = []
    for n in sizes:
        rows = np.sort(rng.choice(len(z), n, replace=False))
        out.append(np.ascontiguousarray(z[rows]))
    return out


def test_split_kernels_decide_and_move_rows_as_the_numpy_path(data):
    """The Eq. 5 kernels of the numba backend (_live_nb.violation_ratio_rows, split_mask, split_write) on 60
    leaf-like blocks against the numpy path (builder.violation_ratio, two_means_np + nearer_second on the same
    draws, the halves' rows and sums): the same ratio to 1e-12, the same assignment of every row, the same rows
    in the same order and the same sums; a sample of the rows (n > kmeans_sample) and a block of one repeated
    point (all squared distances zero) included."""
    pytest.importorskip("numba")
    from echo_vla.memory import _live_nb as nb
    from echo_vla.memory.builder import violation_ratio
    from echo_vla.memory.lorentz_np import centroid_from_sum, nearer_second, two_means_np

    z, _ = data
    blocks = _leaf_blocks(z, [int(n) for n in np.random.default_rng(5).integers(2, 400, 58)], seed=6)
    blocks += [np.repeat(z[:1], 40, axis=0), np.concatenate([np.repeat(z[:1], 30, axis=0), z[1:3]])]
    rng = np.random.default_rng(7)
    splits = 0
    for b, block in enumerate(blocks):
        n = len(block)
        counts = rng.integers(1, 4, n).astype(np.int64)
        slot_row = rng.permutation(n).astype(np.int64)  # the table rows behind the slots
        count_of_row = np.empty(n, np.int64)
        count_of_row[slot_row] = counts
        w = counts.astype(np.float64)
        cent = centroid_from_sum((w.astype(np.float32) @ block).astype(np.float64)).astype(np.float32)
        ratio = nb.violation_ratio_rows(cent, block, w, 0.1, 1.0)
        assert abs(ratio - violation_ratio(cent, block, w, K=0.1, c=1.0)) < 1e-12
        if b == 0:  # no weight at all: NaN on both paths (not a ZeroDivisionError in the writer)
            assert np.isnan(nb.violation_ratio_rows(cent, block, np.zeros(n), 0.1, 1.0))
        fit = np.sort(rng.choice(n, min(n, 128), replace=False)) if b % 3 == 0 else np.arange(n)
        seed = int(rng.integers(1 << 31))
        _, cents = two_means_np(block[fit], w[fit], iters=6, seed=seed)
        want = nearer_second(block, cents)
        g = np.random.default_rng(seed)
        first, u = int(g.integers(len(fit))), float(g.random())
        # the block as the leaf's region of a larger slot buffer
        zbuf = np.zeros((n + 7 + 2 * (n + 16), z.shape[1]), np.float32)
        zbuf[7: 7 + n] = block
        rows = np.full(len(zbuf), -1, np.int64)
        rows[7: 7 + n] = slot_row
        mask = np.empty(n, np.bool_)
        code = nb.split_mask(zbuf[7: 7 + n], w, fit, first, u, 6, 1.0, mask)
        if want.all() or not want.any():
            assert code == 2
            continue
        assert code == 1
        np.testing.assert_array_equal(mask, want, err_msg=f"block {b} (n={n})")
        splits += 1
        starts = np.array([7 + n, 7 + n + n + 16], np.int64)
        sums = np.zeros((3, z.shape[1]))
        k0, k1 = nb.split_write(zbuf, rows, count_of_row, 7, n, want, starts, sums, np.array([2, 0], np.int64))
        assert (k0, k1) == (n - want.sum(), want.sum())
        w32 = counts.astype(np.float32)
        for t, h, st in ((2, ~want, starts[0]), (0, want, starts[1])):
            np.testing.assert_array_equal(zbuf[st: st + h.sum()], block[h])
            np.testing.assert_array_equal(rows[st: st + h.sum()], slot_row[h])
            np.testing.assert_allclose(sums[t], (w32[h] @ block[h]).astype(np.float64), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(zbuf[7: 7 + n], block)  # the leaf's region is read, not written
    assert splits >= 40


def test_both_backends_split_alike_with_sampled_two_means(data):
    """The numba and numpy live trees through splits whose 2-means fits a sample of the leaf
    (kmeans_sample < leaf_capacity) and whose violation check runs (min_split_size < leaf_capacity): the same
    leaves and centroids, the same draws of the tree's generator."""
    pytest.importorskip("numba")
    z, _ = data
    cfg = ConeTreeConfig(leaf_capacity=160, min_split_size=40, kmeans_sample=64, max_children=4, seed=3)
    trees = []
    for backend in ("numba", "numpy"):
        live = LiveConeTree(z.shape[1], cfg, backend=backend, split_check_every=8)
        for i in range(2000):
            live.insert(MemoryEntry(z=torch.from_numpy(z[i]), id=str(i)))
        live.check()
        v = live.live_view()
        trees.append(([sorted(v.slot_row[v.entry_start[i]: v.entry_start[i] + v.entry_count[i]].tolist())
                       for i in v.leaves()], v.centroid[: v.num_nodes].copy(), live._rng.integers(1 << 62)))
    assert len(trees[0][0]) >= 20  # many splits happened
    assert trees[0][0] == trees[1][0]
    np.testing.assert_allclose(trees[0][1], trees[1][1], atol=1e-5)
    assert trees[0][2] == trees[1][2]


def test_batched_search_of_a_live_tree_matches_single_searches(data):
    z, q = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:800], ids=[str(i) for i in range(800)])
    r = ConeTreeRetriever(live, beam_width=2, count_hits=False)
    batch = r.search(torch.from_numpy(q[:4]), 5)
    assert batch.scores.shape == (4, 5) and batch.vectors.shape == (4, 5, z.shape[1])
    for i in range(4):
        one = r.search(q[i], 5)
        assert batch.entries[i].ids == one.entries[0].ids
        torch.testing.assert_close(batch.vectors[i], one.vectors[0])


@pytest.mark.parametrize("new_branches", [False, True])
def test_one_call_insertion_writes_what_the_step_by_step_path_writes(data, new_branches, monkeypatch):
    """place_and_write (descent, slot, path centroids in one kernel call; insert_arrays: runs of them with the
    publication and split check, place_and_write_many) against the descent kernel followed by the Python
    commit: the same slots, rows, counts, sums and centroids, bit for bit, through splits, region moves, new
    branches and near-duplicates, by insert and by insert_arrays."""
    pytest.importorskip("numba")
    z, _ = data
    dups = z[:40].copy()  # within dedup_dist (1e-4) of stored entries: the duplicate path
    dups[:, 1] += np.float32(1e-6)
    views, fast_calls, slow_rows = [], [], []
    for fast in (True, False):
        live = LiveConeTree(z.shape[1], SMALL, new_branches=new_branches)
        if fast:  # count what the kernels wrote: insert's one call, insert_arrays' runs (all but its slow rows)
            orig, orig_slow = live._write_fast, live._insert_slow

            def counting(*a, orig=orig):
                out = orig(*a)
                fast_calls.append(out[0] >= 0)
                return out

            def slow(*a, orig_slow=orig_slow):
                slow_rows.append(a[1])
                return orig_slow(*a)

            monkeypatch.setattr(live, "_write_fast", counting)
            monkeypatch.setattr(live, "_insert_slow", slow)
        else:  # the descent kernel, then Python, for every row
            monkeypatch.setattr(live, "_write_fast", lambda zin, *a, live=live: (-1, None, live._check_z(zin)))
            monkeypatch.setattr(live, "_insert_run", lambda many, z, first, chunk, out, live=live:
                                live._insert_rows(z, first, chunk, out))
        for i in range(600):
            live.insert(MemoryEntry(z=torch.from_numpy(z[i]), id=f"e{i}"))
        live.insert_arrays(z[600:1400], ids=[f"e{i}" for i in range(600, 1400)])
        for i, d in enumerate(dups):
            live.insert(MemoryEntry(z=torch.from_numpy(d), id=f"d{i}"))
        live.check()
        v = live.live_view()
        views.append((v, live.table.count[: len(live.table)].copy()))
    (a, ca), (b, cb) = views
    kernel_rows = sum(fast_calls) + 800 - len(slow_rows)
    assert kernel_rows > 1000 and not all(fast_calls) and slow_rows  # most went through the kernels, some could not
    assert a.num_nodes == b.num_nodes and a.slot_end == b.slot_end
    np.testing.assert_array_equal(ca, cb)
    assert ca.max() > 1  # the near-duplicates were merged into stored entries
    for name in ("entry_start", "entry_count", "entry_cap", "child_start", "child_count", "depth"):
        np.testing.assert_array_equal(getattr(a, name)[: a.num_nodes], getattr(b, name)[: b.num_nodes], err_msg=name)
    for name in ("centroid", "sums", "snorm", "omega"):
        np.testing.assert_array_equal(getattr(a, name)[: a.num_nodes], getattr(b, name)[: b.num_nodes], err_msg=name)
    np.testing.assert_array_equal(a.zbuf[: a.slot_end], b.zbuf[: b.slot_end])
    np.testing.assert_array_equal(a.slot_row[: a.slot_end], b.slot_row[: b.slot_end])


def test_bad_vectors_are_refused_and_leave_the_tree_as_it_was(data):
    z, _ = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:300])
    before = live.live_view().centroid.copy()
    for t in (0, 1, 40):
        for bad in (float("nan"), float("inf")):
            x = z[300].copy()
            x[t] = bad
            with pytest.raises(ValueError, match=r"finite \[65\] Lorentz vector"):
                live.insert(MemoryEntry(z=torch.from_numpy(x), id="bad"))
            with pytest.raises(ValueError, match=r"finite \[65\] Lorentz vector"):
                live.insert_arrays(np.stack([z[301], x]))
    with pytest.raises(ValueError, match=r"\[B, 65\]"):
        live.insert_arrays(z[300:302, :64])
    assert len(live) == 300
    live.check()
    np.testing.assert_array_equal(live.live_view().centroid, before)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_insert_many_builds_the_tree_insert_builds(data, backend):
    """insert_many (stretches of rows per kernel call on numba) against one insert call per entry: the same
    slots, entries, counts, sums and centroids, bit for bit, through splits, region moves and near-duplicates
    (a batch keeps a merged duplicate's row, unreachable, so rows are compared through the entries' ids); the
    entries' fields come back as they went in."""
    z, _ = data
    dups = z[:30].copy()
    dups[:, 1] += np.float32(1e-6)  # within dedup_dist of stored entries
    zz = np.concatenate([z[:1200], dups, z[1200:1300]])
    ents = [MemoryEntry(z=torch.from_numpy(zz[i]), id=f"e{i}", subgoal=f"sg{i % 7}", step=i) for i in range(len(zz))]
    got = []
    for many in (False, True):
        live = LiveConeTree(z.shape[1], SMALL, backend=backend)
        if many:
            rows = np.concatenate([live.insert_many(ents[a:a + 100]) for a in range(0, len(ents), 100)])
        else:
            rows = np.array([live.insert(e) for e in ents])
        live.check()
        v = live.live_view()
        ids = live.table.ids
        slots = [ids[int(r)] for r in v.slot_row[: v.slot_end] if r >= 0]
        count = {ids[int(r)]: int(live.table.count[int(r)]) for r in v.slot_row[: v.slot_end] if r >= 0}
        got.append((v, [ids[int(r)] for r in rows], slots, count, live))
    (a, ia, sa, ca, _), (b, ib, sb, cb, lb) = got
    assert ia == ib and sa == sb and ca == cb
    assert max(ca.values()) > 1 and len(ca) < len(ents)  # near-copies merged into stored entries
    for name in ("entry_start", "entry_count", "child_start", "child_count", "centroid", "sums"):
        np.testing.assert_array_equal(getattr(a, name)[: a.num_nodes], getattr(b, name)[: b.num_nodes], err_msg=name)
    assert lb.insert_many([]).size == 0
    e = lb.table.entry(5)
    assert (e.id, e.subgoal, e.step) == ("e5", "sg5", 5)


def test_insert_many_refuses_a_bad_batch_whole(data):
    z, _ = data
    live = LiveConeTree(z.shape[1], SMALL)
    live.insert_arrays(z[:50])
    good = [MemoryEntry(z=torch.from_numpy(z[i]), id=f"g{i}") for i in range(50, 55)]
    bad_z = z[55].copy()
    bad_z[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        live.insert_many([*good, MemoryEntry(z=torch.from_numpy(bad_z), id="nan")])
    with pytest.raises(ValueError, match="dimension"):
        live.insert_many([*good, MemoryEntry(z=torch.zeros(5), id="short")])
    with pytest.raises(ValueError, match="MemoryEntry"):
        live.insert_many([*good, z[56]])
    assert len(live) == 50
    live.check()


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_insert_reads_any_entry_z_as_its_float32_values(data, backend):
    """insert takes the entry's z as a view where it can (float32 on the CPU, no autograd) and converts it
    otherwise (a tensor that requires grad, a strided view); float64 put on the entry after construction is read
    in float64: the same tree, bit for bit, as plain float32 entries (the values are float32's); a z of another
    length is refused by name."""
    z, _ = data
    zz = z[:400]
    views = []
    for variant in ("plain", "grad", "strided", "float64"):
        live = LiveConeTree(z.shape[1], SMALL, backend=backend)
        for i, x in enumerate(zz):
            e = MemoryEntry(z=torch.from_numpy(x.copy()), id=f"e{i}")
            if variant == "grad":
                e.z = e.z.clone().requires_grad_(True)
            elif variant == "strided":
                e.z = torch.from_numpy(np.repeat(x[:, None], 2, axis=1))[:, 1]
                assert not e.z.is_contiguous()
            elif variant == "float64":
                e.z = e.z.double()
            live.insert(e)
        live.check()
        views.append(live.live_view())
    a = views[0]
    for b in views[1:]:
        for name in ("entry_count", "child_count", "centroid", "sums"):
            np.testing.assert_array_equal(getattr(a, name)[: a.num_nodes], getattr(b, name)[: b.num_nodes],
                                          err_msg=name)
        np.testing.assert_array_equal(a.zbuf[: a.slot_end], b.zbuf[: b.slot_end])
    e = MemoryEntry(z=torch.from_numpy(z[500]), id="x")
    e.z = torch.zeros(z.shape[1] - 1)
    with pytest.raises(ValueError, match=rf"finite \[{z.shape[1]}\] Lorentz vector, got shape \({z.shape[1] - 1},\)"):
        live.insert(e)
    assert len(live) == len(zz)


def test_the_kernel_lift_is_the_hyperboloid_lift(data):
    """lift_row (one insert's lift, in the kernel) against the float64 formula z_0 = sqrt(1/c + |z_s|^2): equal to
    rounding, for float32 and float64 input; the float32 copy is time-flipped; a NaN or Inf anywhere is refused;
    lift_rows gives the rows lift_row gives and names the first bad row."""
    pytest.importorskip("numba")
    from echo_vla.memory._live_nb import lift_row, lift_rows

    z, _ = data
    c = 0.7
    x = z[:64].astype(np.float32)
    x[:, 0] = 123.0  # a stale time coordinate: recomputed, not kept
    ref = x.astype(np.float64)
    ref[:, 0] = np.sqrt(1.0 / c + (ref[:, 1:] ** 2).sum(1))
    out, outf = np.empty_like(ref), np.empty(x.shape, np.float32)
    assert lift_rows(x, c, out, outf) == -1
    np.testing.assert_allclose(out, ref, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(outf[:, 1:], x[:, 1:])
    np.testing.assert_array_equal(outf[:, 0], -ref[:, 0].astype(np.float32))
    one, onef = np.empty(x.shape[1]), np.empty(x.shape[1], np.float32)
    for i in (0, 17, 63):
        assert lift_row(x[i].astype(np.float64), c, one, onef)
        np.testing.assert_array_equal(one, out[i])  # the same bits from float64 input
    bad = x.copy()
    bad[5, 0], bad[9, 3] = np.nan, np.inf
    assert lift_rows(bad, c, out, outf) == 5
    assert not lift_row(bad[9], c, one, onef)
