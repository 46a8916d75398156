"""The LIBERO eval path through the server: RemotePolicy + remote_rollout against ``echo-vla serve``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero.libero")

from echo_vla.envs import make_env  # noqa: E402
from echo_vla.serve import BackgroundServer, LinearPolicyService, ServerConfig  # noqa: E402
from echo_vla.serve.client import remote_policy_from_url, remote_rollout  # noqa: E402

pytestmark = pytest.mark.sim


def test_libero_episode_through_the_server():
    service = LinearPolicyService(horizon=10, action_dim=7, seed=0)
    env = make_env("libero:libero_10:0", render=True)  # 224x224 agentview + wrist frames, 8-d state
    try:
        with BackgroundServer(service, ServerConfig(port=0)) as srv:
            policy = remote_policy_from_url(f"{srv.url}?replan=5")
            assert policy.metadata["action_dim"] == env.action_dim == 7
            ep = remote_rollout(env, policy, seed=0, max_steps=12)
            policy.close()
    finally:
        env.close()
    assert ep.num_steps == 12 and policy.requests == 3  # a new chunk at steps 0, 5 and 10
    assert np.isfinite(ep.action).all() and np.abs(ep.action).max() <= 1.0
    server = ep.meta["server"]
    assert server["success"] is False and server["steps"] == 3 and server["discarded"] == 3
    assert service.committed == []  # a failed episode never reaches memory
