"""Checkpoint cameras matched to env cameras by name (no LeRobot needed), and the CPU bridge for ECHO."""

from __future__ import annotations

import pytest
import torch

from cli_text import words
from echo_vla.eval.lerobot import CpuBridge, check_variant_inputs, language_tail
from echo_vla.policies.base import BackboneAdapter
from echo_vla.policies.lerobot import match_cameras


def test_libero_and_openpi_camera_names_match_by_name():
    assert match_cameras(["observation.images.image", "observation.images.image2"]) == {
        "observation.images.image": "image", "observation.images.image2": "wrist_image"}
    assert match_cameras(["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"]) == {
        "observation.images.base_0_rgb": "image", "observation.images.left_wrist_0_rgb": "wrist_image"}
    # order does not matter: the wrist camera listed first still goes to the wrist
    assert match_cameras(["observation.images.wrist", "observation.images.front"]) == {
        "observation.images.wrist": "wrist_image", "observation.images.front": "image"}


def test_camera_mismatches_are_clear_errors():
    with pytest.raises(ValueError, match=r"cannot match the checkpoint's camera\(s\) \['observation.images.cam0'\]"):
        match_cameras(["observation.images.cam0"])
    with pytest.raises(ValueError, match="both match the env camera 'image'"):
        match_cameras(["observation.images.front", "observation.images.agentview"])
    with pytest.raises(ValueError, match="which the checkpoint does not have"):
        match_cameras(["observation.images.image"], {"observation.images.cam9": "image"})
    with pytest.raises(ValueError, match="the env's cameras are"):
        match_cameras(["observation.images.cam0"], {"observation.images.cam0": "depth"})
    assert match_cameras(["observation.images.cam0"], {"observation.images.cam0": "wrist_image"}) == {
        "observation.images.cam0": "wrist_image"}


def test_variant_inputs_are_checked_before_anything_loads():
    check_variant_inputs("vanilla")
    check_variant_inputs("short_term", hae="h", pathway="p")
    check_variant_inputs("echo", hae="h", pathway="p", memory="m", alpha_0=0.1)
    with pytest.raises(ValueError, match="needs --hae, --pathway, --memory"):
        check_variant_inputs("flat_knn")
    with pytest.raises(ValueError, match="do not apply to the vanilla|do\\(es\\) not apply to the vanilla"):
        check_variant_inputs("vanilla", memory="m")


def test_language_sits_at_the_end_of_the_prefix_except_smolvlas_state_token():
    assert language_tail("pi0") == language_tail("pi05") == 0 and language_tail("smolvla") == 1
    h = torch.arange(40.0).reshape(1, 40, 1).expand(1, 40, 2)
    mask, lang = torch.ones(1, 40, dtype=torch.bool), torch.ones(1, 12, dtype=torch.bool)
    lang[0, -2:] = False  # padded language tokens do not count
    assert BackboneAdapter.language_pool(h, mask, lang)[0, 0] == sum(range(28, 38)) / 10
    assert BackboneAdapter.language_pool(h, mask, lang, tail=1)[0, 0] == sum(range(27, 37)) / 10
    with pytest.raises(ValueError):
        BackboneAdapter.language_pool(h[:, :5], mask[:, :5], lang)


def test_cpu_bridge_hands_the_source_cpu_tensors():
    seen = {}

    class Source:
        def residual(self, h, h_mask, suffix):
            seen.update(h=h.device.type, m=h_mask.device.type, s=tuple(suffix.shape))
            return torch.ones(h.shape[0], 1, suffix.shape[-1])

    out = CpuBridge(Source()).residual(torch.zeros(2, 5, 8), torch.ones(2, 5, dtype=torch.bool), torch.zeros(2, 7, 4))
    assert seen == {"h": "cpu", "m": "cpu", "s": (2, 1, 4)} and out.shape == (2, 1, 4)


def test_lerobot_policies_without_lerobot_are_a_usage_error_naming_the_fix():
    pytest.importorskip("typer")
    import importlib.util

    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("LeRobot is installed here")
    from typer.testing import CliRunner

    from echo_vla.cli import app

    res = CliRunner().invoke(app, ["eval", "--tasks", "libero:libero_spatial:0", "--policy", "lerobot:/nowhere",
                                   "--variant", "vanilla"])
    assert res.exit_code == 2 and "LeRobot is not installed" in words(res.output)
