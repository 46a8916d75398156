"""The simulator oracle: sub-goals are the simulator's own signals (LIBERO BDDL goal predicates, Meta-World
``near_object`` / ``grasp_success`` / ``success`` info flags), read from ``obs["subgoals"]``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from echo_vla.envs.episodes import Episode

from .base import Frame

METAWORLD_CHAIN = ("near_object", "grasp_success", "success")
# Tasks whose ``grasp_success`` flag means "holding the object" (measured: it fires after ``near_object``
# in every expert success). Elsewhere the flag has task-specific meanings (lever-pull fires it before
# ``near_object``), so only near_object -> success is checked there.
METAWORLD_GRASP_TASKS = frozenset({
    "pick-place-v3", "pick-place-wall-v3", "shelf-place-v3", "basketball-v3", "bin-picking-v3",
    "pick-out-of-hole-v3", "sweep-v3", "sweep-into-v3",
})


class OracleJudge:
    """Privileged judge. ``plan`` returns the environment's sub-goal names; ``transition`` reads the
    latest frame's signals; ``verify`` is the simulator's success plus event consistency: Meta-World's
    flags must have fired in chain order (near -> grasp -> success for grasping tasks, near -> success
    otherwise; every flag of ``required`` must have fired), and LIBERO's goal predicates must all hold at
    the last step."""

    name = "oracle"
    ordered = False  # simulator predicates can be satisfied in any order

    def __init__(self, subgoals: Sequence[str] | None = None, *, ordered_chain: Sequence[str] | None = None,
                 required: Sequence[str] | None = None) -> None:
        self.subgoals = list(subgoals or [])
        self.ordered_chain = list(ordered_chain or [])
        self.required = list(required if required is not None else (["success"] if "success" in self.ordered_chain else []))

    @classmethod
    def for_env(cls, env: Any) -> OracleJudge:
        names = list(env.subgoal_names())
        if not env.name.startswith("metaworld:"):
            return cls(names)
        if env.task in METAWORLD_GRASP_TASKS:
            return cls(names, ordered_chain=list(METAWORLD_CHAIN), required=list(METAWORLD_CHAIN))
        return cls(names, ordered_chain=["near_object", "success"], required=["success"])

    def plan(self, instruction: str, image: Any = None) -> list[str]:
        return list(self.subgoals)

    def transition(self, frames: Sequence[Frame], subgoal: str) -> bool:
        if not frames:
            return False
        signals = frames[-1].get("subgoals") or {}
        return bool(signals.get(subgoal, False))

    def verify(self, episode: Episode) -> bool:
        if not episode.success or episode.num_steps == 0:
            return False
        steps = {e.name: e.step for e in episode.events}
        fired = [steps[n] for n in self.ordered_chain if n in steps]
        if any(b < a for a, b in zip(fired, fired[1:], strict=False)):
            return False
        if any(n not in steps for n in self.required):
            return False
        if not self.ordered_chain:  # predicates: every goal predicate must hold at the end
            for name in self.subgoals:
                sig = episode.signals.get(name)
                if sig is None or not bool(sig[-1]):
                    return False
        return True
