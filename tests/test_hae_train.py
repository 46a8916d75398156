"""train_hae on a synthetic task / sub-goal hierarchy: the learned hierarchy, NaN safety, the trainer's guards."""

from __future__ import annotations

import math

import pytest
import torch

from echo_vla.hae import (
    HAEConfig,
    HAETrainingError,
    HierarchyEpisode,
    HierarchyGenerator,
    HyperbolicAutoencoder,
    PairDataset,
    hae_loss,
    hierarchy_metrics,
    train_hae,
)
from echo_vla.hae.trainer import _evaluate

IN_DIM = 64


@pytest.fixture(scope="module")
def hierarchy():
    """12 tasks x 4 sub-goals in a 16-d source space, through a fixed random tanh map into R^64."""
    gen = HierarchyGenerator(in_dim=IN_DIM, n_tasks=12, subgoals_per_task=4, seed=0)
    return gen.sample(episodes_per_task=20, seed=1), gen.sample(episodes_per_task=5, seed=2)


def _model(latent_dim=32, hidden_dim=128, seed=0, **kw):
    torch.manual_seed(seed)
    return HyperbolicAutoencoder(IN_DIM, latent_dim=latent_dim, hidden_dim=hidden_dim, **kw)


@pytest.mark.slow
def test_learns_reconstruction_and_the_hierarchy(hierarchy):
    train, test = hierarchy
    model = _model()
    model.fit_normalizer(torch.cat([train.parents, train.children]))
    before = hierarchy_metrics(model, test.parents, test.children)
    history = train_hae(model, train.parents, train.children, HAEConfig(max_steps=800, progress=False))
    after = hierarchy_metrics(model, test.parents, test.children)
    print(f"\nHAE synthetic hierarchy (held-out): before {before}\n after {after}")
    assert before["violation_rate"] > 0.4
    assert after["r2"] >= 0.9
    assert after["violation_rate"] <= 0.10
    assert after["parent_norm"] < after["child_norm"]
    assert after["parent_closer_rate"] > 0.9
    assert history.nonfinite_steps == 0 and history.steps == 800 and len(history.records) == 8
    # the model holds the best validation weights, whose loss the history reports
    val = torch.tensor(history.val_indices)
    cfg = HAEConfig(**history.config)
    again = _evaluate(model, train.parents, train.children, None, val, None, cfg)
    assert again["total"] == pytest.approx(history.best_val_loss, rel=1e-5)
    assert history.best_val_loss == min(r["val_total"] for r in history.records)
    assert not model.training


@pytest.mark.slow
@pytest.mark.parametrize("scale,normalize", [(1.0, True), (100.0, True), (100.0, False)])
def test_no_nan_over_2000_float32_steps(hierarchy, scale, normalize):
    train, _ = hierarchy
    model = _model(latent_dim=16, hidden_dim=32)
    cfg = HAEConfig(
        max_steps=2000, eval_every=500, patience=100, lr=1e-3, fit_normalizer=normalize, progress=False
    )
    history = train_hae(model, scale * train.parents, scale * train.children, cfg)
    assert history.steps == 2000 and history.nonfinite_steps == 0
    for record in history.records:
        assert all(math.isfinite(v) for v in record.values()), record
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())
    metrics = hierarchy_metrics(model, scale * train.parents[:256], scale * train.children[:256])
    assert all(math.isfinite(v) for v in metrics.values()), metrics
    if normalize:  # the normaliser makes the input scale irrelevant
        assert metrics["r2"] > 0.8


class _FlakyHAE(HyperbolicAutoencoder):
    """Encoder output is NaN on the calls listed in ``bad_calls`` (or on every call)."""

    def __init__(self, *args, bad_calls=(), always=False, **kw):
        super().__init__(*args, **kw)
        self.bad_calls, self.always, self.calls = set(bad_calls), always, 0

    def encode_tangent(self, h):
        v = super().encode_tangent(h)
        self.calls += 1
        if self.training and (self.always or self.calls in self.bad_calls):
            v = v * float("nan")
        return v


def test_nonfinite_steps_are_skipped_and_counted(hierarchy):
    train, _ = hierarchy
    torch.manual_seed(0)
    model = _FlakyHAE(IN_DIM, latent_dim=8, hidden_dim=16, bad_calls={3, 4, 7})
    cfg = HAEConfig(max_steps=10, eval_every=10, val_fraction=0.0, progress=False)
    history = train_hae(model, train.parents, train.children, cfg)
    assert history.nonfinite_steps == 3 and history.steps == 10
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())


def test_persistent_nonfinite_loss_stops_with_a_clear_error(hierarchy):
    train, _ = hierarchy
    model = _FlakyHAE(IN_DIM, latent_dim=8, hidden_dim=16, always=True)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = HAEConfig(max_steps=100, max_consecutive_nonfinite=5, progress=False)
    with pytest.raises(HAETrainingError, match="not finite for 5 consecutive steps"):
        train_hae(model, train.parents, train.children, cfg)
    after = model.state_dict()
    assert all(
        torch.equal(before[k], after[k])
        for k in before
        if k != "normalizer_fitted" and not k.startswith("input_")
    )


