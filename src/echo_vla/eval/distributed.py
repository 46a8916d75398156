"""Simulators on worker processes, the policy batched in one place (the protocol runner's distribution).

:func:`~echo_vla.eval.rollouts.run_batch` steps ``B`` environments in lockstep and calls the policy once per
chunk on all of them. Here the environments live on ``workers`` workers (one simulator process each,
hosting its share of the rows) while the policy stays in the calling process, the one that holds the GPU,
and keeps batching observations across every environment. Each step sends every active row's action
before waiting for any reply, so the workers step their simulators in parallel.

Backends, one code path:

* ``ray``: each worker is a Ray actor (``ray.init()`` on the local machine, or ``address`` for a cluster).
* ``process``: local processes (``multiprocessing``, spawn) when Ray is not installed.
* ``local``: no workers, the environments in this process (the reference the others must equal).

Messages between the runner and its workers are the observations and actions of a rollout, serialised by
the transport (Ray's object store, or a ``multiprocessing`` pipe between this package's own processes);
nothing is written to disk.
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

BACKENDS = ("auto", "ray", "process", "local")


@dataclass
class DistributedConfig:
    """How :class:`EnvPool` places environments: ``workers`` simulator workers on ``backend``."""

    workers: int = 1
    backend: str = "auto"  # auto: ray when installed, else local processes; workers <= 1: local
    address: str | None = None  # Ray cluster address (None: a local Ray instance)

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.address is not None and self.backend not in ("auto", "ray"):
            raise ValueError(f"--ray-address needs the ray backend, not {self.backend!r}")

    def resolved(self) -> str:
        """The backend actually used."""
        if self.backend != "auto":
            return self.backend
        if self.workers <= 1 and self.address is None:
            return "local"
        return "ray" if importlib.util.find_spec("ray") is not None else "process"


class _EnvHost:
    """The worker side: the environments of the rows assigned to one worker."""

    def __init__(self, spec: str, count: int, env_kwargs: dict[str, Any]) -> None:
        from echo_vla.envs import make_env

        self.envs = [make_env(spec, **env_kwargs) for _ in range(count)]

    def info(self, i: int) -> dict[str, Any]:
        e = self.envs[i]
        return {"instruction": e.instruction, "max_steps": e.max_steps, "action_dim": e.action_dim,
                "name": e.name, "suite": e.suite, "task": e.task, "subgoal_names": list(e.subgoal_names())}

    def reset(self, i: int, seed: int | None, init_state: int | None) -> tuple[dict[str, Any], Any, str]:
        e = self.envs[i]
        obs = e.reset(seed=seed, init_state=init_state)
        return obs, getattr(e, "init_state", None), e.instruction

    def step(self, i: int, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        return self.envs[i].step(action)

    def close(self) -> None:
        for e in self.envs:
            e.close()
        self.envs = []


def _process_main(conn: Any, spec: str, count: int, env_kwargs: dict[str, Any]) -> None:
    """A local worker process: one ``_EnvHost`` answering ``(method, args)`` messages in order."""
    try:
        host = _EnvHost(spec, count, env_kwargs)
        conn.send(("ok", None))
    except Exception as exc:  # noqa: BLE001 - reported to the runner, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        method, args = conn.recv()
        if method == "stop":
            host.close()
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", getattr(host, method)(*args)))
        except Exception as exc:  # noqa: BLE001
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class _ProcessHost:
    """The runner's handle on one local worker process; calls are answered in the order they were sent."""

    def __init__(self, ctx: Any, spec: str, count: int, env_kwargs: dict[str, Any]) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_process_main, args=(child, spec, count, env_kwargs), daemon=True)
        self.proc.start()
        self._check(self.conn.recv())

    @staticmethod
    def _check(reply: tuple[str, Any]) -> Any:
        status, value = reply
        if status != "ok":
            raise RuntimeError(f"environment worker failed: {value}")
        return value

    def call_async(self, method: str, *args: Any) -> Callable[[], Any]:
        self.conn.send((method, args))
        return lambda: self._check(self.conn.recv())

    def close(self) -> None:
        try:
            self.call_async("stop")()
        finally:
            self.proc.join(timeout=30)


