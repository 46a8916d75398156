"""`echo-vla eval --policy lerobot:...` honours --variant/--hae/--memory/--pathway, and flags that do not
apply are clear errors."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("lerobot")

from lerobot_helpers import libero_spec, tiny_echo_config, tiny_hae, widths  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from cli_text import words
from echo_vla.cli import app  # noqa: E402
from echo_vla.fusion import EchoMemory  # noqa: E402
from echo_vla.hae import save_hae  # noqa: E402
from echo_vla.policies.lerobot_tiny import build_tiny_policy  # noqa: E402

pytestmark = pytest.mark.lerobot
LIBERO = "libero:libero_spatial:0"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A saved tiny SmolVLA (it reloads without patching), an HAE and a short-term pathway with a
    non-zero proj (so ECHO visibly changes the actions)."""
    import torch

    root = tmp_path_factory.mktemp("lerobot-cli")
    tiny = build_tiny_policy("smolvla", root / "tiny", spec=libero_spec(), seed=0)
    for part in (tiny.policy, tiny.preprocessor, tiny.postprocessor):
        part.save_pretrained(root / "ckpt")
    width, expert = widths(tiny.policy)
    hae = tiny_hae(width)
    echo = EchoMemory(hae, expert, config=tiny_echo_config("short_term", alpha_0=0.5))
    with torch.no_grad():
        echo.injector.proj.weight.normal_(std=0.5, generator=torch.Generator().manual_seed(0))
    return {"ckpt": root / "ckpt", "hae": save_hae(hae, root / "hae"), "pathway": echo.save(root / "pathway"),
            "root": root}


def _eval(*args):
    return CliRunner().invoke(app, ["eval", "--quiet", *args])


@pytest.mark.parametrize("args, message", [
    (["--variant", "vanilla", "--hae", "h"], "--hae do(es) not apply to the vanilla variant"),
    (["--variant", "vanilla", "--alpha-0", "0.1"], "--alpha-0 do(es) not apply to the vanilla variant"),
    (["--variant", "echo", "--hae", "h", "--pathway", "p"], "variant 'echo' needs --memory"),
    (["--variant", "short_term", "--hae", "h", "--pathway", "p", "--memory", "m"],
     "--memory does not apply to variant 'short_term'"),
    (["--variant", "bogus"], "unknown variant 'bogus'"),
    (["--variant", "vanilla", "--object-slots", "3"], "--object-slots does not apply to lerobot"),
    (["--variant", "vanilla", "--camera", "nonsense"], "expected CHECKPOINT_KEY=ENV_CAMERA"),
])
def test_flags_that_do_not_apply_are_clear_errors(saved, args, message):
    res = _eval("--tasks", LIBERO, "--policy", f"lerobot:{saved['ckpt']}", *args)
    assert res.exit_code == 2 and message in words(res.output), res.output


def test_remote_server_rejects_echo_flags(saved):
    res = _eval("--tasks", LIBERO, "--policy", "ws://127.0.0.1:1", "--variant", "echo", "--replan-every", "2")
    assert res.exit_code == 2 and "do(es) not apply to a remote server" in words(res.output)


def test_replan_every_beyond_the_chunk_and_unmatched_cameras_are_errors(saved):
    res = _eval("--tasks", LIBERO, "--policy", f"lerobot:{saved['ckpt']}", "--variant", "vanilla",
                "--replan-every", "5")
    assert res.exit_code == 2 and "more than the policy's chunk of 4 actions" in words(res.output)
    res = _eval("--tasks", LIBERO, "--policy", f"lerobot:{saved['ckpt']}", "--variant", "vanilla",
                "--camera", "observation.images.cam9=image")
    assert res.exit_code == 2 and "does not have" in words(res.output)


