"""``EchoConfig.match_tau``: s_t (Eq. 9, App. D.2) measured on the retrieval's match with a temperature, so a
lookup whose scene the memory has seen injects, and one whose best match is another scene injects almost
nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.fusion.modules import match_similarity, match_similarity_np
from echo_vla.hae import HyperbolicAutoencoder
from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable, MemoryEntry

WIDTH, DIM, N_EP = 8, 17, 12


def test_match_similarity_is_the_papers_similarity_sharpened():
    d = torch.tensor([0.0, 1e-4, 2.6e-3, 0.03, 1.0, 30.0])
    score = torch.exp(-d)
    torch.testing.assert_close(match_similarity(score, 1.0), score)  # tau = 1: the paper's exp(-d)
    sharp = match_similarity(score, 1e-3)
    torch.testing.assert_close(sharp, torch.exp(-d / 1e-3), rtol=2e-3, atol=1e-7)
    assert sharp[0] == 1.0 and sharp[1] > 0.9 and sharp[2] < 0.08 and sharp[3:].max() < 1e-12
    assert torch.all(sharp[:-1] >= sharp[1:])  # monotone in the distance
    for s, x in zip(score.tolist(), sharp.tolist(), strict=True):
        assert match_similarity_np(s, 1e-3) == pytest.approx(x, rel=2e-3, abs=1e-7)
    # no hit (score 0), float32 underflow and scores above 1 from rounding stay in [0, 1] and finite
    edge = match_similarity(torch.tensor([0.0, 1e-45, 1.0000001]), 1e-3)
    assert torch.isfinite(edge).all() and edge.tolist()[0] == 0.0 and 0.0 <= edge[1] <= 1.0 and edge[2] == 1.0
    assert match_similarity_np(0.0, 1e-3) == 0.0 and match_similarity_np(-1.0, 1.0) == 0.0


def _bank(hae: HyperbolicAutoencoder, starts: torch.Tensor) -> ConeTree:
    """Each episode: a ``start`` memory (step 0) at the HAE's latent of its start state, an outcome at step 30."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        z0 = hae.encode(starts)
    z1 = G.expmap0(torch.randn(N_EP, DIM - 1, generator=g) * 0.8)
    entries = []
    for e in range(N_EP):
        entries.append(MemoryEntry(z=z0[e], instruction="t", subgoal="start", episode_id=f"ep{e}", step=0,
                                   actions=torch.zeros(2, 2)))
        entries.append(MemoryEntry(z=z1[e], instruction="t", subgoal="success", episode_id=f"ep{e}", step=30,
                                   actions=torch.zeros(2, 2)))
    return ConeTree.build(EntryTable.from_entries(entries), ConeTreeConfig(leaf_capacity=8, min_split_size=2,
                                                                            dedup_dist=0.0))


@pytest.mark.parametrize("fast", [True, False])
def test_match_tau_injects_for_a_seen_scene_and_not_for_another(fast):
    torch.manual_seed(0)
    hae = HyperbolicAutoencoder(WIDTH, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0).eval()
    starts = torch.randn(N_EP, WIDTH) * 2
    tree = _bank(hae, starts)
    cfg = dict(variant="echo", k_ret=1, latent_dim=DIM - 1, heads=1, lookahead="outcome", query="episode_start",
               alpha_0=1.0)
    gated = EchoMemory(hae, WIDTH, memory=tree, config=EchoConfig(match_tau=1e-3, **cfg)).eval()
    paper = EchoMemory(hae, WIDTH, memory=tree, config=EchoConfig(**cfg)).eval()
    torch.manual_seed(1)
    gated.injector.proj.weight.data.normal_()  # a non-zero injector, shared by both
    paper.load_state_dict(gated.state_dict())
    for e in (gated, paper):
        e.fast_inference = fast
    mask = torch.ones(1, 1, dtype=torch.bool)
    suffix = torch.zeros(1, 4, WIDTH)
    later = torch.randn(1, 1, WIDTH)

    def run(echo: EchoMemory, start: torch.Tensor) -> tuple[list[float], float]:
        echo.reset("t", episode_id="new")
        with torch.no_grad():
            r = [echo.residual(h, mask, suffix) for h in (start.reshape(1, 1, -1), later)]
        return [t["s_t"] for t in echo.traces], float(r[-1].norm())

    # the scene of stored episode 3: d_L(z_1, m_start) = 0 up to float32 (the numpy step encodes in its own
    # order of operations, and a float32 score resolves d to ~1e-7: s_t >= 0.999 at tau = 1e-3)
    seen_s, seen_r = run(gated, starts[3])
    assert seen_s == pytest.approx([1.0, 1.0], abs=1e-3) and seen_r > 0
    # a scene the memory has not seen, a little off episode 3's (d_L to its start memory ~0.006)
    other = starts[3] + 0.05 * torch.randn(WIDTH)
    other_s, other_r = run(gated, other)
    assert max(other_s) < 1e-2 and other_r < 1e-2 * seen_r
    # the paper's s_t compares the current state with the memory slot (the outcome), whatever the match
    paper_s, _ = run(paper, other)
    assert min(paper_s) > 1e-3 and paper_s[0] != paper_s[1]


def test_match_tau_in_training_context_and_batched_fuse():
    from echo_vla.training.common import sample_context

    torch.manual_seed(0)
    hae = HyperbolicAutoencoder(WIDTH, latent_dim=DIM - 1, hidden_dim=16, dropout=0.0).eval()
    starts = torch.randn(N_EP, WIDTH) * 2
    tree = _bank(hae, starts)
    echo = EchoMemory(hae, WIDTH, memory=tree, config=EchoConfig(
        variant="echo", k_ret=1, latent_dim=DIM - 1, heads=1, lookahead="outcome", query="episode_start",
        match_tau=1e-3, alpha_0=1.0, exclude_same_episode=True))
    with torch.no_grad():
        z = hae.encode(torch.cat([starts[:2], starts[:2] + 0.3]))
    # "a" restarts stored episode ep0 (its other samples follow); "ep1" is episode 1 itself, excluded: its
    # best match is another scene
    episode, step = torch.tensor([0, 1, 0, 1]), torch.tensor([0, 0, 5, 5])
    ctx = sample_context(echo, z, episode, step, 5, ["a", "ep1"])
    h_last = torch.randn(4, WIDTH)
    out = echo.fuse(h_last, *ctx[:1], ctx[1], ctx[2], ctx[3], ctx[4])
    s = out.s_t.tolist()
    assert s[0] == pytest.approx(1.0, abs=1e-5) and s[2] == pytest.approx(1.0, abs=1e-5)
    assert s[1] < 1e-3 and s[3] < 1e-3
    with pytest.raises(ValueError, match="pass mem_scores"):
        echo.fuse(h_last, z, ctx[1], ctx[2], ctx[3])


def test_match_tau_is_validated_and_old_configs_keep_the_papers_s_t():
    with pytest.raises(ValueError, match="match_tau must be > 0"):
        EchoConfig(match_tau=0.0)
    with pytest.raises(ValueError, match="flat_knn variant's Euclidean retriever"):
        EchoConfig(variant="flat_knn", match_tau=1e-3)
    old = EchoConfig().to_dict()
    del old["match_tau"]
    assert EchoConfig.from_dict(old).match_tau is None
    assert np.isclose(EchoConfig.from_dict({**old, "match_tau": 0.01}).match_tau, 0.01)