def test_early_stopping_and_seeded_reproducibility(hierarchy):
    train, _ = hierarchy
    p, c = train.parents[:300], train.children[:300]
    # a learning rate too small to improve by min_delta: stops after `patience` evaluations
    model = _model(latent_dim=8, hidden_dim=16)
    h = train_hae(model, p, c, HAEConfig(max_steps=1000, eval_every=5, patience=3, lr=1e-9, progress=False))
    assert h.stopped_early and h.steps == 20 and h.best_step == 5

    runs = []
    for _ in range(2):
        m = _model(latent_dim=8, hidden_dim=16, seed=7)
        state = torch.random.get_rng_state()
        hist = train_hae(m, p, c, HAEConfig(max_steps=30, eval_every=10, seed=3, progress=False))
        assert torch.equal(torch.random.get_rng_state(), state)  # the global RNG is left alone
        runs.append((m.state_dict(), hist.records))
    assert runs[0][1] == runs[1][1]
    assert all(torch.equal(runs[0][0][k], runs[1][0][k]) for k in runs[0][0])


def test_curvature_and_scale_are_excluded_from_weight_decay(hierarchy):
    train, _ = hierarchy
    model = _model(latent_dim=8, hidden_dim=16, learn_curvature=True)
    with torch.no_grad():
        model.encoder[0].weight.zero_()  # a zero gradient path: only weight decay could move them
    log_c, log_alpha = model.log_c.item(), model.log_alpha.item()
    cfg = HAEConfig(max_steps=5, val_fraction=0.0, weight_decay=0.5, lr=1e-3, progress=False)
    train_hae(model, train.parents[:64], train.children[:64], cfg)
    from echo_vla.hae.trainer import _param_groups

    groups = _param_groups(model, 0.5)
    no_decay = {id(p) for p in groups[1]["params"]}
    assert id(model.log_c) in no_decay and id(model.log_alpha) in no_decay
    assert id(model.encoder[0].weight) not in no_decay
    assert model.log_c.item() != log_c or model.log_alpha.item() != log_alpha  # they did train


def test_invalid_training_inputs_raise(hierarchy):
    train, _ = hierarchy
    model = _model(latent_dim=8, hidden_dim=16)
    cfg = HAEConfig(max_steps=1, progress=False)
    with pytest.raises(ValueError, match="paired"):
        train_hae(model, train.parents[:10], train.children[:9], cfg)
    with pytest.raises(ValueError, match="in_dim is 64"):
        train_hae(model, train.parents[:10, :32], train.children[:10, :32], cfg)
    bad = train.children[:10].clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"children has 1 row\(s\) with NaN or Inf \(first: \[3\]\)"):
        train_hae(model, train.parents[:10], bad, cfg)
    with pytest.raises(ValueError, match="batch_size"):
        HAEConfig(batch_size=0)
    with pytest.raises(ValueError, match="val_fraction"):
        HAEConfig(val_fraction=1.0)


def test_pair_dataset_from_episodes_and_training_with_recon_samples():
    torch.manual_seed(0)
    d = 12
    episodes = [
        HierarchyEpisode(torch.randn(d), [(torch.randn(d), "pick bowl"), (torch.randn(d), "place bowl")],
                         instruction="put the bowl away", extra_states=torch.randn(5, d)),
        (torch.randn(d), [(torch.randn(d), "open drawer")]),
    ]  # fmt: skip
    ds = PairDataset.from_episodes(episodes)
    assert len(ds) == 3 and ds.parents.shape == (3, d) and ds.recon.shape == (5, d)
    assert ds.subgoal_text == ["pick bowl", "place bowl", "open drawer"]
    assert ds.episode.tolist() == [0, 0, 1] and ds.instruction[0] == "put the bowl away"
    assert torch.equal(ds.parents[0], ds.parents[1]) and torch.equal(ds[2][1], episodes[1][1][0][0])
    model = HyperbolicAutoencoder(d, latent_dim=4, hidden_dim=8)
    terms = hae_loss(model, ds.parents, ds.children, h_recon=ds.recon)
    assert torch.isfinite(terms["total"])
    h = train_hae(model, ds.parents, ds.children, HAEConfig(max_steps=3, progress=False), recon=ds.recon)
    assert h.steps == 3 and h.n_val == 0 or h.n_val == 1

    with pytest.raises(ValueError, match="width 5, expected 12"):
        PairDataset.from_episodes([(torch.randn(d), [(torch.randn(5), "x")])])
    with pytest.raises(ValueError, match="NaN"):
        PairDataset.from_episodes([(torch.full((d,), float("nan")), [(torch.randn(d), "x")])])
    with pytest.raises(ValueError, match="no parent-child pairs"):
        PairDataset.from_episodes([(torch.randn(d), [])])
    with pytest.raises(ValueError, match=r"\(state, text\)"):
        PairDataset.from_episodes([(torch.randn(d), [torch.randn(d)])])
