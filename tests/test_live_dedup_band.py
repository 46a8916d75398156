"""The near-duplicate band of live insertion (``lorentz_np.x0_band``): which stored rows a new point's
near-duplicate check reads whole, and that the check still finds every near-duplicate."""

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable, LiveConeTree, MemoryEntry
from echo_vla.memory.lorentz_np import dist_rows, x0_band, x0_deviation
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories
from search_backends import backends

CFG = SyntheticConfig(dim=65)


@pytest.mark.parametrize("c", [1.0, 0.3])
def test_every_point_within_tol_has_its_stored_x0_in_the_band(c):
    rng = np.random.default_rng(0)
    tol = 1e-3
    for radius in (0.0, 1e-3, 0.5, 3.0, 6.0):
        u = rng.standard_normal((200, 64))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        z = G.expmap0(torch.from_numpy(u * radius), c=c).numpy()  # float64 on the hyperboloid
        for zi in z[:20]:
            # points at distance < tol in random directions, stored as float32 rows as the live tree stores them
            v = rng.standard_normal((300, 65))
            v[:, 0] = 0.0
            zt = torch.from_numpy(zi).expand(300, -1)
            v = G.project_tangent(zt, torch.from_numpy(v), c=c)
            norm = torch.sqrt(torch.clamp(G.inner(v, v), min=1e-30))
            v = v / norm[:, None] * torch.from_numpy(rng.uniform(0, tol, 300))[:, None]
            x = G.expmap(zt, v, c=c).numpy().astype(np.float32)
            d = dist_rows(x, zi, c)
            assert (d < tol * 1.001).all()
            lo, hi = x0_band(float(zi[0]), tol, c, 2.0 * x0_deviation(x, c) + 1e-6)
            x0 = x[:, 0].astype(np.float64)
            inside = d < tol
            assert np.all((x0[inside] >= lo) & (x0[inside] <= hi)), radius


def test_the_band_holds_few_of_a_leafs_rows():
    """What it saves: on the benchmark's kind of memories the band around a new point holds a few percent of
    a leaf's entries at most (their radius differs by more than 2 * dedup_dist)."""
    z, _ = synthetic_memories(4000, CFG, seed=0)
    tree = ConeTree.build(EntryTable.from_arrays(z), ConeTreeConfig())
    slack = 2.0 * x0_deviation(tree.table.z) + 1e-6
    q, _ = synthetic_memories(50, CFG, seed=1)
    fractions = []
    for qi in q:
        qz = qi.astype(np.float64)
        qz[0] = np.sqrt(1.0 + qz[1:] @ qz[1:])
        lo, hi = x0_band(float(qz[0]), 1e-4, 1.0, slack)
        x0 = tree.table.z[:, 0].astype(np.float64)
        fractions.append(np.mean((x0 >= lo) & (x0 <= hi)))
    assert np.mean(fractions) < 0.02, np.mean(fractions)


@pytest.mark.parametrize("backend", backends())
def test_near_duplicates_are_merged_even_when_stored_rows_are_off_the_hyperboloid(backend):
    """Rows whose stored x_0 is off the value dist_rows lifts from their space part (a caller's rows): the band
    widens by what from_tree measures, and every near-duplicate is still merged, none of the others."""
    z, _ = synthetic_memories(3000, CFG, seed=2)
    off = z.copy()
    off[:, 0] *= np.float32(1.0 + 3e-4)  # far more than float32 rounding, far less than the entries' spread
    tree = ConeTree.build(EntryTable.from_arrays(off, ids=[str(i) for i in range(len(off))]),
                          ConeTreeConfig(dedup_dist=1e-4))
    live = LiveConeTree.from_tree(tree, backend=backend)
    assert live._x0_slack >= 2.9e-4
    rng = np.random.default_rng(3)
    picks = rng.choice(len(z), 40, replace=False)
    near = z[picks].copy()
    near[:, 1] += np.float32(2e-5)  # within dedup_dist of the stored entry's space part
    far = z[picks].copy()
    far[:, 1] += np.float32(5e-3)  # outside it
    for i, (a, b) in enumerate(zip(near, far, strict=True)):
        row = live.insert(MemoryEntry(z=torch.from_numpy(a), id=f"near{i}"))
        assert live.table.ids[row] == str(picks[i])  # merged into the stored entry it duplicates
        row = live.insert(MemoryEntry(z=torch.from_numpy(b), id=f"far{i}"))
        assert live.table.ids[row] == f"far{i}"
    assert len(live) == len(z) + 40


def test_both_backends_merge_the_same_near_duplicates():
    if "numba" not in backends():
        pytest.skip("numba not installed")
    z, _ = synthetic_memories(2500, CFG, seed=4)
    tree = ConeTree.build(EntryTable.from_arrays(z[:2000]), ConeTreeConfig())
    new = np.concatenate([z[2000:], z[:300] + np.float32(1e-6) * np.eye(1, 65, 3, dtype=np.float32)])
    out = {}
    for backend in ("numpy", "numba"):
        live = LiveConeTree.from_tree(tree, backend=backend)
        rows = live.insert_arrays(new, ids=[f"n{i}" for i in range(len(new))])
        out[backend] = [live.table.ids[r] for r in rows]
    assert out["numpy"] == out["numba"]
    # the 300 shifted copies merge into their originals, but for the few whose Eq. 4 descent (which follows the
    # cones, not the nearest entry) ends in another leaf: 3 here, the same 3 as the full-leaf scan this replaced
    assert sum(i.startswith("n") for i in out["numpy"]) == 503
