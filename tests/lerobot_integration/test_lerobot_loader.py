"""`load_lerobot_policy` (the CLI's `--policy lerobot:<repo-or-path>`) on saved tiny checkpoints."""

from __future__ import annotations

import contextlib

import pytest

pytest.importorskip("lerobot")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot_helpers import ProjSource, chunk, widths  # noqa: E402

from echo_vla.policies.lerobot import LeRobotPolicy, load_lerobot_policy  # noqa: E402
from echo_vla.policies.lerobot_tiny import build_tiny_policy, tiny_backbones, tiny_batch  # noqa: E402

pytestmark = pytest.mark.lerobot


def _save(tiny, folder):
    tiny.policy.save_pretrained(folder)
    tiny.preprocessor.save_pretrained(folder)
    tiny.postprocessor.save_pretrained(folder)
    return folder


def _loading(kind, tiny):
    # A tiny pi0/pi0.5 checkpoint names the full-size Gemma variants: reload it with the narrow backbones.
    return tiny_backbones(kind, tiny.folder, tiny.spec) if kind != "smolvla" else contextlib.nullcontext()


def test_roundtrip_gives_the_same_policy(kind, tiny, tmp_path):
    folder = _save(tiny, tmp_path / "ckpt")
    with _loading(kind, tiny):
        loaded = load_lerobot_policy(f"lerobot:{folder}", device="cpu")
    assert isinstance(loaded, LeRobotPolicy) and loaded.policy_type == kind
    batch = tiny_batch(tiny)
    assert torch.equal(chunk(loaded.policy, batch), chunk(tiny.policy, batch))

    # env observation -> LeRobot observation -> processors -> action, with ECHO attached and detached
    obs = {
        "state": np.array([0.2, 0.0, -0.1], dtype=np.float32),
        "image": np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8),
    }
    raw = loaded.to_observation(obs, "open the drawer")
    assert raw["observation.images.front"].shape == (3, 32, 32) and raw["observation.images.front"].max() <= 1
    loaded.reset()
    torch.manual_seed(0)
    plain = loaded.select_action(dict(raw))
    source = ProjSource(*widths(loaded.policy))
    adapter = loaded.attach(source)
    loaded.reset()
    torch.manual_seed(0)
    with_zero_proj = loaded.select_action(dict(raw))
    source.randomize(seed=9)
    loaded.reset()
    torch.manual_seed(0)
    with_residual = loaded.select_action(dict(raw))
    adapter.detach()
    assert plain.shape == (1, tiny.spec.action_dim)
    assert torch.equal(plain, with_zero_proj)
    assert not torch.equal(plain, with_residual)


def test_weights_that_did_not_load_are_an_error(tmp_path):
    tiny = build_tiny_policy("pi0", tmp_path / "pi0")
    folder = _save(tiny, tmp_path / "ckpt")
    # LeRobot's pi0 from_pretrained swallows a failed load and returns random weights; the loader must not.
    from safetensors.torch import load_file, save_file

    state = load_file(folder / "model.safetensors")
    state["model.action_out_proj.weight"] = torch.zeros_like(state["model.action_out_proj.weight"][:1])
    save_file(state, folder / "model.safetensors")
    with tiny_backbones("pi0", tiny.folder, tiny.spec), pytest.raises(RuntimeError, match="did not load"):
        load_lerobot_policy(str(folder))


def test_bad_specs_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        load_lerobot_policy("lerobot:")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="model.safetensors"):
        load_lerobot_policy(f"lerobot:{empty}")
    with pytest.raises(ValueError, match="unavailable"):
        load_lerobot_policy("lerobot:nobody/no-such-policy")  # offline: no cached copy

    from lerobot.policies.act.configuration_act import ACTConfig

    act = tmp_path / "act"
    act.mkdir()
    ACTConfig(push_to_hub=False)._save_pretrained(act)
    (act / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="ECHO adapts pi0, pi05, smolvla"):
        load_lerobot_policy(str(act))


def test_observation_conversion_checks_the_state_width(tmp_path):
    tiny = build_tiny_policy("smolvla", tmp_path)
    loaded = LeRobotPolicy(tiny.policy, tiny.preprocessor, tiny.postprocessor, "smolvla", str(tmp_path))
    with pytest.raises(ValueError, match="expects 3"):
        loaded.to_observation({"state": np.zeros(5, dtype=np.float32)}, "push the button")
    with pytest.raises(ValueError, match="HxWx3"):
        loaded.to_observation({"state": np.zeros(3), "image": np.zeros((3, 32, 32), dtype=np.uint8)}, "x")