class _RayHost:
    """The runner's handle on one Ray actor hosting environments."""

    def __init__(self, actor_cls: Any, spec: str, count: int, env_kwargs: dict[str, Any]) -> None:
        import ray

        self.ray = ray
        self.actor = actor_cls.remote(spec, count, env_kwargs)

    def call_async(self, method: str, *args: Any) -> Callable[[], Any]:
        ref = getattr(self.actor, method).remote(*args)
        return lambda: self.ray.get(ref)

    def close(self) -> None:
        try:
            self.ray.get(self.actor.close.remote())
        finally:
            self.ray.kill(self.actor)


class RemoteEnv:
    """One environment on a worker, behind the ``Env`` interface plus ``reset_async`` / ``step_async``
    (what :func:`~echo_vla.eval.rollouts.run_batch` uses to step every row before waiting on any)."""

    def __init__(self, host: Any, index: int) -> None:
        self.host, self.index = host, index
        info = host.call_async("info", index)()
        self.instruction: str = info["instruction"]
        self.max_steps: int = info["max_steps"]
        self.action_dim: int = info["action_dim"]
        self.name: str = info["name"]
        self.suite: str = info["suite"]
        self.task: str = info["task"]
        self._subgoals: list[str] = info["subgoal_names"]
        self.init_state: Any = None

    def subgoal_names(self) -> list[str]:
        return list(self._subgoals)

    def reset_async(self, seed: int | None = None, init_state: int | None = None) -> Callable[[], dict[str, Any]]:
        wait = self.host.call_async("reset", self.index, seed, init_state)

        def result() -> dict[str, Any]:
            obs, self.init_state, self.instruction = wait()
            return obs

        return result

    def reset(self, seed: int | None = None, init_state: int | None = None) -> dict[str, Any]:
        return self.reset_async(seed, init_state)()

    def step_async(self, action: np.ndarray) -> Callable[[], tuple[dict[str, Any], float, bool, dict[str, Any]]]:
        return self.host.call_async("step", self.index, np.asarray(action, dtype=np.float32))

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        return self.step_async(action)()

    def close(self) -> None:
        """Closed with its pool (:meth:`EnvPool.close`)."""


class EnvPool:
    """``count`` environments of one task spread over the configured workers (row ``b`` on worker
    ``b % workers``); ``envs`` are :class:`RemoteEnv` (or plain environments for the local backend)."""

    def __init__(self, spec: str, count: int, config: DistributedConfig | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        from echo_vla.envs import make_env

        self.config = config or DistributedConfig()
        self.backend = self.config.resolved()
        kwargs = dict(env_kwargs or {})
        self.hosts: list[Any] = []
        if self.backend == "local":
            self.envs: list[Any] = [make_env(spec, **kwargs) for _ in range(count)]
            return
        workers = max(1, min(self.config.workers, count))
        shares = [len(range(w, count, workers)) for w in range(workers)]
        try:
            if self.backend == "ray":
                actor_cls = _ray_actor_class(self.config.address, workers)
                self.hosts = [_RayHost(actor_cls, spec, n, kwargs) for n in shares]
            else:
                ctx = mp.get_context("spawn")  # a simulator's GL context and torch's threads do not survive fork
                self.hosts = [_ProcessHost(ctx, spec, n, kwargs) for n in shares]
            self.envs = [RemoteEnv(self.hosts[b % workers], b // workers) for b in range(count)]
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        if self.backend == "local":
            for e in self.envs:
                e.close()
            self.envs = []
            return
        hosts, self.hosts = self.hosts, []
        for h in hosts:
            h.close()

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_RAY_ACTOR: Any = None


def _ray_actor_class(address: str | None, workers: int = 1) -> Any:
    """The ``_EnvHost`` Ray actor class, with Ray initialised (locally or at ``address``) once."""
    global _RAY_ACTOR
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the ray backend needs Ray: pip install 'ray==2.60.0' (or use --backend process)") from exc
    if not ray.is_initialized():
        import os

        # a local instance offers at least one CPU per simulator worker (each actor asks for one)
        cpus = None if address is not None else max(os.cpu_count() or 1, workers)
        ray.init(address=address, num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    if _RAY_ACTOR is None:
        _RAY_ACTOR = ray.remote(num_cpus=1)(_EnvHost)
    return _RAY_ACTOR
