"""Retrievers: beam search vs exact Lorentz kNN, scores, traces, batches, Euclidean baseline."""

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.memory import (
    ConeTree,
    ConeTreeConfig,
    ConeTreeRetriever,
    EntryTable,
    EuclideanKNN,
    HyperbolicKNN,
    Retriever,
)
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

CFG = SyntheticConfig(dim=129)


@pytest.fixture(scope="module")
def tree():
    z, path = synthetic_memories(4000, CFG, seed=0)
    table = EntryTable.from_arrays(z, subgoal=[f"sg{p}" for p in path[:, 2]])
    return ConeTree.build(table, ConeTreeConfig(leaf_capacity=256, min_split_size=32))


@pytest.fixture(scope="module")
def queries():
    return torch.from_numpy(synthetic_memories(40, CFG, seed=1)[0])


def test_exact_knn_matches_brute_force_geometry(tree, queries):
    knn = HyperbolicKNN(tree, count_hits=False)
    z = torch.from_numpy(tree.z)
    for q in queries[:5]:
        res = knn.search(q, 10)
        d = G.dist(z, q.expand_as(z))
        ref = torch.argsort(d)[:10]
        assert res.entries[0].ids == [tree.table.ids[int(i)] for i in ref]
        torch.testing.assert_close(res.scores[0], torch.exp(-d[ref]), atol=1e-5, rtol=1e-4)


def _recall(tree, queries, **kw):
    exact = HyperbolicKNN(tree, count_hits=False)
    beam = ConeTreeRetriever(tree, count_hits=False, **kw)
    recalls = []
    for q in queries:
        truth = set(exact.search(q, 10).entries[0].ids)
        recalls.append(len(truth & set(beam.search(q, 10).entries[0].ids)) / 10)
    return float(np.mean(recalls))


def test_beam_search_recall_grows_with_the_beam(tree, queries):
    r = {bw: _recall(tree, queries, beam_width=bw) for bw in (1, 3, 12)}
    print(r)
    assert r[1] < r[3] < r[12]
    assert r[3] >= 0.6 and r[12] >= 0.95


def test_wide_beam_equals_exact(tree, queries):
    exact = HyperbolicKNN(tree, count_hits=False)
    wide = ConeTreeRetriever(tree, beam_width=tree.num_nodes, count_hits=False)
    for q in queries[:5]:
        a, b = exact.search(q, 10), wide.search(q, 10)
        assert a.entries[0].ids == b.entries[0].ids
        torch.testing.assert_close(a.scores, b.scores)


def test_scores_vectors_and_trace_are_consistent(tree, queries):
    r = ConeTreeRetriever(tree, beam_width=3, count_hits=False)
    q = queries[0]
    res = r.search(q, 5)  # one query is a batch of one
    assert res.scores.shape == (1, 5) and res.vectors.shape == (1, 5, tree.dim)
    assert len(res.entries) == len(res.trace) == 1
    scores, vectors = res.scores[0], res.vectors[0]
    assert bool((scores > 0).all() and (scores <= 1).all())
    assert bool((scores[:-1] >= scores[1:]).all())  # best first
    torch.testing.assert_close(scores, G.similarity(q.expand(5, -1), vectors), atol=1e-5, rtol=1e-4)
    for e, v in zip(res.entries[0], vectors, strict=True):
        assert torch.equal(e.z, v)
    entries, _, traces = res[:3]
    trace = traces[0]
    assert trace["depths"] and len(trace["depths"][0]["selected"]) == tree.child_count[0]
    first = trace["depths"][0]
    nodes = torch.from_numpy(tree.centroid[first["nodes"]].copy())
    phi = G.exterior_angle(nodes, q.expand_as(nodes))
    np.testing.assert_allclose(first["phi"], phi.numpy(), atol=1e-3)
    np.testing.assert_allclose(first["omega"], G.half_aperture(nodes).numpy(), atol=1e-5)
    # the selected children are the contained ones first, then the smallest phi
    key = [(not ins, p) for ins, p in zip(first["inside"], first["phi"], strict=True)]
    chosen = sorted(k for k, s in zip(key, first["selected"], strict=True) if s)
    rest = sorted(k for k, s in zip(key, first["selected"], strict=True) if not s)
    assert not rest or chosen[-1] <= rest[0]
    assert sum(first["selected"]) == min(3, len(key))


def test_search_result_is_a_four_field_record_with_float32_tensors(tree, queries):
    """scores and vectors come back as float32 tensors (built on first read from the search's arrays), the
    result unpacks and slices like the named tuple it replaced, and survives pickling; both backends, one
    query and a batch, give the hits' stored z as vectors."""
    import pickle

    backends = ["numpy"] + (["numba"] if ConeTreeRetriever(tree).backend == "numba" else [])
    for backend in backends:
        r = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend=backend)
        for q in (queries[1], queries[:3]):
            res = r.search(q, 4)
            assert res.scores.dtype == torch.float32 and res.vectors.dtype == torch.float32
            assert res.scores is res.scores and res.vectors is res.vectors  # built once
            for b, hits in enumerate(res.entries):
                np.testing.assert_array_equal(res.vectors[b].numpy(), tree.table.z[hits.rows])
            entries, scores, trace, vectors = res
            assert entries is res.entries and scores is res.scores and vectors is res.vectors
            assert len(res) == 4 and res[1] is res.scores and res[:3][2] is res.trace
            back = pickle.loads(pickle.dumps(res))
            assert torch.equal(back.scores, res.scores) and torch.equal(back.vectors, res.vectors)
            assert back.entries[0].ids == res.entries[0].ids
            assert "SearchResult(" in repr(res)


