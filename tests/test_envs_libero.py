"""LIBERO through the project interface: config, suite metadata, scripted controller with predicate
sub-goals (physics only), and one rendered smoke test of the image conventions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libero.libero")

from echo_vla.envs import expert_for, make_env  # noqa: E402
from echo_vla.envs.base import resize_with_pad, rotate_180  # noqa: E402
from echo_vla.envs.libero import MAX_STEPS, SUITES, list_tasks  # noqa: E402
from echo_vla.rollout import rollout  # noqa: E402
from echo_vla.subgoals import OracleJudge  # noqa: E402

pytestmark = pytest.mark.sim


def test_config_is_written_to_a_project_folder_and_import_never_prompts(tmp_path):
    env = {**os.environ, "HOME": str(tmp_path), "ECHO_VLA_CACHE": str(tmp_path / "cache")}
    env.pop("LIBERO_CONFIG_PATH", None)
    code = ("from echo_vla.envs.libero import list_tasks; import os; "
            "print(len(list_tasks('libero_10')), os.environ['LIBERO_CONFIG_PATH'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL, capture_output=True,
                         text=True, timeout=120, check=True)
    n, folder = out.stdout.strip().splitlines()[-1].split()
    assert n == "10" and Path(folder) == tmp_path / "cache" / "libero"
    cfg = json.loads((Path(folder) / "config.yaml").read_text())  # written as JSON, which YAML reads
    assert Path(cfg["assets"]).is_dir() and Path(cfg["bddl_files"], "libero_10").is_dir()
    assert Path(cfg["init_states"], "libero_10").is_dir()
    assert not (tmp_path / ".config").exists(), "nothing is written to the user's own LIBERO config"


def test_suites_have_ten_tasks_and_official_max_steps():
    assert MAX_STEPS == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
                         "libero_90": 400}
    for suite in SUITES:
        assert len(list_tasks(suite)) == 10
    assert list_tasks("libero_10")[0] == "put both the alphabet soup and the tomato sauce in the basket"


@pytest.mark.slow
def test_scripted_controller_completes_libero10_predicates_as_subgoal_events():
    env = make_env("libero:libero_10:0")  # physics only
    try:
        assert (env.action_dim, env.max_steps) == (7, 520)
        names = env.subgoal_names()
        assert names == ["in(alphabet_soup_1, basket_1_contain_region)", "in(tomato_sauce_1, basket_1_contain_region)"]
        ep = rollout(env, expert_for(env), seed=0, judge=OracleJudge.for_env(env))
        assert ep.state.shape[1] == 8 and ep.action.shape[1] == 7 and ep.init_state == 0
        assert ep.success and ep.verified
        assert [e.name for e in ep.events] == names  # the controller does them in goal order
        first, second = (e.step for e in ep.events)
        assert 0 < first < second == ep.num_steps - 1
        # each predicate turns true at its event and the signals agree with the events
        for ev in ep.events:
            sig = ep.signals[ev.name]
            assert sig[ev.step] and not sig[: ev.step].any()
        # the gripper was closed (holding a can) while carrying and opening at the end: the episode ends the
        # step the second can lands, mid-release, where the width reached differs by a few mm between CPUs
        # (0.071 here, above 0.075 on the CI machine), so the test asks for the release, not its end point
        width = ep.state[:, 6] - ep.state[:, 7]
        carrying = width[first - 40 : first - 20].max()
        assert carrying < 0.075 and width[-1] > carrying + 0.005
    finally:
        env.close()


@pytest.mark.slow
def test_rendered_observations_have_the_documented_shapes_and_orientation():
    env = make_env("libero:libero_object:0", render=True)
    try:
        obs = env.reset(seed=0, init_state=1)
        for key in ("image", "wrist_image"):
            assert obs[key].shape == (224, 224, 3) and obs[key].dtype == np.uint8
        assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
        raw = env.raw
        eef = raw.sim.data.site_xpos[raw.robots[0].eef_site_id]
        assert np.allclose(obs["state"][:3], eef, atol=1e-5)
        # our frame is the raw render rotated by 180 degrees and padded-resized to 224
        rgb, depth = raw.sim.render(camera_name="agentview", width=256, height=256, depth=True)
        assert np.abs(resize_with_pad(rotate_180(rgb), 224).astype(int) - obs["image"].astype(int)).mean() < 1.0
        # and that rotation makes the image upright: the far end of the table (larger depth) is at the top
        upright_depth = rotate_180(depth[..., None])[..., 0]
        assert upright_depth[:40].mean() > upright_depth[-40:].mean()
        obs2, _, _, _ = env.step(np.zeros(7))
        assert obs2["image"].shape == (224, 224, 3)
    finally:
        env.close()
