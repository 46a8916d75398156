"""Roll a policy out in an environment, record an ``Episode`` with sub-goal events, and collect many.

Sits above ``envs`` and ``subgoals`` (it drives the one and judges with the other); like both, it needs only
numpy at import time."""

from __future__ import annotations

import importlib
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from echo_vla.envs import Env, Episode, EpisodeWriter, Obs, Policy, PolicyOutput, parse_env_spec
from echo_vla.subgoals import (
    GripperEventJudge,
    OracleJudge,
    SubgoalTracker,
    VLMConfig,
    VLMJudge,
    gate_episode,
)

PolicyFactory = Callable[[Env], Policy]


def _split_output(out: Any) -> tuple[np.ndarray, np.ndarray | None]:
    if isinstance(out, PolicyOutput):
        return np.asarray(out.action, dtype=np.float32), (None if out.hidden is None else np.asarray(out.hidden, np.float32))
    return np.asarray(out, dtype=np.float32), None


def make_judge(kind: str, env: Env, **kwargs: Any) -> Any:
    """``"oracle"`` | ``"gripper"`` | ``"vlm"`` (kwargs go to ``VLMConfig``)."""
    if kind == "oracle":
        return OracleJudge.for_env(env)
    if kind == "gripper":
        return GripperEventJudge.for_env(env)
    if kind == "vlm":
        return VLMJudge(VLMConfig(**kwargs))
    raise ValueError(f"unknown judge {kind!r}: oracle, gripper or vlm")


def rollout(env: Env, policy: Policy, *, seed: int, init_state: int | None = None, judge: Any = None,
            record_images: bool = False, judge_every: int = 1, verify: bool = True, policy_name: str = "expert",
            max_steps: int | None = None, privileged: bool = True) -> Episode:
    """Run one episode. ``judge`` (default: the simulator oracle) plans the sub-goals, marks their
    transitions online and runs the global consistency check (``episode.verified``). With
    ``privileged=False`` the policy does not see the simulator's ``subgoals``/``success`` signals."""
    judge = judge if judge is not None else OracleJudge.for_env(env)
    obs = env.reset(seed=seed, init_state=init_state)
    instruction = env.instruction
    instr_hidden = None
    if hasattr(policy, "reset"):
        h = policy.reset(instruction)
        instr_hidden = None if h is None else np.asarray(h, dtype=np.float32)
    plan = judge.plan(instruction, obs.get("image"))
    tracker = SubgoalTracker(judge, plan, ordered=getattr(judge, "ordered", True), every=judge_every)
    tracker.arm(obs)
    names = env.subgoal_names()
    states, actions, rewards, hiddens = [], [], [], []
    images: dict[str, list[np.ndarray]] = {}
    signals: dict[str, list[bool]] = {n: [] for n in names}
    limit = int(max_steps or env.max_steps)
    t0 = time.perf_counter()
    step = -1
    for step in range(limit):
        action, hidden = _split_output(policy(obs if privileged else obs_for_policy(obs)))
        states.append(obs["state"])
        actions.append(action)
        if hidden is not None:
            hiddens.append(hidden)
        if record_images:
            for key in ("image", "wrist_image"):
                if key in obs:
                    images.setdefault(key, []).append(obs[key])
        obs, reward, done, _ = env.step(action)
        rewards.append(reward)
        for n in names:
            signals[n].append(bool(obs["subgoals"].get(n, False)))
        tracker.update(step, obs)
        if done:
            break
    if step >= 0:
        tracker.finish(step)
    elapsed = time.perf_counter() - t0
    if hiddens and len(hiddens) != len(states):
        raise ValueError("the policy returned a hidden state on some steps but not on others")
    ep = Episode(
        instruction=instruction, task=env.name, suite=env.suite,
        state=np.stack(states) if states else np.zeros((0, 1), np.float32),
        action=np.stack(actions) if actions else np.zeros((0, env.action_dim), np.float32),
        success=bool(obs["success"]), seed=seed, init_state=getattr(env, "init_state", init_state),
        reward=np.asarray(rewards, np.float32), images={k: np.stack(v) for k, v in images.items()},
        hidden=np.stack(hiddens) if hiddens else None, instruction_hidden=instr_hidden,
        signals={k: np.asarray(v, bool) for k, v in signals.items()}, events=list(tracker.events), plan=plan,
        policy=policy_name, meta={"judge": getattr(judge, "name", ""), "steps_per_s": len(states) / max(elapsed, 1e-9),
                                  "wall_s": elapsed},
    )
    if verify:
        gate_episode(judge, ep)
    return ep


