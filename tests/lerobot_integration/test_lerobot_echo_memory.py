"""The real ECHO (HAE + cone-tree memory + fusion + injector) on tiny LeRobot pi0, pi0.5 and SmolVLA."""

from __future__ import annotations

import pytest

pytest.importorskip("lerobot")

import torch  # noqa: E402
from lerobot_helpers import ProjSource, chunk, widths  # noqa: E402

from echo_vla.fusion import EchoConfig, EchoMemory  # noqa: E402
from echo_vla.hae import HyperbolicAutoencoder  # noqa: E402
from echo_vla.memory import ConeTree, EntryTable  # noqa: E402
from echo_vla.policies.lerobot import attach_echo  # noqa: E402
from echo_vla.policies.lerobot_tiny import tiny_batch  # noqa: E402

pytestmark = pytest.mark.lerobot

INSTRUCTION = "pick up the red block"


def _echo_for(tiny) -> EchoMemory:
    """An EchoMemory whose cone tree holds h of the policy's own prefixes, recorded through the adapter."""
    width, expert_width = widths(tiny.policy)
    torch.manual_seed(0)
    hae = HyperbolicAutoencoder(width, latent_dim=16, hidden_dim=32, dropout=0.0).eval()
    config = EchoConfig(variant="cone_tree", latent_dim=16, heads=2, gate_hidden=16, k_ret=2)
    recorder = EchoMemory(
        hae, expert_width, config=EchoConfig(variant="short_term", latent_dim=16, heads=2, gate_hidden=16)
    )
    recorder.reset(INSTRUCTION)
    probe = ProjSource(width, expert_width)
    with attach_echo(tiny.policy, probe) as adapter:
        for seed in range(4):
            actions = chunk(tiny.policy, tiny_batch(tiny, seed=seed))
            for row in range(2):
                recorder.record_transition(
                    adapter.last_hidden[row : row + 1],
                    f"subgoal {seed}",
                    actions[row].numpy(),
                    h_mask=adapter.last_mask[row : row + 1],
                )
    tree = ConeTree.build(EntryTable.from_entries(recorder.pending))
    echo = EchoMemory(hae, expert_width, memory=tree, config=config)
    echo.reset(INSTRUCTION)
    return echo


def test_echo_memory_attached_to_lerobot_policy(tiny):
    policy = tiny.policy
    echo = _echo_for(tiny)
    batch = tiny_batch(tiny, seed=11)
    base = chunk(policy, batch)
    weights = {k: v.clone() for k, v in policy.state_dict().items()}

    with attach_echo(policy, echo, freeze_backbone=True):
        # zero-initialised proj: a real memory lookup happens and the actions do not move
        assert torch.equal(chunk(policy, batch), base)
        assert len(echo.traces) == 1 and len(echo.traces[-1]["ids"][0]) == 2  # B=2 rows, k_ret=2 each

        # one training step of the memory pathway with the backbone frozen
        optimizer = torch.optim.Adam(echo.pathway_parameters(), lr=0.05)
        policy.train()
        loss, _ = policy.forward(dict(tiny_batch(tiny, seed=12, with_actions=True)))
        loss.backward()
        assert echo.injector.proj.weight.grad.abs().sum() > 0
        assert all(p.grad is None for p in policy.parameters())
        optimizer.step()
        policy.eval()
        trained = chunk(policy, batch)
    assert (trained - base).abs().max().item() > 1e-4  # the trained pathway now steers the actions
    assert all(torch.equal(weights[k], v) for k, v in policy.state_dict().items())
    assert torch.equal(chunk(policy, batch), base)  # detached
