"""Observation conventions, env specs and import hygiene (no simulator needed)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from echo_vla.envs import expand_env_specs, list_suites, parse_env_spec
from echo_vla.envs.base import quat_to_axis_angle, resize_bilinear, resize_with_pad, rotate_180


def test_rotate_180_moves_top_left_to_bottom_right():
    img = np.zeros((4, 6, 3), np.uint8)
    img[0, 0] = [255, 1, 2]
    out = rotate_180(img)
    assert out[3, 5].tolist() == [255, 1, 2] and out[0, 0].tolist() == [0, 0, 0]
    assert out.flags["C_CONTIGUOUS"]


def test_resize_with_pad_keeps_aspect_and_pads_with_zeros():
    img = np.full((100, 200, 3), 200, np.uint8)
    out = resize_with_pad(img, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    # 200x100 -> 224x112, centred: 56 black rows above and below
    assert (out[:56] == 0).all() and (out[-56:] == 0).all()
    assert (out[56:168] == 200).all()


def test_resize_bilinear_reproduces_a_linear_ramp():
    ramp = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (8, 1, 3))  # value = column index
    out = resize_bilinear(ramp, 8, 128).astype(np.float32)
    # with half-pixel centres output pixel j samples input column 2j + 0.5
    expected = 2 * np.arange(128) + 0.5
    assert np.abs(out[0, :, 0] - expected).max() <= 1.0
    same = resize_bilinear(ramp, 8, 256)
    assert np.array_equal(same, ramp)


@pytest.mark.parametrize("axis", [np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0.6, 0.0, 0.8])])
@pytest.mark.parametrize("angle", [0.3, 1.5, 3.0])
def test_quat_to_axis_angle_matches_the_rotation(axis, angle):
    q = np.r_[axis * np.sin(angle / 2), np.cos(angle / 2)]  # xyzw
    aa = quat_to_axis_angle(q)
    assert np.allclose(aa, axis * angle, atol=1e-5)
    assert np.allclose(quat_to_axis_angle(np.r_[0, 0, 0, 1.0]), 0)


def test_env_specs_parse_and_reject():
    assert parse_env_spec("metaworld:pick-place-v3") == ("metaworld", "pick-place-v3", None)
    assert parse_env_spec("libero:libero_10:3") == ("libero", "libero_10", 3)
    for bad in ["pick-place-v3", "libero:libero_10", "libero:libero_10:x", "gym:foo"]:
        with pytest.raises(ValueError, match="bad environment spec"):
            parse_env_spec(bad)


def test_suites_list_official_task_sets():
    suites = list_suites()
    assert len(suites["metaworld_mt10"]) == 10 and "metaworld:pick-place-v3" in suites["metaworld_mt10"]
    assert len(suites["metaworld_ml10_train"]) == 10 and len(suites["metaworld_ml10_test"]) == 5
    assert set(suites["metaworld_ml10_train"]).isdisjoint(suites["metaworld_ml10_test"])
    assert suites["libero_10"][3] == "libero:libero_10:3"
    assert len(suites["libero_90"]) == 90 and suites["libero_90"][-1] == "libero:libero_90:89"  # cross-suite sources
    specs = expand_env_specs("mt10,libero:libero_goal:1")
    assert len(specs) == 11 and specs[-1] == "libero:libero_goal:1"
    union = expand_env_specs("mt10,ml10_train,ml10_test")  # overlapping suites: each task once
    assert len(union) == len(set(union)) == 16
    with pytest.raises(ValueError):
        expand_env_specs("nonsense")


def test_importing_envs_and_subgoals_loads_no_simulator_and_no_torch():
    code = ("import sys, echo_vla.envs, echo_vla.subgoals, echo_vla.rollout;"
            "bad=[m for m in ('torch','metaworld','libero','robosuite','mujoco') if m in sys.modules];"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
