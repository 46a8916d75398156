"""ECHO adapters on tiny random LeRobot pi0, pi0.5 and SmolVLA policies (the real LeRobot 0.6.1 classes)."""

from __future__ import annotations

import pytest

pytest.importorskip("lerobot")

import torch  # noqa: E402
from lerobot_helpers import ProjSource, chunk, widths  # noqa: E402

from echo_vla.policies.base import BackboneAdapter  # noqa: E402
from echo_vla.policies.lerobot import (  # noqa: E402
    ADAPTERS,
    PI0Adapter,
    SmolVLAAdapter,
    adapter_for,
    attach_echo,
)
from echo_vla.policies.lerobot_tiny import TinySpec, build_tiny_policy, tiny_batch  # noqa: E402

pytestmark = pytest.mark.lerobot


def _norm(policy):
    return ADAPTERS[policy.config.type]().final_norm(policy.model)


def _snapshot(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def test_zero_proj_leaves_chunk_unchanged(tiny, source):
    batch = tiny_batch(tiny)
    before = chunk(tiny.policy, batch)
    with attach_echo(tiny.policy, source) as adapter:
        during = chunk(tiny.policy, batch)
        assert adapter.attached and source.calls == 1
    assert before.shape == (2, tiny.spec.chunk_size, tiny.spec.action_dim)
    assert torch.equal(during, before)


def test_select_action_through_processors_unchanged_with_zero_proj(tiny, source):
    """The whole LeRobot path: raw observation + task string -> local tokenizer -> select_action."""
    obs = {
        "observation.state": torch.tensor([0.1, -0.2, 0.3]),
        "observation.images.front": torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(0)),
        "task": "pick up the red block",
    }

    def run() -> list[torch.Tensor]:
        tiny.policy.reset()
        torch.manual_seed(7)
        return [tiny.postprocessor(tiny.policy.select_action(tiny.preprocessor(dict(obs)))) for _ in range(3)]

    before = run()
    with attach_echo(tiny.policy, source):
        during = run()
    # select_action pops a queued chunk: three actions, one chunk, one memory lookup.
    assert source.calls == 1
    assert all(torch.equal(a, b) for a, b in zip(before, during, strict=True))
    assert before[0].shape == (1, tiny.spec.action_dim)


def test_nonzero_residual_changes_chunk_once_per_chunk(tiny, source):
    batch = tiny_batch(tiny)
    before = chunk(tiny.policy, batch)
    source.randomize(seed=1)
    core = tiny.policy.model
    calls = {"suffix": 0}
    with attach_echo(tiny.policy, source):
        wrapped = core.embed_suffix

        def counting(*args, **kwargs):
            calls["suffix"] += 1
            return wrapped(*args, **kwargs)

        object.__setattr__(core, "embed_suffix", counting)
        during = chunk(tiny.policy, batch)
        object.__setattr__(core, "embed_suffix", wrapped)
    assert calls["suffix"] == tiny.spec.num_steps  # every denoising step re-embeds the suffix
    assert source.calls == 1  # ... but the memory residual is computed once for the chunk
    assert (during - before).abs().max().item() > 1e-3


def test_detach_restores_policy_exactly(tiny, source):
    policy, core = tiny.policy, tiny.policy.model
    batch = tiny_batch(tiny)
    before = chunk(policy, batch)
    weights = _snapshot(policy)
    hooks_before = dict(_norm(policy)._forward_hooks)
    source.randomize(seed=2)
    adapter = attach_echo(policy, source)
    assert "embed_prefix" in core.__dict__ and "embed_suffix" in core.__dict__
    assert len(_norm(policy)._forward_hooks) == len(hooks_before) + 1
    changed = chunk(policy, batch)
    adapter.detach()
    assert "embed_prefix" not in core.__dict__ and "embed_suffix" not in core.__dict__
    assert dict(_norm(policy)._forward_hooks) == hooks_before
    assert core.embed_suffix.__func__ is type(core).embed_suffix
    after_weights = _snapshot(policy)
    assert weights.keys() == after_weights.keys()
    assert all(torch.equal(weights[k], after_weights[k]) for k in weights)
    assert not torch.equal(changed, before)
    assert torch.equal(chunk(policy, batch), before)
    # detached means detached: the source is not consulted any more
    calls = source.calls
    chunk(policy, batch)
    assert source.calls == calls


def test_training_step_moves_only_echo_parameters_when_frozen(tiny, source):
    policy = tiny.policy
    flags = {n: p.requires_grad for n, p in policy.named_parameters()}
    weights = _snapshot(policy)
    source.randomize(seed=3, std=0.1)
    proj_before = source.proj.weight.detach().clone()
    optimizer = torch.optim.SGD(source.parameters(), lr=0.1)
    batch = tiny_batch(tiny, with_actions=True, seed=4)
    with attach_echo(policy, source, freeze_backbone=True):
        policy.train()
        loss, _ = policy.forward(dict(batch))
        loss.backward()
        assert all(p.grad is None for p in policy.parameters())
        assert source.proj.weight.grad is not None and source.proj.weight.grad.abs().sum() > 0
        optimizer.step()
    policy.eval()
    assert not torch.equal(source.proj.weight, proj_before)
    after = _snapshot(policy)
    assert all(torch.equal(weights[k], after[k]) for k in weights)
    assert {n: p.requires_grad for n, p in policy.named_parameters()} == flags


def test_training_without_freezing_trains_expert_and_echo_together(tiny, source):
    policy = tiny.policy
    source.randomize(seed=5, std=0.1)
    with attach_echo(policy, source):
        policy.train()
        loss, _ = policy.forward(dict(tiny_batch(tiny, with_actions=True)))
        loss.backward()
    assert source.proj.weight.grad.abs().sum() > 0
    assert policy.model.action_out_proj.weight.grad.abs().sum() > 0
    frozen = [p for p in policy.parameters() if not p.requires_grad]
    assert all(p.grad is None for p in frozen)  # e.g. SmolVLA's VLM, frozen by its own config


