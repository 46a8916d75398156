"""The simulator oracle: sub-goals are the simulator's own signals (LIBERO BDDL goal predicates, Meta-World
``near_object`` / ``grasp_success`` / ``success`` info flags), read from ``obs["subgoals"]``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from echo_vla.envs.episodes import Episode

from .base import Frame

METAWORLD_CHAIN = ("near_object", "grasp_success", "success")


class OracleJudge:
    """Privileged judge. ``plan`` returns the environment's sub-goal names; ``transition`` reads the
    latest frame's signals; ``verify`` is the simulator's success plus event consistency: Meta-World's
    flags must have fired in chain order (near -> grasp -> success), and LIBERO's goal predicates must all
    hold at the last step."""

    name = "oracle"
    ordered = False  # simulator predicates can be satisfied in any order

    def __init__(self, subgoals: Sequence[str] | None = None, *, ordered_chain: Sequence[str] | None = None) -> None:
        self.subgoals = list(subgoals or [])
        self.ordered_chain = list(ordered_chain or [])

    @classmethod
    def for_env(cls, env: Any) -> OracleJudge:
        names = list(env.subgoal_names())
        chain = [n for n in METAWORLD_CHAIN if n in names] if env.name.startswith("metaworld:") else []
        return cls(names, ordered_chain=chain)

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
        if self.ordered_chain and "success" in self.ordered_chain and "success" not in steps:
            return False
        if not self.ordered_chain:  # predicates: every goal predicate must hold at the end
            for name in self.subgoals:
                sig = episode.signals.get(name)
                if sig is None or not bool(sig[-1]):
                    return False
        return True
