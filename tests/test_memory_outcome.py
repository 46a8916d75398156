"""Episodic look-ahead (``OutcomeRetriever``, ``EchoConfig.lookahead="outcome"``): every match is answered
with the last sub-goal memory of the matched episode, one per episode, in the base retriever's order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import (
    ConeTree,
    ConeTreeConfig,
    ConeTreeRetriever,
    EntryTable,
    HyperbolicKNN,
    MemoryEntry,
    OutcomeRetriever,
    Retriever,
    outcome_rows,
)

N_EP, PER_EP, DIM = 40, 3, 17


def _entries(seed: int = 0) -> list[MemoryEntry]:
    """``N_EP`` episodes of ``PER_EP`` sub-goal memories at steps 5, 12, 30 (stored out of step order)."""
    g = torch.Generator().manual_seed(seed)
    z = G.expmap0(torch.randn(N_EP * PER_EP, DIM - 1, generator=g) * 0.6)
    steps = (30, 5, 12)
    return [MemoryEntry(z=z[i], instruction="t", subgoal=f"g{i % PER_EP}", episode_id=f"ep{i // PER_EP}",
                        step=steps[i % PER_EP], actions=torch.zeros(2, 2)) for i in range(N_EP * PER_EP)]


@pytest.fixture(scope="module")
def tree() -> ConeTree:
    return ConeTree.build(EntryTable.from_entries(_entries()), ConeTreeConfig(leaf_capacity=16, min_split_size=4))


def test_outcome_rows_picks_each_episodes_last_step():
    eps = ["a", "b", "a", "", "b", "a", ""]
    step = np.array([3, 9, 7, 1, 2, 7, 4])
    # a: rows 0, 2, 5 (steps 3, 7, 7: the tie goes to the later row 5); b: rows 1, 4 -> row 1; "" rows stay
    assert outcome_rows(eps, step).tolist() == [5, 1, 5, 3, 1, 5, 6]
    assert outcome_rows([], np.zeros(0)).tolist() == []
    with pytest.raises(ValueError, match="one value per row"):
        outcome_rows(["a"], np.array([1, 2]))


def test_outcome_retriever_equals_brute_force(tree):
    table = tree.table
    eps, steps = table.episode_id.to_list(), table.step
    last = outcome_rows(eps, steps)
    assert all(steps[last[r]] == 30 for r in range(len(table)))  # every episode ends at step 30
    exact = HyperbolicKNN(tree, count_hits=False)
    retr = OutcomeRetriever(exact, overfetch=PER_EP)  # enough hits for k episodes by construction
    assert isinstance(retr, Retriever)
    g = torch.Generator().manual_seed(1)
    for q in G.expmap0(torch.randn(10, DIM - 1, generator=g) * 0.6):
        res = retr.search(q, 5)
        # brute force: episodes in order of their best-matching memory, each read at its last memory
        d = G.dist(torch.from_numpy(table.z), q.expand(len(table), -1))
        order, want, want_scores = torch.argsort(d).tolist(), [], []
        for r in order:
            if last[r] not in want:
                want.append(int(last[r]))
                want_scores.append(float(torch.exp(-d[r])))
        assert res.entries[0].rows.tolist() == want[:5]
        assert len({e.episode_id for e in res.entries[0]}) == 5
        assert all(e.step == 30 for e in res.entries[0])
        torch.testing.assert_close(res.scores[0], torch.tensor(want_scores[:5]), atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(res.vectors[0], torch.from_numpy(table.z[want[:5]]))
        assert [int(last[r]) for r in res.trace[0]["matched_rows"]] == want[:5]


def test_outcome_retriever_over_the_cone_tree_batches_and_short_banks(tree):
    retr = OutcomeRetriever(ConeTreeRetriever(tree, count_hits=False, rank="distance", beam_width=3))
    g = torch.Generator().manual_seed(2)
    qs = G.expmap0(torch.randn(4, DIM - 1, generator=g) * 0.6)
    res = retr.search(qs, 4)
    assert res.scores.shape == (4, 4) and res.vectors.shape == (4, 4, DIM)
    for b in range(4):
        one = retr.search(qs[b], 4)
        assert one.entries[0].rows.tolist() == res.entries[b].rows.tolist()
        assert (np.diff(res.scores[b].numpy()) <= 1e-7).all()  # best match first
    # more episodes asked than stored: every episode once, nothing invented
    assert len(retr.search(qs[0], 100).entries[0]) == N_EP
    with pytest.raises(ValueError, match="overfetch"):
        OutcomeRetriever(retr, overfetch=0)


def test_echo_lookahead_reads_outcomes_and_never_the_current_episode(tree):
    hae = HyperbolicAutoencoder(8, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0).eval()
    echo = EchoMemory(hae, 8, memory=tree, config=EchoConfig(variant="echo", k_ret=4, latent_dim=DIM - 1, heads=1,
                                                             lookahead="outcome", exclude_same_episode=True))
    plain = EchoMemory(hae, 8, memory=tree, config=EchoConfig(variant="echo", k_ret=4, latent_dim=DIM - 1, heads=1))
    q = torch.from_numpy(tree.table.z[:6])  # stored memories as queries: row 0 is ep0's own step-30 memory
    echo.episode_id = "ep0"
    found = echo.retrieve(q)
    assert found.valid.all()
    table = tree.table
    eps, last = table.episode_id.to_list(), outcome_rows(table.episode_id.to_list(), table.step)
    outcome_z = {tuple(table.z[r].tolist()) for r in set(last.tolist())}
    own = {tuple(table.z[r].tolist()) for r in range(len(table)) if eps[r] == "ep0"}
    for row in found.z.reshape(-1, DIM).tolist():
        assert tuple(row) in outcome_z and tuple(row) not in own
    # the paper's reading returns the matched memories themselves: the query's own row comes back first
    hit = plain.retrieve(q[:1])
    torch.testing.assert_close(hit.z[0, 0], q[0])


def test_lookahead_is_validated_and_old_configs_read_the_paper_way():
    with pytest.raises(ValueError, match="lookahead must be one of none, outcome"):
        EchoConfig(lookahead="next")
    old = EchoConfig().to_dict()
    del old["lookahead"]
    assert EchoConfig.from_dict(old).lookahead == "none"
