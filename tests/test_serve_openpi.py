"""The real openpi client (openpi-client 0.1.2, in its own numpy<2 virtualenv) against ``echo-vla serve``.

The virtualenv lives in ``.venv-openpi`` at the repository root, is created on first use (python3.11 -m venv;
pip install openpi-client==0.1.2 typing_extensions, no torch) and reused afterwards. The test is skipped, saying why, only
when that environment cannot be created (no network to PyPI, for example).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from echo_vla.serve import BackgroundServer, LinearPolicyService, ServerConfig

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(os.environ.get("ECHO_VLA_OPENPI_VENV", ROOT / ".venv-openpi"))
PIN = "openpi-client==0.1.2"
# openpi-client 0.1.2 imports typing_extensions without declaring it.
REQUIREMENTS = [PIN, "typing_extensions>=4"]

# Runs inside .venv-openpi: drives openpi_client.websocket_client_policy.WebsocketClientPolicy.
CLIENT = r'''
import json, sys
import numpy as np
from openpi_client import websocket_client_policy

args = json.loads(sys.argv[1])

def obs(k, prompt):
    img = (np.arange(224 * 224 * 3) * (k + 3) % 251).astype(np.uint8).reshape(224, 224, 3)
    return {"observation/image": img, "observation/wrist_image": img[::-1].copy(),
            "observation/state": np.linspace(-1, 1, 8) * (k + 1), "prompt": prompt}

out = {"numpy": np.__version__}
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args["port"], api_key=args.get("api_key"))
out["metadata"] = policy.get_server_metadata()
out["actions"] = []
for k in range(args["steps"]):
    reply = policy.infer(obs(k, args["prompt"]))
    out["actions"].append(np.asarray(reply["actions"]).tolist())
    out["timing_keys"] = sorted(reply["server_timing"])
try:
    policy.infer({"prompt": "missing everything"})
    out["error"] = None
except RuntimeError as exc:
    out["error"] = str(exc)
out["after_error"] = np.asarray(policy.infer(obs(args["steps"], args["prompt"]))["actions"]).tolist()
try:
    websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args["port"], api_key="wrong")
    out["wrong_key"] = None
except Exception as exc:
    out["wrong_key"] = f"{type(exc).__name__}: {exc} {getattr(getattr(exc, 'response', None), 'body', b'')!r}"
print(json.dumps(out))
'''


def openpi_obs(k: int, prompt: str) -> dict:
    img = (np.arange(224 * 224 * 3) * (k + 3) % 251).astype(np.uint8).reshape(224, 224, 3)
    return {"observation/image": img, "observation/wrist_image": img[::-1].copy(),
            "observation/state": np.linspace(-1, 1, 8) * (k + 1), "prompt": prompt}


def openpi_python() -> Path:
    """The cached venv's python, creating the venv if needed; skip (with the reason) if that fails."""
    python = VENV / "bin" / "python"
    probe = [str(python), "-c", "import numpy, openpi_client.websocket_client_policy; assert numpy.__version__ < '2'"]
    if python.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return python
    base = "python3.11" if subprocess.run(["which", "python3.11"], capture_output=True).returncode == 0 else sys.executable
    steps = [[base, "-m", "venv", str(VENV)], [str(python), "-m", "pip", "install", "-q", *REQUIREMENTS]]
    for cmd in steps:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            pytest.skip(f"cannot create the openpi-client test venv ({' '.join(cmd)}): {done.stderr.strip()[-400:]}")
    if subprocess.run(probe, capture_output=True).returncode != 0:
        pytest.skip(f"{VENV} exists but does not import {PIN} with numpy<2")
    return python


