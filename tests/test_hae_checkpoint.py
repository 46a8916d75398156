"""save_hae / load_hae: bit-for-bit round trip, and clear refusals of mismatching or corrupt checkpoints."""

from __future__ import annotations

import json

import pytest
import torch

from echo_vla.hae import (
    CheckpointError,
    HAEConfig,
    HyperbolicAutoencoder,
    load_hae,
    read_hae_config,
    save_hae,
    train_hae,
)


@pytest.fixture()
def trained(tmp_path):
    torch.manual_seed(0)
    model = HyperbolicAutoencoder(24, latent_dim=8, hidden_dim=32, c=0.7, learn_curvature=True)
    hp, hc = 5 * torch.randn(200, 24) + 3, 5 * torch.randn(200, 24) + 3
    train_hae(model, hp, hc, HAEConfig(max_steps=20, eval_every=10, progress=False))
    path = save_hae(model, tmp_path / "ckpt", extra={"note": "test"})
    return model, path


def test_round_trip_is_bit_for_bit(trained):
    model, path = trained
    loaded = load_hae(path, in_dim=24, latent_dim=8)
    assert not loaded.training and loaded.config_dict() == model.config_dict()
    assert (
        bool(loaded.normalizer_fitted) and loaded.c != 0.7
    )  # the trained curvature and normaliser came back
    h = 5 * torch.randn(50, 24) + 3
    with torch.no_grad():
        z, z2 = model.encode(h), loaded.encode(h)
        assert torch.equal(z, z2)
        assert torch.equal(model.decode(z), loaded.decode(z2))
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    cfg = read_hae_config(path)
    assert (
        cfg["in_dim"] == 24
        and cfg["latent_dim"] == 8
        and cfg["version"] == 1
        and cfg["extra"] == {"note": "test"}
    )


def test_wrong_in_dim_is_refused(trained):
    _, path = trained
    with pytest.raises(CheckpointError, match="in_dim=24, but in_dim=32 was expected"):
        load_hae(path, in_dim=32)
    with pytest.raises(CheckpointError, match="latent_dim=8, but latent_dim=512"):
        load_hae(path, latent_dim=512)
    # a config whose in_dim disagrees with the stored tensors
    cfg_path = path / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["in_dim"] = 32
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="wrong shape"):
        load_hae(path)


def test_truncated_or_corrupt_weights_are_refused(trained):
    _, path = trained
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt, truncated"):
        load_hae(path)
    # the same truncation with a checksum that vouches for it is caught by the safetensors parser
    import hashlib

    cfg = json.loads((path / "config.json").read_text())
    cfg["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_hae(path)


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda p: (p / "config.json").unlink(), "config.json is missing"),
        (lambda p: (p / "config.json").write_text('{"format": "echo-vla-hae", "vers'), "not valid JSON"),
        (lambda p: (p / "config.json").write_text('{"format": "other"}'), "is not an echo-vla-hae config"),
        (lambda p: (p / "model.safetensors").unlink(), "has no model.safetensors"),
    ],
)
def test_broken_checkpoints_give_clear_errors(trained, mutate, message):
    _, path = trained
    mutate(path)
    with pytest.raises(CheckpointError, match=message):
        load_hae(path)


def test_newer_format_version_and_missing_dir(trained, tmp_path):
    _, path = trained
    cfg = json.loads((path / "config.json").read_text())
    cfg["version"] = 99
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_hae(path)
    with pytest.raises(CheckpointError, match="no HAE checkpoint directory"):
        load_hae(tmp_path / "nowhere")
    assert issubclass(CheckpointError, ValueError)


def test_save_refuses_a_file_path_and_nonfinite_weights(tmp_path):
    model = HyperbolicAutoencoder(8, latent_dim=4, hidden_dim=8)
    f = tmp_path / "file"
    f.write_text("keep me")
    with pytest.raises(CheckpointError, match="not a directory"):
        save_hae(model, f)
    assert f.read_text() == "keep me"
    good = save_hae(model, tmp_path / "good")
    before = (good / "model.safetensors").read_bytes()
    with torch.no_grad():
        model.decoder[0].weight[0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="NaN"):
        save_hae(model, good)
    assert (good / "model.safetensors").read_bytes() == before  # the earlier checkpoint is intact
    load_hae(good)