def test_bad_first_coordinate_is_rejected(tree):
    """The time coordinate is not read by the beam search (it recomputes it from the spatial part), but a
    NaN there is still refused: the query check covers every coordinate."""
    r = ConeTreeRetriever(tree)
    q = np.zeros(tree.dim, np.float32)
    q[0] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf"):
        r.search(q, 3)


def test_batched_search_matches_single(tree, queries):
    r = ConeTreeRetriever(tree, beam_width=3, count_hits=False)
    batch = r.search(queries[:4], 6)
    assert batch.scores.shape == (4, 6) and batch.vectors.shape == (4, 6, tree.dim)
    for i in range(4):
        one = r.search(queries[i], 6)
        assert batch.entries[i].ids == one.entries[0].ids
    knn = HyperbolicKNN(tree, count_hits=False)
    kb = knn.search(queries[:3], 4)
    assert [kb.entries[i].ids for i in range(3)] == [knn.search(queries[i], 4).entries[0].ids for i in range(3)]


def test_every_retriever_is_a_retriever_and_answers_in_batches(tree, queries):
    flat = EuclideanKNN(G.logmap0(torch.from_numpy(tree.z)), tree, count_hits=False)
    for r in (ConeTreeRetriever(tree, count_hits=False), HyperbolicKNN(tree, count_hits=False), flat):
        assert isinstance(r, Retriever)
        q = queries[0] if r is not flat else G.logmap0(queries[0])
        res = r.search(q, 3)
        assert res.scores.shape == (1, 3) and res.vectors.shape == (1, 3, tree.dim)
        assert len(res.entries) == len(res.trace) == 1 and len(res.entries[0]) == 3


def test_hits_are_counted(tree, queries):
    before = tree.table.hits.copy()
    ConeTreeRetriever(tree, beam_width=3).warmup()
    assert (tree.table.hits == before).all()  # warm-up counts nothing
    res = ConeTreeRetriever(tree, beam_width=3).search(queries[0], 3)
    rows = [tree.table.index_of(i) for i in res.entries[0].ids]
    assert (tree.table.hits[rows] == before[rows] + 1).all()
    tree.table.hits[:] = before


def test_euclidean_knn(tree, queries):
    v = G.logmap0(torch.from_numpy(tree.z))
    knn = EuclideanKNN(v, tree, count_hits=False)
    q = G.logmap0(queries[0])
    res = knn.search(q, 7)
    d = torch.linalg.norm(v - q, dim=1)
    ref = torch.argsort(d)[:7]
    assert res.entries[0].ids == [tree.table.ids[int(i)] for i in ref]
    torch.testing.assert_close(res.scores[0], torch.exp(-d[ref]), atol=1e-5, rtol=1e-4)
    assert res.vectors.shape == (1, 7, tree.dim)


def test_bad_queries_are_rejected(tree):
    r = ConeTreeRetriever(tree)
    with pytest.raises(ValueError, match="query must be"):
        r.search(torch.zeros(5), 3)
    with pytest.raises(ValueError, match="NaN"):
        r.search(torch.full((tree.dim,), float("nan")), 3)
    # one bad coordinate, in a single query (checked through q . q) and in a batch (the full check)
    for bad in (float("nan"), float("inf"), -float("inf")):
        q = np.zeros(tree.dim, np.float32)
        q[7] = bad
        with pytest.raises(ValueError, match="NaN or Inf"):
            r.search(q, 3)
        with pytest.raises(ValueError, match="NaN or Inf"):
            r.search(np.stack([np.zeros(tree.dim, np.float32), q]), 3)
    # finite, but |q|^2 overflows float32 (the search's time coordinate would be inf): named, not "NaN"
    big = np.zeros(tree.dim, np.float32)
    big[1] = 1e20
    with pytest.raises(ValueError, match="too large for float32"):
        r.search(big, 3)
    with pytest.raises(ValueError, match="too large for float32"):
        r.search(np.stack([np.zeros(tree.dim, np.float32), big]), 3)
    big[1] = 1e18  # |q|^2 = 1e36 is still a float32: searched
    assert len(r.search(big, 3).entries[0]) == 3
    with pytest.raises(ValueError, match="k must be"):
        r.search(torch.zeros(tree.dim), 0)
    with pytest.raises(ValueError, match="beam_width"):
        ConeTreeRetriever(tree, beam_width=0)


