"""Simulators on worker processes, the policy batched in the runner: the same episodes as in-process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from echo_vla.eval.distributed import DistributedConfig, EnvPool
from echo_vla.eval.protocols import ProtocolConfig, VariantSpec, evaluate_all
from echo_vla.eval.rollouts import run_batch

pytest.importorskip("metaworld")
TASK = "metaworld:reach-v3"


class _WavePolicy:
    """A deterministic batch policy whose actions depend on each row's state (so the rollouts diverge)."""

    chunk_size = 4

    def reset(self, instruction, batch, source="", row_seeds=None):
        self.calls = 0

    def act(self, states):
        self.calls += 1
        s = np.asarray(states, np.float32)
        t = np.arange(self.chunk_size, dtype=np.float32)[None, :, None]
        return np.tanh(np.sin(3 * s[:, None, :4] + t)).astype(np.float32)

    def hidden(self, states):
        return np.asarray(states, np.float32)[:, :8]

    def instruction_hidden(self):
        return np.zeros(8, np.float32)


def test_config_is_checked():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        DistributedConfig(workers=0)
    with pytest.raises(ValueError, match="backend must be one of"):
        DistributedConfig(backend="slurm")
    with pytest.raises(ValueError, match="needs the ray backend"):
        DistributedConfig(workers=2, backend="process", address="ray://head:10001")
    assert DistributedConfig(workers=1).resolved() == "local"


@pytest.mark.sim
def test_two_worker_processes_give_the_single_process_episodes(tmp_path):
    seeds = [5035, 5036, 5037]
    t0 = time.perf_counter()
    with EnvPool(TASK, 3, DistributedConfig(workers=1, backend="local")) as pool:
        ref = run_batch(TASK, seeds, _WavePolicy(), replan_every=2, max_steps=30, envs=pool.envs, record=True)
    local_s = time.perf_counter() - t0
    with EnvPool(TASK, 3, DistributedConfig(workers=2, backend="process")) as pool:
        assert pool.backend == "process" and len(pool.hosts) == 2
        got = run_batch(TASK, seeds, _WavePolicy(), replan_every=2, max_steps=30, envs=pool.envs, record=True)
    for a, b in zip(ref.episodes, got.episodes, strict=True):
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        assert (a.success, a.num_steps, a.instruction, a.verified) == (b.success, b.num_steps, b.instruction, b.verified)
    assert np.abs(ref.episodes[0].state - ref.episodes[1].state).max() > 1e-3  # the rows really differ
    assert local_s > 0

    # the protocol runner with workers: the same outcomes, episode by episode
    protocol = dict(tasks=[TASK], seeds=[0], episodes=3, max_steps=20, replan_every=2)
    specs = [VariantSpec("wave", lambda s: _WavePolicy())]
    one = evaluate_all(specs, ProtocolConfig(**protocol), progress=False, log=None)[0]
    two = evaluate_all(specs, ProtocolConfig(**protocol, workers=2, backend="process"), progress=False, log=None)[0]
    key = lambda r: [(o.task, o.seed, o.trial, o.success, o.steps) for o in r.outcomes]  # noqa: E731
    assert key(one) == key(two)


def test_a_worker_that_cannot_build_its_environment_is_a_clear_error():
    with pytest.raises(RuntimeError, match="environment worker failed: ValueError: bad environment spec"):
        EnvPool("nonsense:task", 2, DistributedConfig(workers=2, backend="process"))
