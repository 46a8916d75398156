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