def test_small_tree_falls_back_to_exact_when_leaves_hold_too_few():
    z, _ = synthetic_memories(30, CFG, seed=2)
    t = ConeTree.build(z, ConeTreeConfig(leaf_capacity=4, min_split_size=2))
    res = ConeTreeRetriever(t, beam_width=1, count_hits=False).search(torch.from_numpy(z[0]), 20)
    assert len(res.entries[0]) == 20 and res.trace[0]["fallback"]
    assert res.entries[0].ids == HyperbolicKNN(t, count_hits=False).search(torch.from_numpy(z[0]), 20).entries[0].ids


def test_numba_and_numpy_backends_agree(tree, queries):
    pytest.importorskip("numba")
    fast = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend="numba")
    ref = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend="numpy")
    same = 0
    for q in queries:
        a, b = fast.search(q, 10), ref.search(q, 10)
        same += a.entries[0].ids == b.entries[0].ids
        assert a.trace[0]["depths"][0]["nodes"] == b.trace[0]["depths"][0]["nodes"]
        np.testing.assert_allclose(a.trace[0]["depths"][0]["phi"], b.trace[0]["depths"][0]["phi"], atol=1e-4)
    assert same >= len(queries) - 1  # float32 summation order may flip one near-tie


def test_distance_ranking_ablation_agrees_across_backends(tree, queries):
    pytest.importorskip("numba")
    a = ConeTreeRetriever(tree, beam_width=2, count_hits=False, backend="numba", rank="distance")
    b = ConeTreeRetriever(tree, beam_width=2, count_hits=False, backend="numpy", rank="distance")
    same = sum(a.search(q, 10).entries[0].ids == b.search(q, 10).entries[0].ids for q in queries)
    assert same >= len(queries) - 1
    with pytest.raises(ValueError, match="rank"):
        ConeTreeRetriever(tree, rank="nope")


NO_SCIPY = r'''
import sys, warnings
sys.modules["scipy"] = None  # as in a fresh venv with echo-vla[fast] before scipy was declared
import numpy as np
from echo_vla.memory import ConeTreeConfig
from echo_vla.memory.retrieval import ConeTreeRetriever
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories
from echo_vla.memory.tree import ConeTree

z = synthetic_memories(300, SyntheticConfig(dim=17), seed=0)[0]
tree = ConeTree.build(z, ConeTreeConfig(leaf_capacity=32, min_split_size=8))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    auto = ConeTreeRetriever(tree)
    hits = auto.search(z[5], 4)
ref = ConeTreeRetriever(tree, backend="numpy").search(z[5], 4)
print(auto.backend, hits.entries[0].ids == ref.entries[0].ids, hits.entries[0].ids[0] == tree.table.ids[np.argmin(
    np.abs(tree.table.z - z[5]).sum(1))], [str(w.message) for w in caught if "numba" in str(w.message)][:1])
'''


def test_search_kernel_needs_no_scipy(tmp_path):
    """Defect 9: without scipy the first search failed ("scipy 0.16+ is required"). The kernel's dot products
    are now its own loops (no BLAS ``np.dot``), so it compiles without scipy and finds the same hits."""
    import os
    import subprocess
    import sys

    pytest.importorskip("numba")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))  # cold: the kernel must compile
    done = subprocess.run([sys.executable, "-c", NO_SCIPY], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    backend, same, found, warned = done.stdout.strip().splitlines()[-1].split(" ", 3)
    assert (backend, same, found) == ("numba", "True", "True")
    assert warned == "[]"


def test_default_cone_ranking_is_containment_then_distance(tree, queries):
    """rank="cone" (the default) puts children whose cone contains the query first, then orders by centroid
    distance: where no child cone contains a query it returns exactly the hits of rank="distance"."""
    default = ConeTreeRetriever(tree, beam_width=2, count_hits=False)
    assert default.rank == "cone"
    dist = ConeTreeRetriever(tree, beam_width=2, count_hits=False, rank="distance")
    for q in queries:
        a, b = default.search(q, 10), dist.search(q, 10)
        if not any(any(d["inside"]) for d in a.trace[0]["depths"]):
            assert a.entries[0].ids == b.entries[0].ids
        for d in a.trace[0]["depths"]:  # a selected child is never outranked by a contained one left out
            sel = [i for i, s in enumerate(d["selected"]) if s]
            left_inside = [i for i, (s, ins) in enumerate(zip(d["selected"], d["inside"], strict=True))
                           if ins and not s]
            assert not left_inside or all(d["inside"][i] for i in sel)
    assert ConeTreeRetriever(tree, rank="phi").rank == "phi"


def test_cone_ranking_agrees_across_backends(tree, queries):
    pytest.importorskip("numba")
    a = ConeTreeRetriever(tree, beam_width=2, count_hits=False, backend="numba", rank="cone")
    b = ConeTreeRetriever(tree, beam_width=2, count_hits=False, backend="numpy", rank="cone")
    same = sum(a.search(q, 10).entries[0].ids == b.search(q, 10).entries[0].ids for q in queries)
    assert same >= len(queries) - 1
