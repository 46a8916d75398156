"""Simulator environments (Meta-World, LIBERO) behind one interface, scripted experts, episode storage.

Importing this package needs only numpy: the simulators are imported when an environment is built.

>>> env = make_env("metaworld:pick-place-v3")          # doctest: +SKIP
>>> env = make_env("libero:libero_10:0", render=True)  # doctest: +SKIP
>>> expert = expert_for(env)                           # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

from .base import Env, Obs, Policy, PolicyOutput, quat_to_axis_angle, resize_with_pad, rotate_180
from .episodes import Episode, EpisodeWriter, SubgoalEvent, list_episodes, load_episode, read_episodes

__all__ = [
    "Env", "Obs", "Policy", "PolicyOutput", "Episode", "EpisodeWriter", "SubgoalEvent", "read_episodes",
    "load_episode", "list_episodes", "make_env", "expert_for", "parse_env_spec", "list_suites",
    "list_suite_tasks", "expand_env_specs", "rotate_180", "resize_with_pad", "quat_to_axis_angle",
]


def parse_env_spec(spec: str) -> tuple[str, str, int | None]:
    """``"metaworld:pick-place-v3"`` -> ``("metaworld", "pick-place-v3", None)``;
    ``"libero:libero_10:3"`` -> ``("libero", "libero_10", 3)``."""
    parts = spec.split(":")
    if parts[0] == "metaworld" and len(parts) == 2 and parts[1]:
        return "metaworld", parts[1], None
    if parts[0] == "libero" and len(parts) == 3 and parts[2].isdigit():
        return "libero", parts[1], int(parts[2])
    raise ValueError(
        f"bad environment spec {spec!r}: expected 'metaworld:<task>' (e.g. metaworld:pick-place-v3) "
        "or 'libero:<suite>:<task id>' (e.g. libero:libero_10:0)"
    )


def make_env(spec: str, *, render: bool = False, **kwargs: Any) -> Env:
    """Build an environment from its spec string. ``render=True`` adds camera images to observations."""
    kind, name, task_id = parse_env_spec(spec)
    if kind == "metaworld":
        from .metaworld import MetaWorldEnv

        return MetaWorldEnv(name, render=render, **kwargs)
    from .libero import LiberoEnv

    assert task_id is not None
    return LiberoEnv(name, task_id, render=render, **kwargs)


def expert_for(env: Env) -> Policy:
    """The scripted expert of an environment: Meta-World's own policy, or the privileged LIBERO
    pick-and-place controller. Call its ``reset(instruction)`` after each ``env.reset``."""
    if env.name.startswith("metaworld:"):
        from .metaworld import MetaWorldExpert

        return MetaWorldExpert(env.task)
    if env.name.startswith("libero:"):
        from .libero_expert import LiberoPickPlaceExpert

        return LiberoPickPlaceExpert(env)
    raise ValueError(f"no scripted expert for {env.name!r}")


def list_suites() -> dict[str, list[str]]:
    """Suite name -> environment specs. Meta-World lists need nothing installed; LIBERO suites list
    ``libero:<suite>:<i>`` for their 10 tasks (LIBERO-90: 90; instructions via ``list_suite_tasks``)."""
    from .libero import SUITES as LIBERO_SUITES
    from .metaworld import SUITES as MW_SUITES

    out = {f"metaworld_{k}": [f"metaworld:{t}" for t in v] for k, v in MW_SUITES.items()}
    for suite in LIBERO_SUITES:
        out[suite] = [f"libero:{suite}:{i}" for i in range(10)]
    out["libero_90"] = [f"libero:libero_90:{i}" for i in range(90)]  # the cross-suite protocol's source tasks
    return out


def list_suite_tasks(suite: str) -> list[str]:
    """Instructions of a suite's tasks in order (LIBERO: needs libero installed)."""
    from .metaworld import SUITES as MW_SUITES
    from .metaworld import instruction_for

    key = suite.removeprefix("metaworld_")
    if key in MW_SUITES:
        return [instruction_for(t) for t in MW_SUITES[key]]
    from .libero import list_tasks

    return list_tasks(suite)


def expand_env_specs(spec: str) -> list[str]:
    """A comma-separated list of specs and/or suite names (``mt10``, ``libero_10``, ...) -> specs."""
    suites = list_suites()
    out: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        key = part if part in suites else f"metaworld_{part}"
        if key in suites:
            out.extend(suites[key])
        else:
            parse_env_spec(part)
            out.append(part)
    if not out:
        raise ValueError(f"no environments in {spec!r}")
    return list(dict.fromkeys(out))  # suites overlap (MT10 and ML10 share tasks): each task once
