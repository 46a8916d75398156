"""The small contract between the websocket server and whatever policy it serves.

A :class:`PolicyService` is loaded once per server process (the weights, the memory bank). Each websocket
connection gets its own :class:`ServedPolicy` session from :meth:`PolicyService.open_session`, which holds
that robot's episode state (short-term buffer, pending memories). The server calls a session from one
worker thread at a time, in message order; different sessions may run concurrently, so a service that shares
mutable state between sessions (an attached backbone hook, a bank) must lock it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from echo_vla.serve.spec import ObservationSpec

__all__ = ["ServedPolicy", "SuspendableSession", "SwapsEpisodes", "PolicyService", "EpisodeSummary"]

EpisodeSummary = dict[str, Any]


@runtime_checkable
class ServedPolicy(Protocol):
    """One connection's view of the policy."""

    def start_episode(self, episode_key: str, prompt: str) -> None:
        """Begin an episode: clear per-episode state, condition on ``prompt``."""
        ...

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        """Actions ``[horizon, action_dim]`` float32 for one validated observation of the current episode.

        Must leave the episode state as it was when it raises, so a failed request writes no memory.
        """
        ...

    def end_episode(self, success: bool) -> EpisodeSummary:
        """Close the current episode: commit its pending memories if ``success``, else discard them.

        Returns a JSON-able summary, e.g. ``{"committed": 3, "discarded": 0}``.
        """
        ...


class SuspendableSession(Protocol):
    """Optional: lets a new episode replace the running one only once its first request has succeeded.

    ``suspend_episode()`` detaches the running episode's state without ending it (its pending memories stay
    pending) and returns it; ``resume_episode(state)`` puts it back (the new episode's first request failed);
    ``end_suspended(state, success)`` ends it for good once the new one is running. A session without these
    methods has its running episode ended before the new one starts.
    """

    def suspend_episode(self) -> Any: ...

    def resume_episode(self, state: Any) -> None: ...

    def end_suspended(self, state: Any, success: bool) -> EpisodeSummary: ...


class SwapsEpisodes:
    """``end_suspended`` for a session whose ``suspend_episode`` / ``resume_episode`` swap its whole episode
    state (a mixin: the session supplies those two and ``end_episode``)."""

    def end_suspended(self, state: Any, success: bool) -> EpisodeSummary:
        """Swap the suspended episode back in, end it, and swap the running one back."""
        current = self.suspend_episode()
        self.resume_episode(state)
        try:
            return self.end_episode(success)
        finally:
            self.resume_episode(current)


@runtime_checkable
class PolicyService(Protocol):
    """Loaded once per server; hands out sessions."""

    def metadata(self) -> dict[str, Any]:
        """Sent to every client right after it connects (msgpack-able values only)."""
        ...

    def observation_spec(self) -> ObservationSpec:
        """Keys, dtypes and shapes an observation must carry."""
        ...

    def open_session(self) -> ServedPolicy:
        ...

    def close(self) -> None:
        """Flush durable state (the memory bank); called once at shutdown."""
        ...
