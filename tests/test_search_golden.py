"""Pins the distance-ranked search and the tree build: same seed, same tree; same tree and beam, same hits.

``tests/data/beam_golden.json`` was written by the code of commit 139f5d5 (before the search kernel was
rewritten) on demo-sized banks of both benchmark generators; EchoConfig searches with ``rank="distance"``, and
the demo's measured numbers depend on those hits. Regenerate it only for a deliberate change of results.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from echo_vla.memory import ConeTree, ConeTreeConfig, ConeTreeRetriever, EntryTable
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

GOLDEN = Path(__file__).parent / "data" / "beam_golden.json"
BEAMS = (1, 2, 3, 4, 8)
RANKS = ("distance", "cone")
# (generator config, hierarchy seed, N): the two generators of benchmarks/retrieval.py, at the demo's scale
CASES = {
    "echo_3000": (SyntheticConfig(dim=513), 0, 3000),
    "alt_5000": (SyntheticConfig(dim=513, branching=(6, 10, 12), spread=(0.8, 0.4, 0.25), instance_spread=0.08,
                                 latent_dims=4, latent_spread=0.2, instance_radius=2.5, radius_jitter=0.3), 7, 5000),
}


def case_data(name: str) -> tuple[np.ndarray, np.ndarray]:
    cfg, hseed, n = CASES[name]
    z, _ = synthetic_memories(n, cfg, seed=0, hierarchy_seed=hseed)
    q, _ = synthetic_memories(40, cfg, seed=1, hierarchy_seed=hseed)
    return z, q


def tree_digest(tree: ConeTree) -> str:
    """SHA-256 over every node array and the entry order of a tree."""
    h = hashlib.sha256()
    for key in ConeTree.ARRAY_KEYS:
        h.update(np.ascontiguousarray(getattr(tree, key)).tobytes())
    h.update("\n".join(tree.table.ids).encode())
    return h.hexdigest()


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_build_and_distance_ranked_hits_are_pinned(golden, name, backend):
    z, q = case_data(name)
    tree = ConeTree.build(EntryTable.from_arrays(z, ids=[str(i) for i in range(len(z))]), ConeTreeConfig(seed=0))
    rec = golden[name]
    assert tree_digest(tree) == rec["tree_sha256"], "the tree built for a seed changed"
    for rank in RANKS:
        for bw in BEAMS:
            r = ConeTreeRetriever(tree, beam_width=bw, count_hits=False, rank=rank, backend=backend)
            res = r.search(q, 10)
            want = rec["hits"][f"{rank}/{bw}"]
            assert [e.ids for e in res.entries] == want["ids"], (rank, bw)
            np.testing.assert_allclose(res.scores.double().numpy(), np.array(want["scores"]), rtol=1e-6, atol=0)
