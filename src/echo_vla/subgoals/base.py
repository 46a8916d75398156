"""The sub-goal judge protocol and the online tracker that turns judge calls into sub-goal events.

ECHO segments rollouts at sub-goal transitions and commits an episode to long-term memory only after a
global consistency check (Sec. 3.4, App. D.1). A judge answers three questions:

- ``plan(instruction, image)``: the ordered sub-goals of a task,
- ``transition(frames, subgoal)``: has ``subgoal`` been reached in the latest of ``frames`` (obs dicts)?
- ``verify(episode)``: does the whole episode pass the consistency check?

Judges never raise into the control loop: any failure means "not reached" / "not verified".
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

from echo_vla.envs.episodes import Episode, SubgoalEvent

Frame = dict[str, Any]


@runtime_checkable
class SubgoalJudge(Protocol):
    name: str

    def plan(self, instruction: str, image: Any = None) -> list[str]: ...

    def transition(self, frames: Sequence[Frame], subgoal: str) -> bool: ...

    def verify(self, episode: Episode) -> bool: ...


class SubgoalTracker:
    """Calls ``judge.transition`` during a rollout and records each sub-goal's first transition.

    A sub-goal fires once, at the first checked step where the judge says it holds. Without
    ``ordered`` it must first have been seen not to hold (predicates already true at the start fire
    only if they become false and true again). ``ordered=True`` checks only the next sub-goal of the plan (a VLM's ordered
    plan); otherwise all pending ones (simulator predicates, satisfiable in any order). ``every``
    checks every n-th step (a VLM call per step is too slow); the last step is always checked through
    ``finish``.
    """

    def __init__(self, judge: SubgoalJudge, plan: Sequence[str], *, ordered: bool = False, every: int = 1,
                 window: int = 4) -> None:
        if every < 1 or window < 1:
            raise ValueError("every and window must be >= 1")
        self.judge = judge
        self.plan = list(plan)
        self.ordered = ordered
        self.every = every
        self.frames: deque[Frame] = deque(maxlen=window)
        self.events: list[SubgoalEvent] = []
        self._done = [False] * len(self.plan)
        # An ordered plan's sub-goals are still ahead by construction; unordered simulator predicates
        # must first be seen false (some, like a closed drawer, hold at the start).
        self._armed = [ordered] * len(self.plan)
        self._last_checked = -1

    @property
    def pending(self) -> list[str]:
        return [s for s, d in zip(self.plan, self._done, strict=True) if not d]

    def _check(self, step: int) -> list[SubgoalEvent]:
        new: list[SubgoalEvent] = []
        self._last_checked = step
        for i, sg in enumerate(self.plan):
            if self._done[i]:
                continue
            try:
                holds = bool(self.judge.transition(list(self.frames), sg))
            except Exception:  # noqa: BLE001 - a judge failure is "not reached", never a crash
                holds = False
            if holds and self._armed[i]:
                self._done[i] = True
                ev = SubgoalEvent(step=step, name=sg, source=getattr(self.judge, "name", ""))
                self.events.append(ev)
                new.append(ev)
            elif not holds:
                self._armed[i] = True
            if self.ordered:
                break
        return new

    def update(self, step: int, frame: Frame) -> list[SubgoalEvent]:
        """``frame`` is the observation after action ``step``; returns the events it completed."""
        self.frames.append(frame)
        if step % self.every != 0:
            return []
        return self._check(step)

    def finish(self, step: int) -> list[SubgoalEvent]:
        """Check the final frame if the stride skipped it."""
        if step == self._last_checked or not self.frames:
            return []
        return self._check(step)

    def arm(self, frame: Frame) -> None:
        """Show the judge the initial observation (before any action) so sub-goals false at the start arm."""
        self.frames.append(frame)
        for i, sg in enumerate(self.plan):
            try:
                holds = bool(self.judge.transition(list(self.frames), sg))
            except Exception:  # noqa: BLE001
                holds = False
            if not holds:
                self._armed[i] = True
            if self.ordered:
                break


def gate_episode(judge: SubgoalJudge, episode: Episode) -> bool:
    """Run the global consistency check and store its verdict in ``episode.verified``; a judge that
    raises counts as "not verified". Memory building reads only verified episodes."""
    try:
        ok = bool(judge.verify(episode))
    except Exception:  # noqa: BLE001 - the check must never take down a rollout loop
        ok = False
    episode.verified = ok
    return ok