def load_policy_factory(spec: str) -> PolicyFactory:
    """``"package.module:callable"``: a callable ``f(env) -> Policy`` (the plug-in point for learned policies)."""
    mod, _, attr = spec.partition(":")
    if not mod or not attr:
        raise ValueError(f"--policy must be 'module:callable', got {spec!r}")
    factory = getattr(importlib.import_module(mod), attr, None)
    if not callable(factory):
        raise ValueError(f"{spec!r} is not a callable")
    return factory


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")


class EnvSpecError(ValueError):
    """An environment spec that names no environment (unknown task or suite); nothing was written."""


def _check_spec(spec: str) -> None:
    """Cheap checks of a spec's task or suite name (no simulator is built); make_env does the rest."""
    try:
        kind, name, _ = parse_env_spec(spec)
    except ValueError:
        return  # not a simulator spec this checks (the CLI parsed its specs already); make_env decides
    if kind == "libero":
        from echo_vla.envs.libero import SUITES

        if name not in SUITES:
            raise EnvSpecError(f"--env {spec}: unknown LIBERO suite {name!r}; one of {', '.join(SUITES)}")
        return
    try:
        import metaworld
    except ImportError:
        return  # make_env says what to install
    if name not in metaworld.MT1.ENV_NAMES:
        from echo_vla.envs.metaworld import MT10

        raise EnvSpecError(f"--env {spec}: unknown Meta-World task {name!r}; e.g. {', '.join(MT10[:4])}, ...")


def collect(specs: Sequence[str], episodes: int, out: str | Path, *, seed: int = 0,
            policy_factory: PolicyFactory | None = None, judge: str = "oracle", render: bool = False,
            progress: bool = True, max_steps: int | None = None, judge_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Roll out ``episodes`` per environment spec into an episode directory; returns (and writes to
    ``<out>/summary.json``) success rate, verified count and steps/s per task."""
    import json

    from tqdm import tqdm

    from echo_vla.envs import expert_for, make_env  # looked up per call: a test substitutes its own make_env

    for spec in specs:  # refuse an unknown task before anything is written or shown
        _check_spec(spec)
    writer: EpisodeWriter | None = None  # created with the first episode: a bad spec leaves no directory behind
    summary: dict[str, Any] = {"seed": seed, "episodes_per_task": episodes, "judge": judge, "tasks": {}}
    bar = tqdm(total=len(specs) * episodes, desc="collect", unit="ep", disable=not progress)
    for spec in specs:
        try:
            env = make_env(spec, render=render)
        except ValueError as exc:
            raise EnvSpecError(f"--env {spec}: {exc}") from None
        try:
            policy = policy_factory(env) if policy_factory else expert_for(env)
            pname = getattr(policy, "name", type(policy).__name__) if policy_factory else "expert"
            j = make_judge(judge, env, **(judge_kwargs or {}))
            succ = verified = steps = 0
            wall = 0.0
            for i in range(episodes):
                ep_seed = seed + i
                ep = rollout(env, policy, seed=ep_seed, judge=j, record_images=render, policy_name=pname,
                             max_steps=max_steps, privileged=policy_factory is None)
                ep.episode_id = f"{_slug(spec)}-seed{ep_seed}"
                n = 1
                if writer is None:
                    writer = EpisodeWriter(out)
                while writer.has(ep.episode_id):
                    n += 1  # appending to an existing directory with the same seeds
                    ep.episode_id = f"{_slug(spec)}-seed{ep_seed}-{n}"
                writer.write(ep)
                succ += ep.success
                verified += bool(ep.verified)
                steps += ep.num_steps
                wall += ep.meta["wall_s"]
                bar.update(1)
                bar.set_postfix(task=spec.split(':', 1)[-1][-24:], success=f"{succ}/{i + 1}")
            summary["tasks"][spec] = {"instruction": env.instruction, "episodes": episodes, "success": succ,
                                      "success_rate": succ / max(episodes, 1), "verified": verified,
                                      "steps": steps, "steps_per_s": steps / max(wall, 1e-9)}
        finally:
            env.close()
    bar.close()
    rates = [t["success_rate"] for t in summary["tasks"].values()]
    summary["mean_success_rate"] = float(np.mean(rates)) if rates else 0.0
    Path(out).mkdir(parents=True, exist_ok=True)
    tmp = Path(out) / ".summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(Path(out) / "summary.json")
    return summary


def obs_for_policy(obs: Obs) -> Obs:
    """The observation without privileged simulator signals (what a learned policy may see)."""
    return {k: v for k, v in obs.items() if k not in ("subgoals", "success", "privileged_state")}