def run_openpi_client(port: int, steps: int, prompt: str, api_key: str | None = None) -> dict:
    python = openpi_python()
    args = json.dumps({"port": port, "steps": steps, "prompt": prompt, "api_key": api_key})
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run([str(python), "-c", CLIENT, args], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def check_openpi_session(out: dict, horizon: int, action_dim: int) -> None:
    assert out["numpy"].startswith("1.")  # really the openpi-pinned numpy, not ours
    assert out["metadata"]["action_horizon"] == horizon and out["metadata"]["action_dim"] == action_dim
    assert out["timing_keys"] == ["infer_ms", "prev_total_ms"]
    assert "Error in inference server" in out["error"] and "missing key(s)" in out["error"]
    assert out["wrong_key"] is not None and "401" in out["wrong_key"] and "invalid API key" in out["wrong_key"]


def test_openpi_client_against_linear_policy():
    service = LinearPolicyService(horizon=10, action_dim=7, seed=3)
    prompt = "put both the alphabet soup and the tomato sauce in the basket"
    with BackgroundServer(service, ServerConfig(port=0, api_key="k3y")) as srv:
        out = run_openpi_client(srv.server.port, steps=3, prompt=prompt, api_key="k3y")
    check_openpi_session(out, 10, 7)
    for k, got in enumerate(out["actions"]):
        cast = service.spec.validate(openpi_obs(k, prompt))
        want = np.tanh(service.weight @ service.features(cast, k)).reshape(10, 7)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    # the failed request wrote nothing and did not break the episode: step 3 follows step 2
    cast = service.spec.validate(openpi_obs(3, prompt))
    np.testing.assert_allclose(np.asarray(out["after_error"]),
                               np.tanh(service.weight @ service.features(cast, 3)).reshape(10, 7), rtol=1e-5, atol=1e-6)


# The LIBERO loop of openpi's examples/libero/main.py, on one WebsocketClientPolicy and without any reset
# between trials, over a scripted stand-in for the simulator (the openpi venv has no MuJoCo): after
# env.reset() the hand is back at its start pose, num_steps_wait no-op steps follow, then the client asks for
# a chunk every replan_steps steps. Each trial's states grasp and release like a real pick-and-place;
# a failed trial loses the object in its last cycle (the fingers close on nothing).
LIBERO_LOOP = r'''
import collections, json, sys
import numpy as np
from openpi_client import websocket_client_policy

args = json.loads(sys.argv[1])
REPLAN, WAIT = 5, 10  # replan_steps, num_steps_wait of openpi's LIBERO example

def trial_frames(success, cycles, seed):
    """(x, gripper width) at each request of one trial."""
    x, out = 0.0, [(0.0, 0.078), (0.0, 0.078)]
    for c in range(cycles):
        out += [(x := x + 0.04, 0.078) for _ in range(3)]
        out += [(x, w) for w in (0.06, 0.045, 0.04, 0.04, 0.04, 0.04)]
        out += [(x := x + 0.04, 0.04) for _ in range(3)]
        last = c == cycles - 1
        out += [(x, w) for w in ((0.02, 0.0, 0.0, 0.0, 0.0) if last and not success else (0.06, 0.078, 0.078, 0.078, 0.078))]
    return out

class ScriptedLibero:
    def __init__(self):
        self.trial = 0
    def reset(self, success, cycles):
        self.frames, self.t, self.trial = trial_frames(success, cycles, self.trial), 0, self.trial + 1
        return self.obs()
    def obs(self):
        k = min(max(self.t - WAIT, 0) // REPLAN, len(self.frames) - 1)
        x, w = self.frames[k]
        jitter = np.random.default_rng(1000 * self.trial + k).normal(0, 0.002, 3)
        state = np.array([x + jitter[0], 0.1 + jitter[1], 1.1 + jitter[2], np.pi, 0.0, 0.0, w / 2, -w / 2])
        img = np.full((224, 224, 3), (7 * k) % 255, np.uint8)
        return {"agentview_image": img, "wrist_image": img, "state": state}
    def step(self, action):
        self.t += 1
        done = (self.t - WAIT) // REPLAN >= len(self.frames)
        return self.obs(), done

client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args["port"])
out = {"metadata": client.get_server_metadata(), "starts": [], "episode_ids": [], "requests": 0}
env = ScriptedLibero()
for task in args["tasks"]:
    for success in task["trials"]:
        obs = env.reset(success, task["cycles"])
        action_plan, t = collections.deque(), 0
        while True:
            if t < WAIT:  # the example lets objects settle with no-op actions; no request
                obs, done = env.step([0, 0, 0, 0, 0, 0, -1])
                t += 1
                continue
            if not action_plan:
                element = {"observation/image": obs["agentview_image"], "observation/wrist_image": obs["wrist_image"],
                           "observation/state": obs["state"], "prompt": task["prompt"]}
                reply = client.infer(element)
                out["requests"] += 1
                if "episode_start" in reply:
                    out["starts"].append(reply["episode_start"])
                    out["episode_ids"].append(reply["episode_id"])
                action_plan.extend(np.asarray(reply["actions"])[:REPLAN])
            obs, done = env.step(action_plan.popleft().tolist())
            t += 1
            if done:
                break
print(json.dumps(out, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
'''


def test_openpi_libero_loop_without_resets_gets_episodes_and_commits(tmp_path):
    """An unmodified openpi client running LIBERO trials back to back: one episode per trial (start-pose
    boundary, prompt change), and the gripper commit judge commits exactly the successful trials."""
    sys.path.insert(0, str(Path(__file__).parent))
    from echo_vla.memory.store import MemoryBank
    from echo_vla.serve.echo import EchoPolicyService
    from test_serve_echo import echo_parts

    python = openpi_python()
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="gripper", commit_judge="gripper")
    tasks = [{"prompt": "put the bowl on the plate", "cycles": 1, "trials": [True, False, True]},
             {"prompt": "put both the alphabet soup and the tomato sauce in the basket", "cycles": 2,
              "trials": [True, False]}]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        args = json.dumps({"port": srv.server.port, "tasks": tasks})
        done = subprocess.run([str(python), "-c", LIBERO_LOOP, args], capture_output=True, text=True, timeout=300,
                              env=env)
        assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["metadata"]["commit_judge"] == "gripper" and out["metadata"]["episode_boundaries"]["start_pose"]
    assert [s["reason"] for s in out["starts"]] == ["first", "start_pose", "start_pose", "prompt", "start_pose"]
    assert len(set(out["episode_ids"])) == 5  # five trials, five episodes
    ended = [s["previous"] for s in out["starts"][1:]]  # trials 1-4, each judged when the next one began
    assert [e["success"] for e in ended] == [True, False, True, True]
    assert [(e["committed"], e["discarded"]) for e in ended] == [(2, 0), (0, 1), (2, 0), (4, 0)]
    assert ended[0]["verdict"]["reached"] == ["grasp_1", "release_1"]
    assert ended[1]["verdict"]["reached"] == ["grasp_1"]  # the object was lost: no release
    reopened = MemoryBank.open(tmp_path / "bank")  # trial 5 (failed) was judged at the disconnect
    try:
        assert reopened.counts() == {"pool": 0, "committed": 8, "tree": 0}
        subgoals = sorted(e.subgoal for e in reopened.pool_entries("committed"))
        assert subgoals == ["grasp_1", "grasp_1", "grasp_1", "grasp_2", "release_1", "release_1", "release_1",
                            "release_2"]
    finally:
        reopened.close()
