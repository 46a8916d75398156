"""``echo-vla serve`` as a process: TinyPi0 + ECHO over the real openpi client, SIGTERM, and kill -9 recovery."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from echo_vla.serve import PolicyClient

sys.path.insert(0, str(Path(__file__).parent))
from test_serve_openpi import check_openpi_session, openpi_obs, run_openpi_client  # noqa: E402

pytestmark = pytest.mark.slow
KEY = "test-key-9"


def build_checkpoints(root: Path) -> tuple[Path, Path]:
    from echo_vla.hae import save_hae
    from echo_vla.hae.model import HyperbolicAutoencoder
    from echo_vla.policies.tiny_pi0 import TinyPi0, TinyPi0Config

    torch.manual_seed(0)
    cfg = TinyPi0Config(state_dim=8, action_dim=7, chunk_size=10, width=32, depth=1, heads=2, expert_width=32,
                        expert_depth=1, expert_heads=2, num_steps=4)
    policy = TinyPi0(cfg).save(root / "policy")
    hae = save_hae(HyperbolicAutoencoder(in_dim=32, latent_dim=16, hidden_dim=32, dropout=0.0), root / "hae")
    return policy, hae


class ServerProcess:
    def __init__(self, *args: str) -> None:
        cmd = [sys.executable, "-c", "from echo_vla.cli import main; main()", "serve", "--port", "0", *args]
        env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", PYTHONUNBUFFERED="1", ECHO_TEST_KEY=KEY)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        deadline = time.monotonic() + 120
        line = ""
        self.preamble: list[str] = []  # what it printed before listening
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            self.preamble.append(line)
            match = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", line)
            if match:
                self.port = int(match.group(1))
                self.banner = line
                return
            if not line and self.proc.poll() is not None:
                break
        self.proc.kill()
        raise AssertionError(f"server did not start: {line!r} {self.proc.stderr.read()}")

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"


def episode(client: PolicyClient, prompt: str, marks: dict[int, str], steps: int) -> list[np.ndarray]:
    out = []
    for k in range(steps):
        obs = dict(openpi_obs(k, prompt), reset=(k == 0))
        if k in marks:
            obs["subgoal"] = marks[k]
        out.append(client.infer(obs)["actions"])
    return out


def test_echo_serve_process_openpi_sigterm_and_kill9(tmp_path):
    from echo_vla.memory.store import MemoryBank

    policy, hae = build_checkpoints(tmp_path)
    bank_dir = tmp_path / "bank"
    args = ("--policy", str(policy), "--hae", str(hae), "--memory", str(bank_dir), "--variant", "cone_tree",
            "--judge", "client", "--seed", "3", "--api-key-env", "ECHO_TEST_KEY")
    prompt = "put both the alphabet soup and the tomato sauce in the basket"

    server = ServerProcess(*args)
    try:
        assert "policy tiny-pi0:policy" in server.banner and "memory 0 committed entries" in server.banner
        # every kernel was compiled or loaded before the server listened, and it said so (defect 3)
        warmed = [ln for ln in server.preamble if "warmed up in" in ln]
        assert warmed and "beam-search kernel numba" in warmed[0]
        out = run_openpi_client(server.port, steps=3, prompt=prompt, api_key=KEY)  # the real openpi client, numpy < 2
        check_openpi_session(out, horizon=10, action_dim=7)
        assert out["metadata"]["variant"] == "cone_tree" and out["metadata"]["memory"]["entries"] == 0
        client = PolicyClient(server.url, api_key=KEY)
        ours = episode(client, prompt, {}, 3)
        # same seed, same observations: the openpi client's episode and ours got the same actions
        for got, want in zip(out["actions"], ours, strict=True):
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
        client.end_episode(False)
        episode(client, prompt, {1: "grasp soup", 2: "place soup"}, 3)
        committed = client.end_episode(True)["entry_ids"]
        episode(client, prompt, {0: "grasp sauce"}, 2)  # mid-episode: in the pool, not committed
        straggler = PolicyClient(server.url, api_key=KEY)  # a second robot, also mid-episode
        straggler.infer(dict(openpi_obs(0, prompt), subgoal="grasp"))
        server.proc.send_signal(signal.SIGKILL)
        assert server.proc.wait(30) == -signal.SIGKILL
    finally:
        if server.proc.poll() is None:
            server.proc.kill()

    bank = MemoryBank.open(bank_dir)
    counts = bank.counts()
    assert counts["committed"] + counts["tree"] == 2 and len(committed) == 2
    assert [bank.get(i).subgoal for i in committed] == ["grasp soup", "place soup"]
    bank.close()

    server = ServerProcess(*args)  # restart on the same bank
    try:
        assert "memory 2 committed entries" in server.banner
        with PolicyClient(server.url, api_key=KEY) as client:
            episode(client, prompt, {0: "grasp sauce"}, 2)
            assert client.end_episode(True)["committed"] == 1
            busy = PolicyClient(server.url, api_key=KEY)
            busy.infer(dict(openpi_obs(0, "open the drawer"), subgoal="pull"))  # open episode at SIGTERM
            server.proc.send_signal(signal.SIGTERM)
            stdout, stderr = server.proc.communicate(timeout=60)
        assert server.proc.returncode == 0, stderr
        assert "stopped after" in stdout
    finally:
        if server.proc.poll() is None:
            server.proc.kill()
    bank = MemoryBank.open(bank_dir)
    counts = bank.counts()
    assert counts["committed"] + counts["tree"] == 3
    # the kill -9 left its two open episodes in the pool (never committed); SIGTERM discarded its own
    assert counts["pool"] == 2
    bank.close()
