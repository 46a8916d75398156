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


def test_episode_start_query_asks_with_the_first_lookup_until_reset(tree):
    """``query="episode_start"``: every lookup of an episode retrieves for its first looked-up state."""
    torch.manual_seed(0)
    hae = HyperbolicAutoencoder(8, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0).eval()
    cfg = dict(variant="echo", k_ret=3, latent_dim=DIM - 1, heads=1, lookahead="outcome")
    start = EchoMemory(hae, 8, memory=tree, config=EchoConfig(query="episode_start", **cfg)).eval()
    now = EchoMemory(hae, 8, memory=tree, config=EchoConfig(**cfg)).eval()
    g = torch.Generator().manual_seed(3)
    hs = [torch.randn(1, 2, 8, generator=g) * 3 for _ in range(4)]
    mask = torch.ones(1, 2, dtype=torch.bool)
    suffix = torch.zeros(1, 4, 8)

    def ids(echo, states):
        echo.reset("t", episode_id="new")
        with torch.no_grad():
            for h in states:
                echo.residual(h, mask, suffix)
        return [tuple(t["ids"]) for t in echo.traces]

    asked_start = ids(start, hs)
    assert len(set(asked_start)) == 1  # one answer for the whole episode: the first state's
    asked_now = ids(now, hs)
    assert asked_now[0] == asked_start[0] and len(set(asked_now)) > 1  # the paper's query follows the state
    assert ids(start, hs[2:])[0] == asked_now[2]  # reset: the next episode starts from its own first state
    with pytest.raises(ValueError, match="query must be one of current, episode_start"):
        EchoConfig(query="first")


def test_training_context_asks_with_each_episodes_first_sample(tree):
    from echo_vla.training.common import sample_context

    hae = HyperbolicAutoencoder(8, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0).eval()
    echo = EchoMemory(hae, 8, memory=tree, config=EchoConfig(variant="echo", k_ret=3, latent_dim=DIM - 1, heads=1,
                                                             lookahead="outcome", query="episode_start"))
    z = torch.from_numpy(tree.table.z[[7, 50, 90, 3, 11]])
    episode = torch.tensor([0, 0, 0, 1, 1])
    step = torch.tensor([10, 0, 5, 4, 2])  # episode 0 starts at row 1, episode 1 at row 4
    _, _, mem_z, valid, scores = sample_context(echo, z, episode, step, 5, ["a", "b"])
    first = {0: echo.retrieve(z[1:2]), 1: echo.retrieve(z[4:5])}
    for row, e in enumerate(episode.tolist()):
        torch.testing.assert_close(mem_z[row], first[e].z[0])
        torch.testing.assert_close(scores[row], first[e].scores[0])
        assert valid[row].all()


def test_memory_entries_can_record_each_episodes_start():
    from types import SimpleNamespace

    from echo_vla.eval.pipeline import memory_entries

    hae = HyperbolicAutoencoder(8, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0)
    ep = SimpleNamespace(events=[SimpleNamespace(step=6, name="near_object", description=""),
                                 SimpleNamespace(step=14, name="success", description="")],
                         hidden=np.random.default_rng(0).normal(size=(20, 8)).astype(np.float32),
                         action=np.zeros((20, 2), np.float32), instruction="reach", episode_id="e1", task="reach-v3")
    plain = memory_entries(hae, [ep], 4)
    with_start = memory_entries(hae, [ep], 4, start=True)
    assert [e.step for e in plain] == [6, 14] and [e.step for e in with_start] == [0, 6, 14]
    assert with_start[0].subgoal == "reach: start" and torch.equal(with_start[1].z, plain[0].z)
    table = EntryTable.from_entries(with_start)
    assert outcome_rows(table.episode_id.to_list(), table.step).tolist() == [2, 2, 2]
