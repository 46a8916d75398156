"""The int8 leaf-code scan of the numba search: its error bound holds, and it returns the plain scan's hits.

Also the lazy trace dict of a kernel search reads like the eager one everywhere.
"""

import copy
import json
import pickle

import numpy as np
import pytest

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable
from echo_vla.memory.beam import SearchTrace, beam_search_kernel, beam_search_numpy, leaf_codes
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

ALT = SyntheticConfig(dim=129, branching=(6, 10, 12), spread=(0.8, 0.4, 0.25), instance_spread=0.08, latent_dims=4,
                      latent_spread=0.2, instance_radius=2.5, radius_jitter=0.3)


@pytest.fixture(scope="module", params=["echo", "alt"])
def case(request):
    cfg, hseed = (SyntheticConfig(dim=129), 0) if request.param == "echo" else (ALT, 7)
    z, _ = synthetic_memories(6000, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(30, cfg, seed=1, hierarchy_seed=hseed)
    tree = ConeTree.build(EntryTable.from_arrays(z), ConeTreeConfig(leaf_capacity=256, min_split_size=32, seed=0))
    return tree, q


def test_code_estimate_error_is_within_its_bound(case):
    """|est_r - <z_r, q>_L| <= slack_r |q_s| + 1e-6 z_r,0 q_0 for every row and query (beam.code_error_slack),
    with est computed in float32 as the kernel does."""
    tree, q = case
    lc = tree.search_codes()
    z = tree.table.z
    leaf_of_row = np.zeros(len(z), np.int64)
    for leaf in np.nonzero(tree.is_leaf)[0]:
        leaf_of_row[tree.entry_start[leaf]: tree.entry_start[leaf] + tree.entry_count[leaf]] = leaf
    for x in q:
        qs = x[1:].astype(np.float32)
        q0 = float(np.sqrt(1.0 + float(qs.astype(np.float64) @ qs)))
        exact = z[:, 1:].astype(np.float64) @ qs.astype(np.float64) - z[:, 0].astype(np.float64) * q0
        muq = (lc.leaf_mu[leaf_of_row] @ qs).astype(np.float64)
        est = muq + lc.scale.astype(np.float64) * (lc.codes.astype(np.float32) @ qs) - lc.x0.astype(np.float64) * q0
        bound = lc.slack.astype(np.float64) * np.linalg.norm(qs.astype(np.float64)) + 1e-6 * lc.x0 * q0
        assert np.all(np.abs(est - exact) <= bound)
        assert np.median(bound) < 0.05 * np.median(np.abs(exact))  # tight enough to prune


def test_codes_round_trip_and_shapes(case):
    tree, _ = case
    lc = leaf_codes(tree.table.z, tree.is_leaf, tree.entry_start, tree.entry_count)
    n, d = tree.table.z.shape
    assert lc.codes.shape == (n, d - 1) and lc.codes.dtype == np.int8 and np.abs(lc.codes).max() <= 127
    assert lc.leaf_mu.shape == (tree.num_nodes, d - 1) and np.all(lc.leaf_mu[~tree.is_leaf] == 0)
    np.testing.assert_array_equal(lc.x0, tree.table.z[:, 0])
    again = tree.search_codes()
    assert again is tree.search_codes()  # made once
    for a, b in zip(lc, again, strict=True):
        np.testing.assert_array_equal(a, b)  # deterministic


class _NoCodes:
    """The tree's read view without ``search_codes``: the kernel scans ``z`` (as for a live view)."""

    def __init__(self, tree):
        self._t = tree

    def __getattr__(self, name):
        if name == "search_codes":
            raise AttributeError(name)
        return getattr(self._t, name)

    def __len__(self):
        return len(self._t)


@pytest.mark.parametrize("rank", ["distance", "cone", "phi"])
def test_code_scan_returns_the_plain_scans_hits(case, rank):
    pytest.importorskip("numba")
    tree, q = case
    kern = ConeTreeRetriever(tree, backend="numba")._kernel
    plain = _NoCodes(tree)
    for bw in (1, 2, 3, 5, 8):
        for k in (1, 10, 37):
            for x in q:
                a = beam_search_kernel(kern, tree, x, k, beam_width=bw, rank=rank, trace=True)
                b = beam_search_kernel(kern, plain, x, k, beam_width=bw, rank=rank, trace=True)
                c = beam_search_numpy(tree, x, k, beam_width=bw, rank=rank, trace=True)
                np.testing.assert_array_equal(a[0], b[0])
                np.testing.assert_array_equal(a[0], c[0])
                np.testing.assert_array_equal(a[3], tree.table.z[a[0]])  # the kernel's copy of the hits' z
                np.testing.assert_array_equal(b[3], tree.table.z[a[0]])
                np.testing.assert_allclose(a[1], c[1], rtol=1e-9)
                assert a[2]["leaves"] == c[2]["leaves"] and a[2]["candidates"] == c[2]["candidates"]
                for da, dc in zip(a[2]["depths"], c[2]["depths"], strict=True):
                    assert da["nodes"] == dc["nodes"] and da["selected"] == dc["selected"]
                    assert da["inside"] == dc["inside"]
                    np.testing.assert_allclose(da["phi"], dc["phi"], atol=1e-5)
                    np.testing.assert_allclose(da["omega"], dc["omega"])


def test_lazy_trace_reads_like_a_dict(case):
    pytest.importorskip("numba")
    tree, q = case
    r = ConeTreeRetriever(tree, beam_width=3, count_hits=False, backend="numba")
    eager = beam_search_numpy(tree, q[0], 10, beam_width=3, rank="cone")[2]

    def fresh() -> SearchTrace:
        t = r.search(q[0], 10).trace[0]
        assert isinstance(t, SearchTrace) and isinstance(t, dict)
        return t

    def same(d: dict) -> None:
        assert list(d) == list(eager)
        assert [x["nodes"] for x in d["depths"]] == [x["nodes"] for x in eager["depths"]]

    same(dict(fresh()))
    same({**fresh()})
    same(fresh().copy())
    same(copy.deepcopy(fresh()))
    same(pickle.loads(pickle.dumps(fresh())))
    same(json.loads(json.dumps(fresh())))
    same(fresh() | {})
    same({} | fresh())
    t = fresh()
    assert t.get("depths") and len(t) == len(eager) and "depths" in t
    assert list(t.keys()) == list(eager) and len(list(t.items())) == len(eager)
    assert fresh() == fresh() and not (fresh() != fresh())
    assert "depths" in repr(fresh()) and "'nodes'" in repr(fresh())
    assert ConeTreeRetriever(tree, beam_width=3, count_hits=False, trace=False).search(q[0], 10).trace[0]["depths"] == []


def test_numba_codes_equal_the_numpy_codes(case):
    pytest.importorskip("numba")
    tree, _ = case
    args = (tree.table.z, tree.is_leaf, tree.entry_start, tree.entry_count)
    a, b = leaf_codes(*args, backend="numpy"), leaf_codes(*args, backend="numba")
    for name in ("codes", "scale", "x0", "leaf_mu"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(a.slack, b.slack, rtol=1e-6)  # norms summed in another order


def test_codes_coded_by_two_threads_equal_one_thread(case):
    """From split_rows rows on, two threads each code the leaves of half the rows into the same arrays: every
    array equals the one-thread result, bit for bit (each leaf's arithmetic is the same, in one thread)."""
    nb = pytest.importorskip("echo_vla.memory._beam_nb")
    from echo_vla.memory.beam import code_gamma

    tree, _ = case
    leaves = np.nonzero(tree.is_leaf)[0]
    assert leaves.size >= 2
    args = (tree.table.z, leaves, tree.entry_start, tree.entry_count, tree.num_nodes, code_gamma(tree.dim - 1))
    one = nb.quantize_leaves(*args, split_rows=len(tree) + 1)
    two = nb.quantize_leaves(*args, split_rows=1)
    for name, x, y in zip(("codes", "scale", "slack", "leaf_mu", "x0"), one, two, strict=True):
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert np.count_nonzero(two[1]) == len(tree)  # every row coded (a scale is never 0)


def test_prefetching_code_scan_gives_the_exact_integer_dot_products():
    """_idots_ahead (the leaf scan of int8 codes against the int16 query that prefetches the next rows, across
    into the next leaf) returns the exact dot products for every leaf length and look-ahead, at the end of
    the array too, at the largest codes and query the grid allows; and on this install the prefetch is the
    LLVM hint, not the no-op fallback."""
    nb = pytest.importorskip("echo_vla.memory._beam_nb")
    from numba import njit

    assert nb.HAVE_PREFETCH

    @njit
    def scan(a, lo, hi, x, nlo, nhi, ahead):
        out = np.empty(max(hi - lo, 1), np.int32)
        nb._idots_ahead(a, lo, hi, x, out, nlo, nhi, ahead)
        return out[: hi - lo]

    rng = np.random.default_rng(3)
    codes = rng.integers(-127, 128, (300, 512)).astype(np.int8)
    codes[7] = -127  # the extreme rows: |sum| = 512 * 127 * 16383, inside int32
    codes[8] = 127
    x = rng.integers(-16383, 16384, 512).astype(np.int16)
    x[:] = np.where(np.arange(512) % 3 == 0, x, 16383)
    exact = codes.astype(np.int64) @ x.astype(np.int64)
    for lo, hi, nlo, nhi in ((0, 40, 200, 260), (260, 300, 0, 0), (10, 11, 299, 300), (0, 0, 5, 9), (120, 300, 0, 30)):
        for ahead in (0, 1, 8, 64):
            np.testing.assert_array_equal(scan(codes, lo, hi, x, nlo, nhi, ahead), exact[lo:hi])
    far = np.full((1, 512), 127, np.int8)
    np.testing.assert_array_equal(scan(far, 0, 1, np.full(512, 16383, np.int16), 0, 0, 8), [512 * 127 * 16383])


def test_integer_query_error_is_within_its_bound():
    """quantize_query: qs ~= step * qi on a grid of <= 16,383 levels (fewer where int32 sums would overflow),
    and |c . qs - step (c . qi)| <= err for int8 code rows c, the worst-case rows included."""
    nb = pytest.importorskip("echo_vla.memory._beam_nb")
    rng = np.random.default_rng(5)
    for n, scale in ((512, 1.0), (128, 1e-20), (512, 1e20), (40000, 3.0)):
        qs = (rng.standard_normal(n) * scale).astype(np.float32)
        qi, step, err = nb.quantize_query(qs)
        levels = min(16383, (2 ** 31 - 1) // (127 * n))
        assert np.abs(qi.astype(np.int64)).max() == levels and 127 * n * levels < 2 ** 31
        codes = np.vstack([rng.integers(-127, 128, (200, n)), np.sign(qs - step * qi)[None] * 127,
                           np.full((1, n), 127)]).astype(np.int8)
        exact = codes.astype(np.float64) @ qs.astype(np.float64)
        approx = step * (codes.astype(np.float64) @ qi.astype(np.float64))
        assert np.all(np.abs(exact - approx) <= err)
        assert err <= 127 * np.sqrt(n) * np.sqrt(n) * step  # never looser than the grid's worst case
    qi, step, err = nb.quantize_query(np.zeros(16, np.float32))
    assert not qi.any() and err == 0.0