def test_hidden_states_shape_and_mask(tiny, source):
    lengths = [tiny.spec.tokenizer_max_length, 5]
    batch = tiny_batch(tiny, lengths=lengths)
    with attach_echo(tiny.policy, source) as adapter:
        chunk(tiny.policy, batch)
        h, mask = adapter.last_hidden, adapter.last_mask
    width, _ = widths(tiny.policy)
    lang = tiny.spec.tokenizer_max_length
    n_img = 4 if tiny.policy.config.type != "smolvla" else 1  # SigLIP patches; SmolVLA pixel-shuffles to 1
    n_state = 1 if tiny.policy.config.type == "smolvla" else 0  # SmolVLA puts the state token in the prefix
    assert h.shape == (2, n_img + lang + n_state, width)
    assert h.dtype == torch.float32 and mask.dtype == torch.bool
    assert mask[:, n_img : n_img + lang].tolist() == batch["observation.language.attention_mask"].tolist()
    assert mask.sum(dim=1).tolist() == [n_img + n + n_state for n in lengths]
    # the source was handed exactly these
    assert torch.equal(source.seen[0][0], h) and torch.equal(source.seen[0][1], mask)


def test_padded_positions_do_not_reach_the_residual(tiny, source):
    """Garbage at padded language positions changes h there, never h_last or the residual."""
    source.randomize(seed=6)
    batch = tiny_batch(tiny, lengths=[tiny.spec.tokenizer_max_length, 4])
    other = dict(batch)
    tokens = batch["observation.language.tokens"].clone()
    pad = ~batch["observation.language.attention_mask"]
    tokens[pad] = 17  # a real word id instead of the pad id
    other["observation.language.tokens"] = tokens
    with attach_echo(tiny.policy, source) as adapter:
        chunk(tiny.policy, batch)
        h1, m1 = adapter.last_hidden, adapter.last_mask
        chunk(tiny.policy, other)
        h2, m2 = adapter.last_hidden, adapter.last_mask
    assert torch.equal(m1, m2)
    assert not torch.allclose(h1[~m1], h2[~m2])  # padded positions do hold different values...
    torch.testing.assert_close(h1[m1], h2[m2], rtol=1e-5, atol=1e-5)  # ...valid ones do not
    torch.testing.assert_close(BackboneAdapter.pick_last(h1, m1), BackboneAdapter.pick_last(h2, m2))
    torch.testing.assert_close(
        source.proj(BackboneAdapter.pick_last(h1, m1)), source.proj(BackboneAdapter.pick_last(h2, m2))
    )


@pytest.mark.parametrize("kind", ["pi0", "smolvla"])
def test_missing_camera_is_masked_out(kind, tmp_path):
    spec = TinySpec(cameras=("observation.images.front", "observation.images.wrist"))
    tiny = build_tiny_policy(kind, tmp_path, spec=spec)
    source = ProjSource(*widths(tiny.policy))
    batch = tiny_batch(tiny)
    del batch["observation.images.wrist"]
    n_img = 4 if kind == "pi0" else 1
    lang, n_state = spec.tokenizer_max_length, int(kind == "smolvla")
    if kind == "smolvla":
        # SmolVLA drops a missing camera from the prefix unless config.empty_cameras asks for a padded one.
        with attach_echo(tiny.policy, source) as adapter:
            chunk(tiny.policy, batch)
            assert adapter.last_mask.shape == (2, n_img + lang + n_state)
        tiny.policy.config.empty_cameras = 1
    with attach_echo(tiny.policy, source) as adapter:
        chunk(tiny.policy, batch)
        mask = adapter.last_mask
    assert mask.shape == (2, 2 * n_img + lang + n_state)
    assert mask[:, :n_img].all() and not mask[:, n_img : 2 * n_img].any()


def test_training_prefix_pass_gives_the_inference_hidden_states(tiny, source):
    batch = tiny_batch(tiny, with_actions=True)
    with attach_echo(tiny.policy, source) as adapter:
        chunk(tiny.policy, batch)
        h_infer, m_infer = adapter.last_hidden, adapter.last_mask
        tiny.policy.train()
        tiny.policy.forward(dict(batch))
        h_train, m_train = adapter.last_hidden, adapter.last_mask
    assert torch.equal(m_infer, m_train)
    torch.testing.assert_close(h_train[m_train], h_infer[m_infer], rtol=1e-4, atol=1e-4)
    assert not h_train.requires_grad  # h is a detached query


def test_adapter_selection_and_misuse(tmp_path):
    pi0 = build_tiny_policy("pi0", tmp_path / "pi0")
    smol = build_tiny_policy("smolvla", tmp_path / "smol")
    assert type(adapter_for(pi0.policy)) is PI0Adapter
    assert type(adapter_for(smol.policy)) is SmolVLAAdapter
    source = ProjSource(*widths(pi0.policy))
    with pytest.raises(TypeError, match="pi0"):
        SmolVLAAdapter().attach(pi0.policy, source)
    with pytest.raises(TypeError, match="ResidualSource"):
        PI0Adapter().attach(pi0.policy, object())
    adapter = attach_echo(pi0.policy, source)
    with pytest.raises(RuntimeError, match="already"):
        PI0Adapter().attach(pi0.policy, source)
    adapter.detach()
    with pytest.raises(ValueError, match="no ECHO adapter"):
        adapter_for(torch.nn.Linear(2, 2))
