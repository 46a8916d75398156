"""Serving TinyPi0 with ECHO memory behind the :mod:`echo_vla.serve.protocol` contract.

:class:`EchoServiceBase` is the part every backbone shares (this module's TinyPi0 service and
:class:`echo_vla.serve.lerobot.LeRobotPolicyService`); :func:`check_serve_inputs` and :func:`open_echo` are
the flag rules and the ECHO loading of ``echo-vla serve``. One :class:`EchoPolicyService` holds what every
robot shares: the policy weights, the HAE and the trained
memory pathway, the durable :class:`~echo_vla.memory.store.MemoryBank` and its background consolidator.
Each connection's :class:`EchoSession` holds one robot's episode state: its own ``EchoMemory`` view (short-term
buffer, pending entries, traces) over the shared modules and bank, the sampling-noise generator (seeded per
episode, so a robot's actions never depend on what other robots do) and the sub-goal tracker.

The policy and its adapter hooks are per model, so one thread runs it. A :class:`StepBatcher` batches at
the granularity of one denoising step: a request that arrives while others are being sampled gets its prefix
pass (and its memory lookup) at the next step boundary and then joins their Euler integration with its own
flow time, instead of waiting for the whole running batch to finish. Nothing waits for a batch to fill: a
lone request runs at once. Each row keeps its own noise and its own ECHO state (the adapter's residual is
computed row by row by each robot's ``EchoMemory``), so batching changes a robot's actions by float rounding
at most.

Memory writes follow the commit rule: a sub-goal transition (from the proprioceptive gripper judge, or marked
by the client with ``"subgoal": name``) appends the state's entry to the bank's unconsolidated pool; the
client's ``"episode_end": {"success": true}`` commits the episode and schedules background consolidation;
anything else (failure, a new episode, a disconnect, shutdown) discards it. A request that fails writes nothing
and leaves the short-term buffer, the noise stream and the tracker as they were.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla.policies.base import BackboneAdapter
from echo_vla.policies.tiny_pi0 import TinyPi0, TinyPi0Adapter
from echo_vla.serve.protocol import SwapsEpisodes
from echo_vla.serve.spec import STATE_MAX_ABS, ArraySpec, ObservationSpec

__all__ = ["Batcher", "StepBatcher", "EchoServiceBase", "EchoPolicyService", "EchoSession", "check_serve_inputs",
           "open_echo", "STATE_KEY", "IMAGE_KEYS", "SUBGOAL_KEY"]

log = logging.getLogger("echo_vla.serve")

STATE_KEY = "observation/state"
IMAGE_KEYS = ("observation/image", "observation/wrist_image")
SUBGOAL_KEY = "subgoal"  # set by the session from the optional control key of the same name


@dataclass
class _Request:
    state: np.ndarray  # [S] float32
    prompt: str
    noise: torch.Tensor  # [1, H, A]
    session: EchoSession | None = None
    future: Future = field(default_factory=Future)
    queued_at: float = 0.0  # time.monotonic() at submit


@dataclass
class _Row:
    actions: np.ndarray  # [H, A]
    h_last: torch.Tensor | None  # [D] prefix state of this observation (for memory entries)


class _Worker(ABC):
    """One daemon thread answering queued requests; ``submit`` blocks its caller until the request's row is
    ready, ``close`` stops the thread and fails whatever is still queued."""

    def _start(self, name: str) -> None:
        self._queue: queue.Queue[_Request | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    @abstractmethod
    def _loop(self) -> None:
        """Answer queued requests until the stop marker (``None``) arrives."""

    def submit(self, request: _Request) -> Any:
        if not self._thread.is_alive():
            raise RuntimeError("the inference worker has stopped (server shutting down)")
        request.queued_at = time.monotonic()
        self._queue.put(request)
        return request.future.result()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(30)
        while True:  # anything submitted after the stop marker gets an error, not a hang
            try:
                r = self._queue.get_nowait()
            except queue.Empty:
                return
            if r is not None:
                r.future.set_exception(RuntimeError("server shutting down"))


class Batcher(_Worker):
    """One worker thread that runs ``run_batch(requests) -> list of per-row results`` on waiting requests.

    ``submit`` blocks its caller until that request's row is ready. If a batch raises, its requests are
    retried one by one so that only the request at fault gets the error.
    """

    def __init__(self, run_batch: Any, max_batch: int = 16) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.run_batch, self.max_batch = run_batch, max_batch
        self.batches = 0
        self.rows = 0
        self._start("echo-serve-batcher")

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            self._run(batch)
            if stop:
                return

    def _run(self, batch: list[_Request]) -> None:
        try:
            out = self.run_batch(batch)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].future.set_exception(exc)
                return
            for r in batch:
                self._run([r])
            return
        self.batches += 1
        self.rows += len(batch)
        for i, r in enumerate(batch):
            r.future.set_result(out[i])


@dataclass
class _Active:
    """One request being sampled by the :class:`StepBatcher`: its prefix, residual and noisy chunk."""

    request: _Request
    state: torch.Tensor  # [1, S]
    h: torch.Tensor  # [L, D] this row's prefix hidden states
    mask: torch.Tensor  # [L]
    residual: torch.Tensor | None  # [1, 1, D_expert], this row's own memory residual
    h_last: torch.Tensor | None  # [D]
    x: torch.Tensor  # [1, H, A] the chunk being integrated from noise
    step: int = 0


class StepBatcher(_Worker):
    """Continuous batching of flow-matching sampling, one denoising step at a time, on one worker thread.

    Each loop may admit waiting requests (one prefix pass and one memory lookup for all of them), then runs
    one Euler step for every admitted row at once, each at its own flow time; a row whose ``num_steps`` are
    done is answered. With nothing in flight a request is admitted at once. While rows are in flight, the
    waiting ones are admitted at the first step boundary after the oldest has waited ``admit_after_s``:
    a prefix pass costs about five denoising steps whatever its batch size, so admitting every arrival on
    its own would spend the worker on prefixes and slow every row in flight, while waiting for the whole
    running batch (the old behaviour) costs a late arrival up to a chunk. ``submit`` blocks until its row
    is ready. A failing prefix pass or step is retried row by row, so only the request at fault gets the
    error.
    """

    def __init__(self, service: EchoPolicyService, max_batch: int = 16, admit_after_s: float = 0.01) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if admit_after_s < 0:
            raise ValueError(f"admit_after_s must be >= 0, got {admit_after_s}")
        self.service, self.max_batch, self.admit_after_s = service, max_batch, float(admit_after_s)
        self.batches = 0  # prefix passes (each admits the requests that were waiting)
        self.rows = 0  # requests answered
        self.steps = 0  # batched denoising steps
        self._start("echo-serve-sampler")

    def _loop(self) -> None:
        active: list[_Active] = []
        waiting: list[_Request] = []
        stop = False
        while not stop or active or waiting:
            if not active and not waiting and not stop:
                first = self._queue.get()  # idle: sleep until a request comes
                if first is None:
                    return
                waiting.append(first)
            while not stop:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True  # finish what was submitted before the stop marker, admit nothing later
                    break
                waiting.append(nxt)
            room = self.max_batch - len(active)
            due = not active or stop or time.monotonic() - waiting[0].queued_at >= self.admit_after_s \
                if waiting else False
            if due and room > 0:
                batch, waiting = waiting[:room], waiting[room:]
                active += self._admit(batch)
            if active:
                active = self._step(active)

    def _admit(self, batch: list[_Request]) -> list[_Active]:
        try:
            rows = self.service._prefix(batch)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].future.set_exception(exc)
                return []
            return [row for r in batch for row in self._admit([r])]
        self.batches += 1
        return rows

    def _step(self, active: list[_Active]) -> list[_Active]:
        try:
            self.service._denoise(active)  # updates the rows only once the whole step succeeded
        except Exception as exc:
            if len(active) == 1:
                active[0].request.future.set_exception(exc)
                return []
            survivors = []
            for a in active:
                try:
                    self.service._denoise([a])
                    survivors.append(a)
                except Exception as row_exc:  # only this row fails
                    a.request.future.set_exception(row_exc)
            active = survivors
        self.steps += 1
        total = self.service.policy.config.num_steps
        keep = []
        for a in active:
            if a.step < total:
                keep.append(a)
                continue
            actions = self.service.policy.unnormalize_actions(a.x)[0].numpy()
            self.rows += 1
            a.request.future.set_result(_Row(actions, a.h_last))
        return keep


class _RowRouter:
    """The adapter's ``ResidualSource`` for a batch of robots: row i carries robot i's ECHO state.

    Per robot it does what ``EchoMemory.residual`` does for one (push the state into that robot's short-term
    buffer, search the memory for it, log a trace), but runs the encoder and the fusion (alignment, gate,
    decoder, injector: the same shared modules for every robot) once for the whole batch, which on a CPU
    costs about what one row costs. It also keeps every row's ``h_last``, the state memory entries are made of.
    """

    def __init__(self, proto: Any | None = None) -> None:
        self.proto = proto
        self.sessions: list[Any] = []
        self.h_last: torch.Tensor | None = None

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        self.h_last = BackboneAdapter.pick_last(h, h_mask).detach()
        echos = [s.echo for s in self.sessions]
        B, width = h.shape[0], suffix.shape[-1]
        proto = self.proto
        if proto is None or proto.variant == "vanilla" or any(e is None for e in echos):
            rows = [torch.zeros(1, 1, width) if e is None else e.residual(h[i:i + 1], h_mask[i:i + 1], suffix[i:i + 1])
                    for i, e in enumerate(echos)]
            return torch.cat([r.reshape(1, 1, -1) for r in rows]).to(suffix.dtype)
        t0 = time.perf_counter()
        h_last, z = proto.encode_state(h, h_mask)
        z_short = []
        for i, e in enumerate(echos):
            e.buffer.push(z[i:i + 1])
            z_short.append(e.buffer.mean())
        t1 = time.perf_counter()
        mem_z = mem_valid = mem_scores = None
        found = []
        if proto.config.uses_retrieval:
            # each robot asks as its own EchoMemory would (its episode's start with query="episode_start") and
            # excludes its own episode
            found = [e.lookup(z[i:i + 1]) for i, e in enumerate(echos)]
            mem_z = torch.cat([f.z for f in found])
            mem_valid = torch.cat([f.valid for f in found])
            mem_scores = torch.cat([f.scores for f in found])
        t2 = time.perf_counter()
        out = proto.fuse(h_last, z, torch.cat(z_short), mem_z, mem_valid, mem_scores)
        t3 = time.perf_counter()
        ms = {"encode": 1e3 * (t1 - t0) / B, "retrieve": 1e3 * (t2 - t1) / B, "fuse": 1e3 * (t3 - t2) / B}
        for i, e in enumerate(echos):
            trace: dict[str, Any] = {"lookup": e._lookups, "variant": e.variant, "batch": B}
            e._lookups += 1
            if found:
                trace.update(ids=found[i].ids[0], scores=found[i].scores[0].tolist(), retrieval=found[i].traces[0])
            trace.update(s_t=float(out.s_t[i]), alpha_t=float(out.alpha_t[i]), beta=float(out.beta[i]),
                         buffer=len(e.buffer), ms=ms)
            if out.attention is not None:
                trace["attention"] = out.attention[i].detach().tolist()
            e.traces.append(trace)
        return out.residual.reshape(B, 1, -1).to(dtype=suffix.dtype)


def _session_echo(proto: Any) -> Any:
    """A per-robot ``EchoMemory`` sharing the prototype's HAE, trained modules and memory bank.

    Consolidation after a commit is the service's job (in the background), so the copy never consolidates
    inline.
    """
    from echo_vla.fusion import EchoMemory

    cfg = replace(proto.config, consolidate_on_end=False)
    echo = EchoMemory(proto.hae, proto.expert_dim, memory=proto.memory, config=cfg,
                      retriever=proto._explicit_retriever)
    echo.alignment, echo.gate, echo.injector, echo.null_slot = proto.alignment, proto.gate, proto.injector, proto.null_slot
    return echo.eval()


def _gripper_judge(state_dim: int) -> Any | None:
    from echo_vla.subgoals.gripper import GripperConfig, GripperEventJudge

    if state_dim == 8:
        return GripperEventJudge(GripperConfig.libero())
    if state_dim == 39:
        return GripperEventJudge(GripperConfig.metaworld())
    return None


def check_serve_inputs(variant: str, *, hae: Any = None, memory: Any = None, pathway: Any = None) -> None:
    """Raise ValueError (one line, naming the flag) for an input ``variant`` needs but lacks, or one that would
    change nothing. The rules of ``echo-vla serve`` for every backbone (TinyPi0 and LeRobot alike):

    * every variant but ``vanilla`` needs ``--hae``; the retrieval variants also ``--memory``; ``--pathway`` is
      optional (omitted: a fresh pathway, zero proj: the actions stay the bare policy's, memories are recorded);
    * ``short_term`` with ``--memory``: the bank its successful episodes are committed to (it retrieves nothing);
    * ``vanilla`` steers nothing: ``--pathway`` does not apply; ``--hae`` and ``--memory`` apply only together
      (the served policy's sub-goal states are encoded and committed, as memory collection).
    """
    from echo_vla.fusion import VARIANTS, EchoConfig

    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if variant == "vanilla":
        if pathway is not None:
            raise ValueError("--pathway does not apply to the vanilla variant (it adds no residual): drop it or "
                             "choose another --variant")
        if memory is not None and hae is None:
            raise ValueError("--memory needs --hae: the server encodes the memories it records with the HAE")
        if hae is not None and memory is None:
            raise ValueError("--hae with the vanilla variant only encodes the memories it records: add --memory BANK "
                             "(memory collection) or drop --hae")
        return
    if hae is None:
        raise ValueError(f"variant {variant!r} needs --hae (the HyperbolicAutoencoder checkpoint)")
    if memory is None and EchoConfig(variant=variant).uses_retrieval:
        raise ValueError(f"variant {variant!r} retrieves memories: pass --memory BANK")


def open_echo(*, variant: str, hae: str | Path | None, memory: str | Path | None, pathway: str | Path | None,
              width: int, expert_width: int) -> tuple[Any | None, Any | None]:
    """``(EchoMemory or None, MemoryBank or None)`` for a served policy whose prefix width is ``width`` and whose
    action expert is ``expert_width`` wide; :func:`check_serve_inputs` first.

    The bank folder is created when missing. Without ``pathway`` the prototype is a fresh pathway whose
    zero-initialised proj leaves the actions unchanged while it still records memories. Raises ValueError for
    an HAE or a pathway of another width (naming both numbers); the bank is closed again on any error.
    """
    check_serve_inputs(variant, hae=hae, memory=memory, pathway=pathway)
    if hae is None:
        return None, None
    from echo_vla.fusion import EchoConfig, EchoMemory
    from echo_vla.hae import load_hae

    autoencoder = load_hae(hae)
    if int(autoencoder.in_dim) != int(width):
        raise ValueError(f"the HAE at {hae} encodes {autoencoder.in_dim}-d states but the policy's prefix width "
                         f"is {width}")
    bank = None
    if memory is not None:
        from echo_vla.memory.store import MemoryBank

        bank = MemoryBank(memory, dim=autoencoder.latent_dim + 1, c=float(autoencoder.c))
    try:
        if pathway is not None:
            echo = EchoMemory.load(pathway, autoencoder, memory=bank, variant=variant)
            if echo.expert_dim != int(expert_width):
                raise ValueError(f"the pathway at {pathway} injects into {echo.expert_dim}-d suffixes but the "
                                 f"policy's action expert is {expert_width}-d")
        else:
            heads = 8 if autoencoder.latent_dim % 8 == 0 else 1
            config = EchoConfig(variant=variant, latent_dim=autoencoder.latent_dim, heads=heads)
            echo = EchoMemory(autoencoder, int(expert_width), memory=bank, config=config)
            if variant != "vanilla":
                log.warning("no --pathway given: serving a fresh ECHO pathway (zero residual until trained; it "
                            "records memories)")
    except Exception:
        if bank is not None:
            bank.close()
        raise
    return echo.cpu(), bank


class EchoServiceBase:
    """What every served backbone with ECHO shares: the prototype ``EchoMemory`` and its bank, the background
    consolidator, the per-robot :class:`EchoSession` and the ``PolicyService`` contract around them.

    A subclass loads its policy, calls :meth:`_init_memory`, sets ``spec``, ``adapter`` (attached with
    ``self.router`` as its residual source, or None for the bare policy) and ``batcher``, and implements
    :meth:`infer_row` (one observation -> a :class:`_Row`), :meth:`metadata` and :meth:`_warm_observation`.
    """

    spec: ObservationSpec
    adapter: Any
    batcher: _Worker

    def _init_memory(self, echo: Any | None, bank: Any | None, *, seed: int, name: str, judge: str,
                     commit_judge: str | None, state_dim: int, width: int, expert_width: int) -> None:
        if judge not in ("gripper", "client"):
            raise ValueError(f"judge must be 'gripper' or 'client', got {judge!r}")
        if commit_judge not in (None, "gripper"):
            raise ValueError(f"commit_judge must be None or 'gripper', got {commit_judge!r}")
        if commit_judge == "gripper" and _gripper_judge(state_dim) is None:
            raise ValueError(f"the gripper commit judge reads LIBERO (8-d) or Meta-World (39-d) state; this policy's "
                             f"state is {state_dim}-d")
        if commit_judge is not None and echo is None:
            raise ValueError("a commit judge decides what reaches the memory: it needs an ECHO variant and a bank")
        if echo is not None and int(echo.hae.in_dim) != width:
            raise ValueError(f"the HAE encodes {echo.hae.in_dim}-d states but the policy's prefix width is {width}")
        if echo is not None and echo.expert_dim != expert_width:
            raise ValueError(f"the ECHO pathway injects into {echo.expert_dim}-d suffixes but the policy's action "
                             f"expert is {expert_width}-d")
        if echo is not None and judge == "gripper" and _gripper_judge(state_dim) is None:
            log.warning("the gripper judge reads LIBERO (8-d) or Meta-World (39-d) state; this policy's state is "
                        "%d-d: only observations the client marks with \"subgoal\" become memories", state_dim)
        self.echo, self.bank = (echo.eval() if echo is not None else None), bank
        self.variant = echo.variant if echo is not None else "vanilla"
        self.seed, self.name, self.judge, self.commit_judge = int(seed), name, judge, commit_judge
        self.state_dim = int(state_dim)
        self.closed = False
        self.warm_report: dict[str, Any] | None = None
        self.router = _RowRouter(self.echo)
        self.consolidator = None
        if bank is not None and echo is not None and echo.config.consolidates:
            from echo_vla.memory.consolidation import BackgroundConsolidator

            self.consolidator = BackgroundConsolidator(bank).start()

    # --- what a subclass supplies ----------------------------------------------------------------------
    def infer_row(self, obs: dict[str, Any], prompt: str, generator: torch.Generator,
                  session: EchoSession | None = None) -> _Row:
        """One raw action chunk ``[H, action_dim]`` and the prefix state for a validated observation."""
        raise NotImplementedError

    def metadata(self) -> dict[str, Any]:
        raise NotImplementedError

    def _warm_observation(self) -> dict[str, Any]:
        """A valid observation (wire keys) for :meth:`warm_up`."""
        raise NotImplementedError

    # --- PolicyService ---------------------------------------------------------------------------------
    def memory_counts(self) -> dict[str, Any] | None:
        if self.bank is None:
            return None
        counts = self.bank.counts()
        return {"path": str(self.bank.path), "entries": counts["committed"] + counts["tree"], **counts,
                "version": self.bank.version}

    def _with_memory(self, meta: dict[str, Any]) -> dict[str, Any]:
        counts = self.memory_counts()
        if counts is not None:
            meta["memory"] = counts
        return meta

    def observation_spec(self) -> ObservationSpec:
        return self.spec

    def open_session(self) -> EchoSession:
        return EchoSession(self)

    def close(self) -> None:
        """Stop inference, let a running consolidation finish, and close the bank (every write is durable)."""
        if self.closed:
            return
        self.batcher.close()
        if self.consolidator is not None:
            self.consolidator.stop()
        if self.adapter is not None:
            self.adapter.detach()
        if self.bank is not None:
            self.bank.close()
        self.closed = True

    def warm_up(self, prompt: str = "pick up the object") -> dict[str, Any]:
        """Do every first-call cost now, before the server accepts anyone: compile or load the numba
        beam-search kernel (5-20 s on a cold cache, and an empty bank would only reach it after the first
        consolidation), load the text encoder and run one chunk through the whole stack. Returns what ran."""
        t0 = time.perf_counter()
        report: dict[str, Any] = {}
        if self.echo is not None and self.echo.config.uses_retrieval:
            from echo_vla.memory.retrieval import warm_up_kernels

            report["beam_kernel"] = warm_up_kernels()
        self.infer_row(self._warm_observation(), prompt, torch.Generator().manual_seed(0))
        report["seconds"] = round(time.perf_counter() - t0, 2)
        self.warm_report = report
        return report


class EchoPolicyService(EchoServiceBase):
    """TinyPi0 (+ ECHO) for the websocket server.

    ``echo``: a loaded or fresh ``EchoMemory`` (the prototype; sessions share its modules and memory), or
    ``None`` to serve the bare policy. ``bank``: the ``MemoryBank`` the prototype writes to (closed by
    :meth:`close`). ``judge``: ``"gripper"`` detects grasp/release transitions from the state (LIBERO and
    Meta-World layouts), ``"client"`` records only transitions the client marks with ``"subgoal"``.
    """

    def __init__(self, policy: TinyPi0, *, echo: Any | None = None, bank: Any | None = None, seed: int = 0,
                 image_size: int = 224, name: str = "tiny-pi0", max_batch: int = 16, judge: str = "gripper",
                 commit_judge: str | None = None, admit_after_ms: float = 10.0) -> None:
        if policy.config.image_dim:
            raise ValueError(
                f"this TinyPi0 takes {policy.config.image_dim}-d image features, which the openpi wire format "
                "does not carry; serve a policy built with image_dim=0"
            )
        cfg = policy.config
        self._init_memory(echo, bank, seed=seed, name=name, judge=judge, commit_judge=commit_judge,
                          state_dim=cfg.state_dim, width=cfg.width, expert_width=cfg.expert_width)
        self.policy = policy.eval()
        self.image_size = image_size
        image = ArraySpec((image_size, image_size, 3), kinds="u", cast=None, itemsize=1)
        # The wire carries the cameras (openpi's LIBERO client always sends them); this policy reads
        # proprioception and language only, so the frames are checked when present but not required.
        self.spec = ObservationSpec(
            arrays={IMAGE_KEYS[0]: image, IMAGE_KEYS[1]: image,
                    STATE_KEY: ArraySpec((cfg.state_dim,), kinds="fi", max_abs=STATE_MAX_ABS)},
            text=("prompt",),
            optional=frozenset(IMAGE_KEYS),
        )
        self.adapter = TinyPi0Adapter().attach(self.policy, self.router) if self.echo is not None else None
        self.batcher = StepBatcher(self, max_batch=max_batch, admit_after_s=admit_after_ms / 1e3)

    @classmethod
    def from_paths(cls, policy: str | Path, *, memory: str | Path | None = None, hae: str | Path | None = None,
                   echo: str | Path | None = None, variant: str = "echo", seed: int = 0, judge: str = "gripper",
                   commit_judge: str | None = None, text_encoder: Any = None, admit_after_ms: float = 10.0,
                   warm_up: bool = True) -> EchoPolicyService:
        """Load a TinyPi0 checkpoint; for ECHO also the HAE, the pathway (``echo``; a fresh, zero-initialised
        one when omitted) and the memory bank folder (created when it does not exist yet); the flags' rules are
        :func:`check_serve_inputs`'."""
        path = Path(policy)
        check_serve_inputs(variant, hae=hae, memory=memory, pathway=echo)  # before the model loads
        if not path.is_dir():
            raise ValueError(f"--policy {policy}: not a folder (expected a TinyPi0 checkpoint, lerobot:<path> or "
                             "'linear')")
        model = TinyPi0.load(path, text_encoder=text_encoder)
        echo_memory, bank = open_echo(variant=variant, hae=hae, memory=memory, pathway=echo,
                                      width=model.config.width, expert_width=model.config.expert_width)
        try:
            service = cls(model, echo=echo_memory, bank=bank, seed=seed, judge=judge, commit_judge=commit_judge,
                          name=f"tiny-pi0:{path.name}", admit_after_ms=admit_after_ms)
        except Exception:
            if bank is not None:
                bank.close()
            raise
        if warm_up:
            service.warm_up()
        return service

    def metadata(self) -> dict[str, Any]:
        cfg = self.policy.config
        return self._with_memory({
            "policy": self.name,
            "action_horizon": cfg.chunk_size,
            "action_dim": cfg.action_dim,
            "state_dim": cfg.state_dim,
            "variant": self.variant,
            "judge": self.judge,
            "commit_judge": self.commit_judge or "none",
            "observation_spec": self.spec.describe(),
        })

    def _warm_observation(self) -> dict[str, Any]:
        return {STATE_KEY: np.asarray(self.policy.state_mean, dtype=np.float32)}

    def infer_row(self, obs: dict[str, Any], prompt: str, generator: torch.Generator,
                  session: EchoSession | None = None) -> _Row:
        return self.act(obs[STATE_KEY], prompt, generator, session=session)

    # --- inference -------------------------------------------------------------------------------------
    @torch.no_grad()
    def _prefix(self, batch: list[_Request]) -> list[_Active]:
        """The prefix pass and memory lookup of newly admitted requests (what sample_actions does first)."""
        states = torch.from_numpy(np.stack([r.state for r in batch]))
        tokens, lang_mask = self.policy.encode_instructions([r.prompt for r in batch])
        residual = h_last = None
        if self.adapter is None:
            h, mask = self.policy.embed_prefix(states, tokens, lang_mask)
        else:
            sessions = [r.session for r in batch]
            snapshots = [s.snapshot() if s is not None else None for s in sessions]
            self.router.sessions, self.router.h_last = [s or _NO_SESSION for s in sessions], None
            try:
                h, mask = self.policy.embed_prefix(states, tokens, lang_mask)  # the adapter captures it
                cfg = self.policy.config
                suffix = torch.zeros(len(batch), 1 + cfg.chunk_size, cfg.expert_width)
                residual = self.router.residual(h, mask, suffix)  # pushes each robot's buffer, one lookup each
            except Exception:
                for s, snap in zip(sessions, snapshots, strict=True):
                    if s is not None:
                        s.restore(snap)  # the rows are retried one by one: push each buffer once
                raise
            h_last = self.router.h_last
        return [_Active(r, states[i:i + 1], h[i], mask[i], None if residual is None else residual[i:i + 1],
                        None if h_last is None else h_last[i].clone(), r.noise.to(torch.float32).clone())
                for i, r in enumerate(batch)]

    @torch.no_grad()
    def _denoise(self, active: list[_Active]) -> None:
        """One Euler step of ``sample_actions`` for every row, each at its own flow time."""
        dt = -1.0 / self.policy.config.num_steps
        length = max(a.h.shape[0] for a in active)
        h = torch.zeros(len(active), length, active[0].h.shape[1])
        mask = torch.zeros(len(active), length, dtype=torch.bool)
        for i, a in enumerate(active):  # rows admitted together share a length; others are padded (masked)
            h[i, : a.h.shape[0]], mask[i, : a.h.shape[0]] = a.h, a.mask
        x = torch.cat([a.x for a in active])
        t = torch.tensor([1.0 + a.step * dt for a in active], dtype=torch.float32)
        if self.adapter is not None:
            self.adapter.use_residual(torch.cat([a.residual for a in active]))
        v = self.policy.denoise_step(torch.cat([a.state for a in active]), h, mask, x, t)
        for i, a in enumerate(active):
            a.x, a.step = a.x + dt * v[i:i + 1], a.step + 1

    def act(self, state: np.ndarray, prompt: str, generator: torch.Generator,
            session: EchoSession | None = None) -> _Row:
        """One raw action chunk ``[H, action_dim]`` (and the prefix state); ``generator`` supplies the noise.

        The noise is drawn exactly as ``TinyPi0.act`` draws it, so a served episode reproduces a local one.
        """
        cfg = self.policy.config
        noise = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=generator)
        return self.batcher.submit(_Request(np.asarray(state, dtype=np.float32), prompt, noise, session))


class _NoSession:
    echo = None


_NO_SESSION = _NoSession()


class EchoSession(SwapsEpisodes):
    """One robot's episode state against a shared :class:`EchoServiceBase` (TinyPi0 or LeRobot)."""

    def __init__(self, service: EchoServiceBase) -> None:
        self.service = service
        self.echo = _session_echo(service.echo) if service.echo is not None else None
        self.episode_key: str | None = None
        self.prompt: str | None = None
        self.generator = torch.Generator()
        self.tracker: Any | None = None
        self.steps = 0
        self.recorded: list[str] = []

    # --- state that a failed request must leave untouched ---------------------------------------------
    def snapshot(self) -> tuple:
        if self.echo is None:
            return ()
        return (deque(self.echo.buffer._items, maxlen=self.echo.buffer.max_len), len(self.echo.traces),
                self.echo._lookups)

    def restore(self, snap: tuple) -> None:
        if self.echo is None or not snap:
            return
        items, n_traces, lookups = snap
        self.echo.buffer._items = deque(items, maxlen=self.echo.buffer.max_len)
        del self.echo.traces[n_traces:]
        self.echo._lookups = lookups

    # --- SuspendableSession: a new episode replaces this one only once its first request succeeded ----
    def suspend_episode(self) -> dict[str, Any]:
        state: dict[str, Any] = {"episode_key": self.episode_key, "prompt": self.prompt, "steps": self.steps,
                                 "recorded": self.recorded, "tracker": self.tracker,
                                 "generator": self.generator.get_state()}
        if self.echo is not None:
            e = self.echo
            state["echo"] = (e.instruction, e.episode_id, e.source_name, list(e.buffer._items), e.traces, e.pending,
                             e._lookups)
            e.traces, e.pending = [], []  # reset() rebinds them too; the suspended episode keeps its own lists
        self.episode_key, self.prompt, self.tracker, self.recorded = None, None, None, []
        return state

    def resume_episode(self, state: dict[str, Any]) -> None:
        self.episode_key, self.prompt, self.steps = state["episode_key"], state["prompt"], state["steps"]
        self.recorded, self.tracker = state["recorded"], state["tracker"]
        self.generator.set_state(state["generator"])
        if self.echo is not None:
            e = self.echo
            e.instruction, e.episode_id, e.source_name, items, e.traces, e.pending, e._lookups = state["echo"]
            e.buffer._items = deque(items)

    # --- ServedPolicy ----------------------------------------------------------------------------------
    def start_episode(self, episode_key: str, prompt: str) -> None:
        self.episode_key, self.prompt, self.steps, self.recorded = episode_key, prompt, 0, []
        self.generator.manual_seed(self.service.seed)
        self.tracker = None
        if self.echo is not None:
            self.echo.reset(prompt, episode_id=episode_key, source="serve")
            wants = self.service.judge == "gripper" or self.service.commit_judge == "gripper"
            judge = _gripper_judge(self.service.state_dim) if wants else None
            if judge is not None:
                from echo_vla.subgoals.base import SubgoalTracker

                self.tracker = SubgoalTracker(judge, judge.plan(prompt), ordered=True,
                                              window=judge.cfg.settle_steps + 1)

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        assert self.prompt is not None, "start_episode first"
        state = np.asarray(obs[STATE_KEY], dtype=np.float32)
        generator_state, snap = self.generator.get_state(), self.snapshot()
        try:
            row = self.service.infer_row(obs, self.prompt, self.generator, session=self)
            tracker = self.tracker
            if self.echo is not None:
                tracker, names = self._transitions(state, obs.get(SUBGOAL_KEY))
                if self.steps == 0 and self.echo.config.query == "episode_start":
                    names = ["start", *names]  # what a later episode's first frame is compared with
                for name in names:  # durable in the pool when this returns; committed only on success
                    entry = self.echo.record_transition(row.h_last, name, row.actions, step=self.steps)
                    self.recorded.append(entry.id)
        except Exception:
            self.generator.set_state(generator_state)
            self.restore(snap)
            raise
        self.tracker = tracker
        self.steps += 1
        return row.actions

    def _transitions(self, state: np.ndarray, client_subgoal: str | None) -> tuple[Any, list[str]]:
        """Sub-goals reached at this observation; works on a copy of the tracker (kept only on success)."""
        names = [client_subgoal] if client_subgoal else []
        tracker = self.tracker
        if tracker is not None:
            tracker = copy.deepcopy(tracker)
            if self.steps == 0:
                tracker.arm({"state": state})
            else:
                events = [e.name for e in tracker.update(self.steps - 1, {"state": state})]
                if self.service.judge == "gripper":  # else the tracker only serves the commit judge
                    names += events
        return tracker, names

    @property
    def judges_implicit_ends(self) -> bool:
        """With a commit judge, an episode that ends without ``episode_end`` is judged, not discarded."""
        return self.service.commit_judge is not None

    def judge_verdict(self) -> tuple[bool, dict[str, Any]]:
        """The commit judge's decision on the running episode. Gripper: every grasp and release the
        instruction implies (``plan_repeats``) happened, in order -- a proprioceptive stand-in for the
        simulator's success flag, which a deployed robot does not have."""
        tracker = self.tracker
        if tracker is None:
            return False, {"judge": self.service.commit_judge, "reason": "no sub-goal tracker"}
        reached = [e.name for e in tracker.events]
        pending = tracker.pending
        # A trial ends as soon as the task succeeds, often a step or two after the fingers open, too soon for
        # the release to settle: a last release still pending counts when the latest state shows them open.
        if pending == tracker.plan[-1:] and pending[0].startswith("release") and tracker.frames:
            from echo_vla.subgoals.gripper import gripper_width

            cfg = tracker.judge.cfg
            width = float(gripper_width(np.asarray(tracker.frames[-1]["state"])[None], cfg)[0])
            if width > cfg.open_width - cfg.open_margin * (cfg.open_width - cfg.closed_width):
                pending = []
        passed = bool(tracker.plan) and not pending
        return passed, {"judge": self.service.commit_judge, "plan": list(tracker.plan), "reached": reached}

    def end_episode(self, success: bool | None) -> dict[str, Any]:
        """``success=None``: the episode ended without ``episode_end``; the commit judge decides (else failed)."""
        verdict: dict[str, Any] | None = None
        if success is None:
            success, verdict = self.judge_verdict() if self.judges_implicit_ends else (False, None)
        recorded, self.recorded = self.recorded, []
        self.episode_key, self.prompt, self.tracker = None, None, None
        if self.echo is None:
            return {"committed": 0, "discarded": 0}
        summary = self.echo.end_episode(bool(success))
        out: dict[str, Any] = {"committed": len(recorded) if success else 0,
                               "discarded": 0 if success else len(recorded), "entry_ids": recorded if success else [],
                               "lookups": int(summary.get("lookups", 0))}
        if verdict is not None:
            out["success"], out["verdict"] = bool(success), verdict
        if success and recorded and self.service.consolidator is not None:
            self.service.consolidator.idle()
            out["consolidation"] = "scheduled"
        return out