@pytest.mark.sim
def test_eval_cli_runs_vanilla_and_echo_on_libero(saved, tmp_path):
    pytest.importorskip("libero")
    common = ["--tasks", LIBERO, "--policy", f"lerobot:{saved['ckpt']}", "--episodes", "1", "--seeds", "0",
              "--max-steps", "3", "--replan-every", "3", "--device", "cpu"]
    res = _eval(*common, "--variant", "short_term", "--hae", str(saved["hae"]), "--pathway", str(saved["pathway"]),
                "--out", str(tmp_path / "st"))
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "st" / "results.json").read_text())[0]
    assert out["variant"] == "short_term" and out["episodes"] == 1 and out["mean_steps"] == 3
    assert out["outcomes"][0]["lookups"] == 1  # one memory lookup for the one chunk of 3 actions
    lines = (tmp_path / "st" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["trial"] == 0
    table = json.loads((tmp_path / "st" / "table.json").read_text())
    assert table["variants"][0]["episodes"] == 1 and len(table["variants"][0]["ci95"]) == 2
    # a rerun finds the episode done: nothing is rolled out again, the same result comes back
    res = _eval(*common, "--variant", "short_term", "--hae", str(saved["hae"]), "--pathway", str(saved["pathway"]),
                "--out", str(tmp_path / "st"))
    assert res.exit_code == 0, res.output
    assert len((tmp_path / "st" / "episodes.jsonl").read_text().splitlines()) == 1


def test_train_pathway_cli_on_a_lerobot_dataset(saved, tmp_path):
    from lerobot_helpers import write_dataset

    data = write_dataset(tmp_path / "dataset", episodes=5, frames=6)
    res = CliRunner().invoke(app, ["lerobot", "train-pathway", "--policy", f"lerobot:{saved['ckpt']}",
                                   "--dataset", str(data), "--hae", str(saved["hae"]), "--variant", "short_term",
                                   "--out", str(tmp_path / "pw"), "--steps", "30", "--lr", "3e-3", "--stride", "2",
                                   "--alpha-0", "0.5", "--heads", "2", "--k-ret", "2", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output[res.output.rindex("{\"out\""):].splitlines()[0])
    assert summary["moved"] > 0 and summary["val_loss"] < summary["base_val_loss"]
    assert (tmp_path / "pw" / "echo.safetensors").is_file()
    # a retrieval variant without a bank is a clear error
    res = CliRunner().invoke(app, ["lerobot", "train-pathway", "--policy", f"lerobot:{saved['ckpt']}",
                                   "--dataset", str(data), "--hae", str(saved["hae"]), "--variant", "echo",
                                   "--out", str(tmp_path / "pw2")])
    assert res.exit_code == 2 and "needs --memory" in words(res.output)


def test_hae_pairs_and_build_memory_cli_from_recorded_episodes(tmp_path):
    import numpy as np
    from lerobot_helpers import ScriptedEnv
    from safetensors.torch import load_file

    from echo_vla.envs import EpisodeWriter
    from echo_vla.eval.lerobot import CollectConfig, LeRobotBatchPolicy, record_rollouts
    from echo_vla.hae import save_hae
    from echo_vla.memory.store import MemoryBank

    tiny = build_tiny_policy("pi05", tmp_path / "tiny", spec=libero_spec(), seed=0)
    policy = LeRobotBatchPolicy(tiny)
    try:
        eps = record_rollouts(policy, CollectConfig(tasks=["scripted:pick"], episodes=2, replan_every=2),
                              envs={"scripted:pick": [ScriptedEnv(True), ScriptedEnv(True)]})
    finally:
        policy.close()
    writer = EpisodeWriter(tmp_path / "eps")
    for ep in eps:
        writer.write(ep)
    res = CliRunner().invoke(app, ["lerobot", "hae-pairs", str(tmp_path / "eps"), "--out", str(tmp_path / "pairs.st")])
    assert res.exit_code == 0, res.output
    pairs = load_file(str(tmp_path / "pairs.st"))
    assert pairs["parents"].shape == pairs["children"].shape == (4, 64)  # 2 episodes x 2 transitions, D = 64
    np.testing.assert_allclose(pairs["children"][0].numpy(), eps[0].hidden[eps[0].events[0].step])
    hae_dir = save_hae(tiny_hae(64), tmp_path / "hae")
    # insertion only: no de-duplication, so every committed transition is in the tree
    res = CliRunner().invoke(app, ["lerobot", "build-memory", str(tmp_path / "eps"), "--hae", str(hae_dir),
                                   "--out", str(tmp_path / "bank"), "--horizon", "4", "--insertion-only"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output[res.output.rindex('{"entries"'):].splitlines()[0])["entries"] == 4
    with MemoryBank.open(tmp_path / "bank") as bank:
        assert len(bank) == 4


def test_gpu_check_dry_run_on_the_cpu(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from echo_vla.fusion import VARIANTS

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "gpu_check.json"
    proc = subprocess.run(["bash", str(root / "scripts" / "gpu_check.sh"), "--dry-run", "--python", sys.executable,
                           "--out", str(out), "--memories", "500"], cwd=root, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["size"] == "tiny" and report["device"] == "cpu" and report["memories"] == 500
    for kind in ("pi0", "smolvla"):
        entry = report["policies"][kind]
        assert list(entry["variants"]) == list(VARIANTS) and entry["D"] == 64
        for v, row in entry["variants"].items():
            assert row["p50_ms"] > 0 and row["repeats"] == 3
            if v != "vanilla":
                assert set(row["echo_ms"]) == {"encode", "retrieve", "fuse"}
