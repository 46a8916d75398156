"""`echo-vla serve --policy lerobot:...`: a tiny random LeRobot pi0 behind the openpi websocket protocol, with
every ECHO variant, per-connection memory and commits, and clear errors for flags and cameras that do not fit."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("websockets")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot_helpers import libero_spec, tiny_echo_config, tiny_hae, widths  # noqa: E402

from echo_vla.fusion import VARIANTS, EchoMemory  # noqa: E402
from echo_vla.hae import save_hae  # noqa: E402
from echo_vla.memory.store import MemoryBank  # noqa: E402
from echo_vla.policies.lerobot import load_lerobot_policy  # noqa: E402
from echo_vla.policies.lerobot_tiny import TinySpec, build_tiny_policy, tiny_backbones  # noqa: E402
from echo_vla.serve import BackgroundServer, PolicyClient, ServerConfig, ServerError  # noqa: E402
from echo_vla.serve.lerobot import LeRobotPolicyService  # noqa: E402

pytestmark = pytest.mark.lerobot
PROMPT = "pick up the red block and place it in the bowl"
HERE = Path(__file__).resolve().parent


def _save(tiny, folder: Path) -> Path:
    for part in (tiny.policy, tiny.preprocessor, tiny.postprocessor):
        part.save_pretrained(folder)
    return folder


def _pathway(hae, expert: int, variant: str, folder: Path, *, std: float) -> Path:
    """A pathway for ``variant`` whose proj is random (std > 0: it steers the actions) or zero."""
    # (a retrieval variant is built with a placeholder retriever: only the saved weights and config matter)
    echo = EchoMemory(hae, expert, config=tiny_echo_config(variant, alpha_0=0.5), retriever=object())
    if std:
        with torch.no_grad():
            g = torch.Generator().manual_seed(0)
            echo.injector.proj.weight.copy_(torch.randn(echo.injector.proj.weight.shape, generator=g) * std)
    return echo.save(folder)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A saved tiny LIBERO-shaped pi0 (cameras image / image2, 8-d state, 7-d actions, chunk 4), reloaded
    as `--policy lerobot:<folder>` does; an HAE; one steering pathway per ECHO variant."""
    root = tmp_path_factory.mktemp("lerobot-serve")
    tiny = build_tiny_policy("pi0", root / "tiny", spec=libero_spec(), seed=0)
    ckpt = _save(tiny, root / "ckpt")
    with tiny_backbones("pi0", tiny.folder, tiny.spec):
        lp = load_lerobot_policy(f"lerobot:{ckpt}", device="cpu")
    width, expert = widths(lp.policy)
    hae = tiny_hae(width)
    pathways = {v: _pathway(hae, expert, v, root / "pathway" / v, std=0.5) for v in VARIANTS[1:]}
    return {"root": root, "tiny": tiny, "ckpt": ckpt, "lp": lp, "hae": save_hae(hae, root / "hae"),
            "pathways": pathways, "expert": expert, "hae_model": hae}


def obs(k: int, prompt: str = PROMPT) -> dict:
    """openpi's LIBERO wire observation (224x224 frames; the tiny policy resizes them to its 32x32)."""
    img = (np.arange(224 * 224 * 3) * (k + 3) % 251).astype(np.uint8).reshape(224, 224, 3)
    return {"observation/image": img, "observation/wrist_image": img[::-1].copy(),
            "observation/state": np.linspace(-1, 1, 8) * 0.1 * (k + 1), "prompt": prompt}


def served(service, observations, **first) -> tuple[dict, list[np.ndarray]]:
    """The handshake metadata and the action chunks of one episode on one connection."""
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        meta = client.metadata
        out = [client.infer(dict(o, **(first if i == 0 else {})))["actions"] for i, o in enumerate(observations)]
    return meta, out


def test_vanilla_serves_chunks_of_the_right_shape_equal_to_eval(world):
    from echo_vla.eval.lerobot import LeRobotBatchPolicy

    service = LeRobotPolicyService.from_spec(world["lp"], variant="vanilla", seed=5)
    assert service.warm_report is not None and service.adapter is None
    observations = [obs(k) for k in range(3)]
    meta, got = served(service, observations)
    assert (meta["action_horizon"], meta["action_dim"], meta["state_dim"]) == (4, 7, 8)
    assert meta["policy"] == "lerobot:pi0:ckpt" and meta["variant"] == "vanilla" and "memory" not in meta
    assert meta["cameras"] == {"observation/image": "observation.images.image",
                               "observation/wrist_image": "observation.images.image2"}
    assert all(a.shape == (4, 7) and a.dtype == np.float32 and np.isfinite(a).all() for a in got)
    assert not np.allclose(got[0], got[1])
    # the same chunks as `echo-vla eval`'s batched policy on the same env observations and noise stream
    direct = LeRobotBatchPolicy(world["lp"], seed=0)
    try:
        direct.reset(PROMPT, 1, row_seeds=[5])
        want = [direct.act([{"state": o["observation/state"], "image": o["observation/image"],
                             "wrist_image": o["observation/wrist_image"]}])[0] for o in observations]
    finally:
        direct.close()
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


