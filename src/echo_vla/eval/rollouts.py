"""Batched closed-loop rollouts: B copies of one task stepped in lockstep, one batched policy call per chunk.

A tiny policy on a CPU is dominated by per-call overhead, so evaluating B episodes of a task together costs
about as much as one. Each row is an independent episode (its own environment, seed and noise); a row that
has finished is frozen (its environment is no longer stepped) while the others go on. ECHO's short-term
buffer and retrieval work on the batch row by row, exactly as they would for B separate robots.

A policy whose ``observes`` attribute is true (``echo_vla.eval.lerobot.LeRobotBatchPolicy``: a VLA that needs
the cameras) receives the list of observation dicts instead of the stacked states. Policies without a
batched interface (a remote server) go through ``echo_vla.rollout.rollout`` one episode at a time
instead (``echo-vla eval --policy ws://...``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from echo_vla.envs import Env, Episode, make_env
from echo_vla.rollout import make_judge


class BatchPolicy(Protocol):
    """A policy that acts for a batch of observations of one task."""

    chunk_size: int

    def reset(self, instruction: str, batch: int) -> None: ...

    def act(self, states: np.ndarray) -> np.ndarray:  # [B, S] -> [B, H, A]
        ...

    def hidden(self, states: np.ndarray) -> np.ndarray:  # [B, S] -> [B, D] (h_last, what ECHO encodes)
        ...

    def instruction_hidden(self) -> np.ndarray:  # [D], the parent node of the episode
        ...


class TinyPi0BatchPolicy:
    """:class:`~echo_vla.policies.tiny_pi0.TinyPi0` for :func:`run_batch`, optionally with ECHO attached.

    ``echo`` is an :class:`~echo_vla.fusion.EchoMemory` (any variant) or None; it is attached through
    :class:`~echo_vla.policies.tiny_pi0.TinyPi0Adapter` for the policy's lifetime (``close`` detaches).
    """

    def __init__(self, policy: Any, echo: Any | None = None, seed: int = 0, record_traces: bool = False) -> None:
        from echo_vla.policies.tiny_pi0 import TinyPi0Adapter

        self.policy = policy.eval()
        self.record_traces = record_traces
        self.traces: list[dict[str, Any]] = []  # per active row and lookup: step, row, ids, scores, retrieval
        self.echo = echo
        self.chunk_size = int(policy.config.chunk_size)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.adapter = TinyPi0Adapter().attach(policy, echo) if echo is not None else None
        self.tokens = self.mask = None
        self.row_generators: list[torch.Generator] | None = None
        self.instruction = ""
        self.lookups = 0

    def reset(self, instruction: str, batch: int, source: str = "", row_seeds: Sequence[int] | None = None) -> None:
        """Start ``batch`` episodes of one task. ``row_seeds`` gives each row its own noise stream, so a row's
        actions do not depend on which other rows share its batch."""
        self.instruction = instruction
        tokens, mask = self.policy.encode_instructions([instruction])
        self.tokens, self.mask = tokens.expand(batch, -1, -1), mask.expand(batch, -1)
        self.row_generators = None
        if row_seeds is not None:
            if len(row_seeds) != batch:
                raise ValueError(f"{len(row_seeds)} row seeds for a batch of {batch}")
            self.row_generators = [torch.Generator().manual_seed(int(s)) for s in row_seeds]
        if self.echo is not None:
            self.echo.reset(instruction, source=source)

    @torch.no_grad()
    def act(self, states: np.ndarray) -> np.ndarray:
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        shape = (self.chunk_size, self.policy.config.action_dim)
        if self.row_generators is not None:
            noise = torch.stack([torch.randn(shape, generator=g) for g in self.row_generators])
        else:
            noise = torch.randn(s.shape[0], *shape, generator=self.generator)
        self.lookups += 1
        return self.policy.sample_actions(s, self.tokens, self.mask, noise=noise).numpy()

    def on_chunk(self, step: int, active: np.ndarray) -> None:
        """Called by :func:`run_batch` after each lookup: keep the retrieval trace of the rows still running."""
        if not self.record_traces or self.echo is None or self.echo.last_trace is None:
            return
        self.traces += row_traces(self.echo.last_trace, step, active)

    @torch.no_grad()
    def hidden(self, states: np.ndarray) -> np.ndarray:
        from echo_vla.policies.base import BackboneAdapter
        from echo_vla.policies.tiny_pi0 import TinyPi0

        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        # the class method, not the adapter's hook: recording a state is not a memory lookup
        h, m = TinyPi0.embed_prefix(self.policy, s, self.tokens[: s.shape[0]], self.mask[: s.shape[0]])
        return BackboneAdapter.pick_last(h, m).numpy()

    @torch.no_grad()
    def instruction_hidden(self) -> np.ndarray:
        """Mean prefix state over the language tokens at episode start (docs/architecture.md)."""
        from echo_vla.policies.base import BackboneAdapter
        from echo_vla.policies.tiny_pi0 import TinyPi0

        tokens, mask = self.tokens[:1], self.mask[:1]
        state = self.policy.state_mean.reshape(1, -1).float()
        h, hm = TinyPi0.embed_prefix(self.policy, state, tokens, mask)
        return BackboneAdapter.language_pool(h, hm, mask, int(self.policy.config.state_last))[0].numpy()

    def close(self) -> None:
        if self.adapter is not None:
            self.adapter.detach()
            self.adapter = None


def row_traces(trace: dict[str, Any], step: int, active: np.ndarray) -> list[dict[str, Any]]:
    """One lookup's trace split into one record per row still running (a batch-of-one trace holds scalars, a
    batched one lists with a value per row); nothing for a lookup that retrieved nothing."""
    if "ids" not in trace:
        return []
    rows = len(active)
    out = []
    for b in np.nonzero(active)[0].tolist():
        def get(key: str, b: int = b) -> Any:
            value = trace.get(key)
            return value if rows == 1 else (value or [None] * rows)[b]

        out.append({"step": int(step), "row": int(b), "ids": get("ids"), "scores": get("scores"),
                    "retrieval": get("retrieval"), "s_t": get("s_t"), "alpha_t": get("alpha_t"), "beta": get("beta")})
    return out


@dataclass
class BatchRolloutResult:
    episodes: list[Episode]  # one per row, in seed order
    wall_s: float
    lookups: int


def run_batch(
    spec: str,
    seeds: Sequence[int],
    policy: BatchPolicy,
    *,
    replan_every: int | None = None,
    max_steps: int | None = None,
    record: bool = False,
    judge: str = "oracle",
    policy_name: str = "policy",
    envs: Sequence[Env] | None = None,
    row_seeds: Sequence[int] | None = None,
    init_states: Sequence[int | None] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> BatchRolloutResult:
    """Roll ``policy`` out on ``len(seeds)`` episodes of task ``spec`` in lockstep.

    ``record=True`` stores every step's hidden state, the instruction hidden state and the judge's sub-goal
    events and verdict (what memory building needs); otherwise only states, actions and success are kept.
    ``envs`` reuses already-built environments (one per seed); ``row_seeds`` seeds each row's policy noise;
    ``init_states`` picks each row's initial state explicitly (LIBERO init-state index, Meta-World goal
    variant; default: the environment's own ``seed``-derived choice); ``env_kwargs`` go to ``make_env`` when
    the environments are built here (e.g. ``{"object_state": True}`` for LIBERO).
    """
    from echo_vla.subgoals import SubgoalTracker, gate_episode

    B = len(seeds)
    if B == 0:
        raise ValueError("run_batch needs at least one seed")
    own_envs = envs is None
    if init_states is not None and len(init_states) != B:
        raise ValueError(f"{len(init_states)} init states for {B} seeds")
    envs = list(envs) if envs is not None else [make_env(spec, **(env_kwargs or {})) for _ in range(B)]
    if len(envs) != B:
        raise ValueError(f"{len(envs)} environments for {B} seeds")
    H = int(policy.chunk_size)
    every = int(replan_every or H)
    if not 1 <= every <= H:
        raise ValueError(f"replan_every must be in [1, {H}], got {every}")
    t0 = time.perf_counter()
    try:
        inits = list(init_states) if init_states is not None else [None] * B
        # environments on workers (echo_vla.eval.distributed) reset and step concurrently: every request
        # goes out before the first reply is awaited
        waits = [_reset_async(env, int(s), None if i is None else int(i)) for env, s, i in zip(envs, seeds, inits,
                                                                                             strict=True)]
        obs = [w() for w in waits]
        instruction = envs[0].instruction
        extra: dict[str, Any] = {}
        params = _reset_params(policy)
        if "source" in params:
            extra["source"] = spec
        if row_seeds is not None:
            if "row_seeds" not in params:
                raise ValueError(f"{type(policy).__name__}.reset takes no row_seeds")
            extra["row_seeds"] = list(row_seeds)
        policy.reset(instruction, B, **extra)
        limit = int(max_steps or envs[0].max_steps)
        judges = trackers = None
        if record:
            judges = [make_judge(judge, env) for env in envs]
            trackers = []
            for j, o in zip(judges, obs, strict=True):
                tr = SubgoalTracker(j, j.plan(instruction, o.get("image")), ordered=getattr(j, "ordered", True))
                tr.arm(o)
                trackers.append(tr)
        states = [[] for _ in range(B)]
        actions = [[] for _ in range(B)]
        # per-step sub-goal signals, as echo_vla.rollout records them: LIBERO's oracle check reads their last frame
        signals = [{n: [] for n in env.subgoal_names()} for env in envs] if record else None
        hiddens = [[] for _ in range(B)]
        done = np.zeros(B, dtype=bool)
        success = np.zeros(B, dtype=bool)
        chunk = None
        cursor = every
        lookups = 0
        observes = bool(getattr(policy, "observes", False))
        for step in range(limit):
            if done.all():
                break
            current = np.stack([o["state"] for o in obs]).astype(np.float32)
            inputs = list(obs) if observes else current
            if cursor >= every:
                chunk = policy.act(inputs)
                cursor = 0
                lookups += 1
                hook = getattr(policy, "on_chunk", None)
                if hook is not None:
                    hook(step, ~done)
            if record:
                hid = policy.hidden(inputs)
            active = [b for b in range(B) if not done[b]]
            acts = {b: chunk[b, cursor].astype(np.float32) for b in active}
            replies = [_step_async(envs[b], acts[b]) for b in active]
            for b, reply in zip(active, replies, strict=True):
                a = acts[b]
                states[b].append(current[b])
                actions[b].append(a)
                if record:
                    hiddens[b].append(hid[b])
                o, _, d, _ = reply()
                obs[b] = o
                if record:
                    trackers[b].update(len(states[b]) - 1, o)
                    for n, sig in signals[b].items():
                        sig.append(bool(o["subgoals"].get(n, False)))
                if d or o["success"]:
                    done[b] = True
                    success[b] = bool(o["success"])
            cursor += 1
        wall = time.perf_counter() - t0
        instr_hidden = policy.instruction_hidden() if record else None
        episodes = []
        for b in range(B):
            ep = Episode(
                instruction=instruction, task=spec, suite=envs[b].suite,
                state=np.stack(states[b]) if states[b] else np.zeros((0, current.shape[1]), np.float32),
                action=np.stack(actions[b]) if actions[b] else np.zeros((0, envs[b].action_dim), np.float32),
                success=bool(success[b]), seed=int(seeds[b]), init_state=getattr(envs[b], "init_state", None),
                hidden=np.stack(hiddens[b]) if record and hiddens[b] else None,
                instruction_hidden=instr_hidden, policy=policy_name,
                meta={"replan_every": every, "max_steps": limit},
            )
            if record:
                ep.signals = {k: np.asarray(v, bool) for k, v in signals[b].items()}
                if states[b]:
                    trackers[b].finish(len(states[b]) - 1)
                ep.events = list(trackers[b].events)
                ep.plan = list(trackers[b].plan)
                gate_episode(judges[b], ep)
            episodes.append(ep)
        return BatchRolloutResult(episodes, wall, lookups)
    finally:
        if own_envs:
            for env in envs:
                env.close()


def _reset_async(env: Any, seed: int, init_state: int | None) -> Any:
    if hasattr(env, "reset_async"):
        return env.reset_async(seed=seed, init_state=init_state)
    obs = env.reset(seed=seed, init_state=init_state)
    return lambda: obs


def _step_async(env: Any, action: np.ndarray) -> Any:
    if hasattr(env, "step_async"):
        return env.step_async(action)
    out = env.step(action)
    return lambda: out


def _reset_params(policy: Any) -> set[str]:
    import inspect

    try:
        return set(inspect.signature(policy.reset).parameters)
    except (TypeError, ValueError):
        return set()
