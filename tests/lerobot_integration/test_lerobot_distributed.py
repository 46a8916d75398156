"""The LIBERO protocol at tiny size on a local Ray cluster (tiny random pi0, 2 simulator workers, the policy
batched in the runner) equals the single-process run episode by episode."""

from __future__ import annotations

import json
import time

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("libero")

import numpy as np  # noqa: E402
from lerobot_helpers import libero_spec  # noqa: E402

from echo_vla.eval.distributed import DistributedConfig, EnvPool  # noqa: E402
from echo_vla.eval.lerobot import LeRobotBatchPolicy  # noqa: E402
from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate_all, noise_seed  # noqa: E402
from echo_vla.eval.rollouts import run_batch  # noqa: E402
from echo_vla.policies.lerobot_tiny import build_tiny_policy  # noqa: E402

pytestmark = [pytest.mark.lerobot, pytest.mark.sim]
TASK = "libero:libero_spatial:0"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return build_tiny_policy("pi0", tmp_path_factory.mktemp("pi0"), spec=libero_spec(), seed=0)


def _episodes(tiny, config, trials=4, steps=6):
    seeds = list(range(trials))
    with EnvPool(TASK, trials, config, {"render": True}) as pool:
        policy = LeRobotBatchPolicy(tiny)
        try:
            t0 = time.perf_counter()
            res = run_batch(TASK, seeds, policy, replan_every=2, max_steps=steps, envs=pool.envs,
                            row_seeds=[noise_seed(0, i) for i in seeds], init_states=seeds)
            return res.episodes, time.perf_counter() - t0, pool.backend
        finally:
            policy.close()


def test_ray_two_workers_equal_the_single_process_run(tiny, tmp_path):
    pytest.importorskip("ray")
    import ray

    try:
        ref, t_local, b1 = _episodes(tiny, DistributedConfig(workers=1, backend="local"))
        got, t_ray, b2 = _episodes(tiny, DistributedConfig(workers=2, backend="ray"))
        assert (b1, b2) == ("local", "ray")
        for a, b in zip(ref, got, strict=True):
            assert a.init_state == b.init_state and a.instruction == b.instruction
            np.testing.assert_array_equal(a.state, b.state)
            np.testing.assert_array_equal(a.action, b.action)
            assert (a.success, a.num_steps) == (b.success, b.num_steps)
        assert [e.init_state for e in ref] == [0, 1, 2, 3]  # init state i for trial i
        assert np.abs(ref[0].action - ref[1].action).max() > 1e-3

        # the protocol runner on the same cluster, through the same code path
        protocol = dict(tasks=[TASK], seeds=[0], episodes=4, max_steps=6, replan_every=2, env_kwargs={"render": True})
        specs = [VariantSpec("vanilla", lambda s: LeRobotBatchPolicy(tiny, seed=s))]
        timings = {}
        outcomes = {}
        for name, extra in (("1 process", {}), ("2 ray workers", {"workers": 2, "backend": "ray"})):
            t0 = time.perf_counter()
            r = evaluate_all(specs, ProtocolConfig(**protocol, **extra), progress=False, log=None)[0]
            timings[name] = round(time.perf_counter() - t0, 1)
            outcomes[name] = [(o.trial, o.success, o.steps) for o in r.outcomes]
        assert outcomes["1 process"] == outcomes["2 ray workers"]
        (tmp_path / "timings.json").write_text(json.dumps({"rollout_s": {"local": t_local, "ray": t_ray}, **timings}))
        print("protocol wall time (s):", timings, "| run_batch only:", round(t_local, 1), round(t_ray, 1))
    finally:
        if ray.is_initialized():
            ray.shutdown()