def test_every_variant_serves_and_a_trained_pathway_steers(world, tmp_path):
    """A fresh pathway (no --pathway: zero proj) leaves the chunks exactly as vanilla's while it records the
    episode's sub-goals into the bank; over that bank every ECHO variant with a non-zero proj returns chunks
    that differ from vanilla's from the first request on."""
    observations = [obs(k) for k in range(3)]
    vanilla = served(LeRobotPolicyService.from_spec(world["lp"], variant="vanilla", seed=1), observations)[1]
    bank_dir = tmp_path / "bank"
    fresh = LeRobotPolicyService.from_spec(world["lp"], variant="echo", hae=world["hae"], memory=bank_dir, seed=1,
                                           judge="client")
    with BackgroundServer(fresh, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        assert client.metadata["variant"] == "echo" and client.metadata["memory"]["entries"] == 0
        same = [client.infer(dict(o, subgoal=f"sub-goal {k}"))["actions"] for k, o in enumerate(observations)]
        assert client.end_episode(True)["committed"] == 3
    for a, b in zip(same, vanilla, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    with MemoryBank.open(bank_dir) as bank:
        bank.consolidate()  # (the echo variant's consolidator may have done it already)
        assert len(bank.tree) == 3
    for v in VARIANTS[1:]:
        memory = None if v == "short_term" else bank_dir
        service = LeRobotPolicyService.from_spec(world["lp"], variant=v, hae=world["hae"], memory=memory,
                                                 pathway=world["pathways"][v], seed=1, judge="client")
        meta, got = served(service, observations)
        assert meta["variant"] == v and meta.get("memory", {}).get("entries") == (None if memory is None else 3)
        diff = float(np.abs(got[0] - vanilla[0]).max())
        assert diff > 1e-4, (v, diff)


def test_episode_commit_lands_memories_in_the_bank_per_connection(world, tmp_path):
    bank_dir = tmp_path / "bank"
    service = LeRobotPolicyService.from_spec(world["lp"], variant="echo", hae=world["hae"], memory=bank_dir,
                                             pathway=world["pathways"]["echo"], seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as a, PolicyClient(srv.url) as b:
            a.infer(dict(obs(0), reset=True))
            first = a.infer(dict(obs(1), subgoal="grasp red block"))["actions"]
            b.infer(dict(obs(0), reset=True, subgoal="grasp"))  # robot b, interleaved: its own pending entry
            a.infer(dict(obs(2), subgoal="place in bowl"))
            summary = a.end_episode(True)
            assert summary["committed"] == 2 and summary["discarded"] == 0 and len(summary["entry_ids"]) == 2
            failed = b.end_episode(False)
            assert failed["committed"] == 0 and failed["discarded"] == 1
        with PolicyClient(srv.url) as c:  # a new robot sees what a committed (consolidation runs meanwhile)
            assert c.metadata["memory"]["entries"] == 2
            again = c.infer(dict(obs(1), reset=True))["actions"]
    assert first.shape == again.shape == (4, 7)
    with MemoryBank.open(bank_dir) as bank:
        counts = bank.counts()
        assert counts["committed"] + counts["tree"] == 2 and counts["pool"] == 0  # b's entry was discarded
        entries = [bank.get(i) for i in summary["entry_ids"]]
    assert [e.subgoal for e in entries] == ["grasp red block", "place in bowl"]
    assert all(e.instruction == PROMPT and tuple(np.asarray(e.actions).shape) == (4, 7) for e in entries)
    # z is the HAE's code of the policy's own prefix state: a point of the HAE's latent space
    assert all(np.asarray(e.z).shape == (world["hae_model"].latent_dim + 1,) for e in entries)


def test_gripper_judge_records_transitions_from_the_libero_state(world, tmp_path):
    """The default judge reads grasp / release from the 8-d LIBERO state, as for TinyPi0."""
    service = LeRobotPolicyService.from_spec(world["lp"], variant="short_term", hae=world["hae"],
                                             memory=tmp_path / "bank", pathway=world["pathways"]["short_term"], seed=0)
    open_w, closed_w = 0.078, 0.04
    widths_seq = [open_w, open_w, 0.06, 0.045, closed_w, closed_w, closed_w, closed_w]
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        for k, w in enumerate(widths_seq):
            state = np.array([0.01 * k, 0.1, 1.1, np.pi, 0.0, 0.0, w / 2, -w / 2])
            client.infer(dict(obs(k), **{"observation/state": state}, reset=(k == 0)))
        summary = client.end_episode(True)
    assert summary["committed"] >= 1, summary
    with MemoryBank.open(tmp_path / "bank") as bank:
        assert [bank.get(i).subgoal for i in summary["entry_ids"]][0].startswith("grasp")


def test_wrong_camera_keys_are_clear_errors(world, tmp_path):
    service = LeRobotPolicyService.from_spec(world["lp"], variant="vanilla", seed=0)
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        bad = obs(0)
        bad["observation/front"] = bad.pop("observation/wrist_image")
        with pytest.raises(ServerError) as err:
            client.infer(bad)
        assert "missing key(s) ['observation/wrist_image']" in str(err.value)
        assert "the checkpoint's camera observation.images.image2" in str(err.value)
        assert "['observation/front'], which this policy does not read" in str(err.value)
        with pytest.raises(ServerError, match=r"'observation/image' has dtype float32, expected uint8"):
            client.infer(dict(obs(0), **{"observation/image": np.zeros((224, 224, 3), np.float32)}))
        assert client.infer(obs(0))["step"] == 0  # the refused requests changed nothing
    # a checkpoint camera whose name matches no wire camera is refused at start, naming it; --camera maps it
    spec = TinySpec(state_dim=8, action_dim=7, chunk_size=4, cameras=("observation.images.cam9",))
    odd = build_tiny_policy("smolvla", tmp_path / "odd", spec=spec, seed=0)
    with pytest.raises(ValueError, match=r"observation.images.cam9.*--camera observation.images.cam9=image"):
        LeRobotPolicyService.from_spec(odd, variant="vanilla")
    mapped = LeRobotPolicyService.from_spec(odd, variant="vanilla", cameras={"observation.images.cam9": "wrist_image"})
    meta, got = served(mapped, [{k: v for k, v in obs(0).items() if k != "observation/image"}])
    assert meta["cameras"] == {"observation/wrist_image": "observation.images.cam9"} and got[0].shape == (4, 7)


@pytest.mark.parametrize("kwargs, message", [
    ({"variant": "vanilla", "pathway": "p"}, "--pathway does not apply to the vanilla variant"),
    ({"variant": "vanilla", "memory": "m"}, "--memory needs --hae"),
    ({"variant": "vanilla", "hae": "h"}, "--hae with the vanilla variant only encodes the memories it records"),
    ({"variant": "echo"}, "variant 'echo' needs --hae"),
    ({"variant": "cone_tree", "hae": "h"}, "variant 'cone_tree' retrieves memories: pass --memory BANK"),
    ({"variant": "bogus"}, "unknown variant 'bogus'"),
])
def test_inputs_a_variant_lacks_or_does_not_use_are_errors(world, kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        LeRobotPolicyService.from_spec(world["lp"], **kwargs)


def test_widths_that_do_not_fit_the_policy_are_errors(world, tmp_path):
    from echo_vla.hae import HyperbolicAutoencoder

    other = save_hae(HyperbolicAutoencoder(32, latent_dim=16, hidden_dim=32, dropout=0.0), tmp_path / "hae32")
    with pytest.raises(ValueError, match="encodes 32-d states but the policy's prefix width is 64"):
        LeRobotPolicyService.from_spec(world["lp"], variant="short_term", hae=other)
    wide = _pathway(world["hae_model"], 2 * world["expert"], "short_term", tmp_path / "wide", std=0.0)
    with pytest.raises(ValueError, match=f"injects into {2 * world['expert']}-d suffixes"):
        LeRobotPolicyService.from_spec(world["lp"], variant="short_term", hae=world["hae"], pathway=wide)


# ------------------------------------------------------------------------------------------------ CLI
def _cli(world, *args: str):
    from typer.testing import CliRunner

    from echo_vla.cli import app

    with tiny_backbones("pi0", world["tiny"].folder, world["tiny"].spec):
        return CliRunner().invoke(app, ["serve", "--policy", f"lerobot:{world['ckpt']}", "--port", "0", *args])


@pytest.mark.parametrize("args, message", [
    (["--variant", "vanilla", "--pathway", "p"], "--pathway does not apply to the vanilla variant"),
    (["--variant", "vanilla", "--memory", "m"], "--memory needs --hae"),
    (["--variant", "echo", "--hae", "h"], "variant 'echo' retrieves memories: pass --memory BANK"),
    (["--variant", "vanilla", "--judge", "client"], "--judge decides which observations become memories"),
    (["--variant", "short_term", "--hae", "h", "--commit-judge", "gripper"], "--commit-judge decides which episodes"),
    (["--variant", "vanilla", "--admit-after-ms", "5"], "--admit-after-ms do(es) not apply to lerobot: policies"),
    (["--variant", "vanilla", "--camera", "nonsense"], "expected CHECKPOINT_KEY=ENV_CAMERA"),
    (["--variant", "vanilla", "--camera", "observation.images.cam9=image"],
     "--camera names ['observation.images.cam9'], which the checkpoint does not have"),
])
def test_cli_flags_that_do_not_apply_are_one_line_errors(world, args, message):
    res = _cli(world, *args)
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("echo-vla serve: error: ")]
    assert len(errors) == 1 and message in errors[0], res.output  # (LeRobot's own load messages may surround it)
    assert "Traceback" not in res.output and all(ch not in res.output for ch in "╭│")


class ServerProcess:
    """`echo-vla serve --policy lerobot:<tiny pi0>` in a subprocess (the tiny pi0 reloads inside
    tiny_backbones, as a real checkpoint loads without it)."""

    def __init__(self, world, *args: str, env: dict | None = None) -> None:
        code = ("import sys; sys.path.insert(0, sys.argv.pop(1)); from lerobot_helpers import libero_spec; "
                "from echo_vla.policies.lerobot_tiny import tiny_backbones; from echo_vla.cli import main\n"
                "with tiny_backbones('pi0', sys.argv.pop(1), libero_spec()): main()")
        cmd = [sys.executable, "-c", code, str(HERE), str(world["tiny"].folder), "serve", "--policy",
               f"lerobot:{world['ckpt']}", "--port", "0", *args]
        full_env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env)
        self.preamble: list[str] = []
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            self.preamble.append(line)
            match = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", line)
            if match:
                self.port = int(match.group(1))
                return
            if not line and self.proc.poll() is not None:
                break
        self.proc.kill()
        raise AssertionError(f"server did not start: {''.join(self.preamble)} {self.proc.stderr.read()}")


def test_cli_serves_a_lerobot_checkpoint_to_openpi_clients(world, tmp_path):
    sys.path.insert(0, str(HERE.parent))
    from test_serve_openpi import check_openpi_session, run_openpi_client

    bank_dir = tmp_path / "bank"
    server = ServerProcess(world, "--variant", "echo", "--hae", str(world["hae"]), "--memory", str(bank_dir),
                           "--pathway", str(world["pathways"]["echo"]), "--judge", "client", "--seed", "3",
                           "--api-key-env", "ECHO_TEST_KEY", env={"ECHO_TEST_KEY": "k3y"})
    try:
        text = "".join(server.preamble)
        assert "warmed up in" in text and "beam-search kernel" in text
        assert ("cameras observation/image -> observation.images.image, observation/wrist_image -> "
                "observation.images.image2") in text
        assert "(policy lerobot:pi0:ckpt, horizon 4, action_dim 7, memory 0 committed entries)" in text
        out = run_openpi_client(server.port, steps=3, prompt=PROMPT, api_key="k3y")  # the real openpi client
        check_openpi_session(out, horizon=4, action_dim=7)
        assert out["metadata"]["variant"] == "echo" and out["metadata"]["policy_type"] == "pi0"
        with PolicyClient(f"ws://127.0.0.1:{server.port}", api_key="k3y") as client:
            for k in range(3):
                client.infer(dict(obs(k), reset=(k == 0), **({"subgoal": f"step {k}"} if k else {})))
            assert client.end_episode(True)["committed"] == 2
        server.proc.send_signal(signal.SIGTERM)
        stdout, stderr = server.proc.communicate(timeout=60)
        assert server.proc.returncode == 0, stderr
        assert "stopped after" in stdout
    finally:
        if server.proc.poll() is None:
            server.proc.kill()
    with MemoryBank.open(bank_dir) as bank:
        counts = bank.counts()
        assert counts["committed"] + counts["tree"] == 2
