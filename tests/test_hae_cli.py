"""`echo-vla train-hae`: trains from a safetensors pair file, writes a loadable checkpoint and a history."""

from __future__ import annotations

import json

import torch
from typer.testing import CliRunner

from cli_text import words
from echo_vla.cli import app
from echo_vla.hae import HierarchyGenerator, load_hae, save_pairs

ARGS = [
    "--latent-dim",
    "8",
    "--hidden-dim",
    "32",
    "--steps",
    "40",
    "--eval-every",
    "20",
    "--quiet",
    "--seed",
    "1",
]


def test_train_hae_from_a_pair_file(tmp_path):
    data = HierarchyGenerator(in_dim=16, n_tasks=4, subgoals_per_task=3, seed=0).sample(10, seed=1)
    pairs = save_pairs(tmp_path / "pairs.safetensors", data.parents, data.children)
    out = tmp_path / "hae"
    runner = CliRunner()
    result = runner.invoke(app, ["train-hae", "--data", str(pairs), "--out", str(out), *ARGS])
    assert result.exit_code == 0, result.output
    assert "120 pairs of width 16" in result.output and "validation: R^2" in result.output
    history = json.loads((out / "history.json").read_text())
    assert history["steps"] == 40 and len(history["records"]) == 2 and history["n_val"] == 12
    assert set(history["summary"]["validation"]) >= {"r2", "violation_rate", "parent_norm", "child_norm"}
    model = load_hae(out, in_dim=16, latent_dim=8)
    assert model.encode(data.parents[:3]).shape == (3, 9)

    # an existing checkpoint is not replaced without --overwrite
    again = runner.invoke(app, ["train-hae", "--data", str(pairs), "--out", str(out), *ARGS])
    assert again.exit_code != 0 and "--overwrite" in words(again.output)
    # fine-tuning from it with --init, into another folder
    tuned = runner.invoke(
        app, ["train-hae", "--data", str(pairs), "--out", str(tmp_path / "t"), "--init", str(out), *ARGS]
    )
    assert tuned.exit_code == 0, tuned.output


def test_train_hae_rejects_bad_input(tmp_path):
    runner = CliRunner()
    neither = runner.invoke(app, ["train-hae", "--out", str(tmp_path / "o")])
    assert neither.exit_code != 0 and "exactly one of --data FILE or --synthetic" in words(neither.output)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    res = runner.invoke(app, ["train-hae", "--data", str(bad), "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "not a readable safetensors file" in words(res.output)
    from safetensors.torch import save_file

    save_file({"parents": torch.randn(4, 8)}, str(tmp_path / "half.safetensors"))
    res = runner.invoke(
        app, ["train-hae", "--data", str(tmp_path / "half.safetensors"), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code != 0 and "no 'children' tensor" in words(res.output)


def test_train_hae_synthetic_smoke(tmp_path):
    out = tmp_path / "syn"
    res = CliRunner().invoke(app, ["train-hae", "--synthetic", "--synthetic-in-dim", "16", "--synthetic-episodes", "4",
                                   "--out", str(out), *ARGS])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "held-out: R^2" in res.output
    assert json.loads((out / "config.json").read_text())["extra"]["source"]["synthetic"]["in_dim"] == 16
