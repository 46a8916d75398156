"""``EchoMemory``: the per-step orchestrator (Sec. 3.3, 3.4).

It owns the HAE, the memory (a ``MemoryBank`` or a ``ConeTree``), the retriever its variant asks for, the
short-term buffer, the fusion modules and the injector, and implements ``ResidualSource`` for the policy
adapters. Control-loop API::

    echo.reset(instruction)                      # episode start: clears the short-term buffer
    suffix = echo.step(h, h_mask, suffix)        # or, through an adapter, echo.residual(...) per chunk
    echo.record_transition(h, subgoal, chunk)    # at a sub-goal transition: into the unconsolidated pool
    echo.end_episode(success)                    # commit (and, for the echo variant, consolidate) or discard

One memory lookup per call of ``residual``; adapters call it once per action chunk. ``echo.traces`` holds a
trace per lookup (retrieved ids, scores, s_t, alpha_t, beta, attention, the retriever's own trace, timings).
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from echo_vla import geometry
from echo_vla.fusion.backends import Hit, NumpyStep, StepBackend, TorchStep, numpy_step
from echo_vla.fusion.config import EchoConfig
from echo_vla.fusion.modules import (
    FusionGate,
    MemoryAlignment,
    ResidualInjector,
    ShortTermBuffer,
    tangent_mean,
)

if TYPE_CHECKING:
    from echo_vla.memory import ConeTree, MemoryBank, Retriever

FORMAT = "echo-vla/echo-fusion"


def _np32(x: Any) -> np.ndarray:
    """A float32 numpy view (or copy) of a tensor, array or list."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().float().numpy()
    return np.asarray(x, dtype=np.float32)


def _autocast_on() -> bool:
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4 takes no device argument
        return torch.is_autocast_cpu_enabled()


def pick_last(h: torch.Tensor, h_mask: torch.Tensor | None) -> torch.Tensor:
    """``h_last [B, D]``: ``h [B, D]`` as is, or the hidden state at the last valid position of each row of
    ``h [B, L, D]`` (``h_mask [B, L]``, True = valid; the last position when ``h_mask`` is None)."""
    if h.dim() == 2:
        return h
    if h_mask is None:
        return h[:, -1]
    if h.dim() != 3 or h_mask.shape != h.shape[:2]:
        raise ValueError(f"expected h [B, L, D] and mask [B, L], got {tuple(h.shape)} and {tuple(h_mask.shape)}")
    # a prefix whose last position is valid in every row (the usual, unpadded one) ends there: one check
    # instead of the general search for the last valid position
    if h.shape[1] > 0 and bool(h_mask[:, -1].bool().all()):
        return h[:, -1]
    mask = h_mask.bool()
    if not mask.any(dim=1).all():
        raise ValueError("every row of the prefix mask needs at least one valid position")
    positions = torch.arange(h.shape[1], device=h.device).expand_as(mask)
    last = torch.where(mask, positions, torch.full_like(positions, -1)).max(dim=1).values
    return h[torch.arange(h.shape[0], device=h.device), last]


def _trace_value(x: Any, B: int) -> Any:
    """A trace entry: a float or numpy row (the one-query backend) as a float or list; a torch batch as a
    list, its only row when ``B = 1``."""
    if isinstance(x, float):
        return x
    if isinstance(x, np.ndarray):
        return x.tolist()
    x = x.detach()
    if B == 1:
        x = x[0]
    return float(x) if x.dim() == 0 else x.tolist()


@dataclass
class FusionOutput:
    """Everything one fusion pass computes (all batched, ``B`` rows; inside a one-query numpy step the same
    fields hold numpy rows and floats)."""

    residual: torch.Tensor  # [B, 1, D_expert]
    alpha_t: torch.Tensor  # [B] in [0, alpha_0]
    beta: torch.Tensor  # [B] in [0, 1]
    s_t: torch.Tensor  # [B] in [0, 1]
    v_prior: torch.Tensor  # [B, D]
    z_ctx: torch.Tensor  # [B, n]
    z_mem: torch.Tensor | None  # [B, n]
    attention: torch.Tensor | None  # [B, K_ret + 1]


@dataclass
class Retrieved:
    """Memories found for a batch of queries, padded to ``K_ret`` slots (numpy rows inside a one-query step)."""

    z: torch.Tensor  # [B, K, n+1]
    valid: torch.Tensor  # [B, K] bool
    scores: torch.Tensor  # [B, K] retriever scores (0 where invalid)
    ids: list[list[str]]
    traces: list[dict]


class EchoMemory(nn.Module):
    """ECHO between a policy's prefix hidden states and its action expert; see the module docstring.

    Args:
        hae: a ``HyperbolicAutoencoder`` whose ``in_dim`` is the policy's prefix width D.
        expert_dim: the action expert's suffix width D_expert (proj's output).
        memory: a ``MemoryBank`` (durable; ``append``/``commit``/``discard``/``consolidate``) or a ``ConeTree``
            (read-only); ``None`` for the variants without long-term memory.
        config: :class:`EchoConfig`; ``variant`` selects the Table 3 ablation.
        retriever: overrides the retriever built from ``memory`` (a :class:`~echo_vla.memory.Retriever`).
    """

    def __init__(self, hae: nn.Module, expert_dim: int, memory: MemoryBank | ConeTree | None = None,
                 config: EchoConfig | None = None, retriever: Retriever | None = None) -> None:
        super().__init__()
        self.config = cfg = config or EchoConfig()
        if int(hae.latent_dim) != cfg.latent_dim:
            raise ValueError(f"the HAE's latent_dim {hae.latent_dim} differs from EchoConfig.latent_dim {cfg.latent_dim}")
        if cfg.uses_retrieval and memory is None and retriever is None:
            raise ValueError(f"variant {cfg.variant!r} retrieves memories: pass memory= (a MemoryBank or ConeTree) or retriever=")
        self.hae = hae
        self.expert_dim = int(expert_dim)
        self.alignment = MemoryAlignment(cfg.latent_dim, cfg.heads)
        self.gate = FusionGate(cfg.latent_dim, cfg.gate_hidden)
        self.injector = ResidualInjector(int(hae.in_dim), self.expert_dim, cfg.alpha_0)
        self.null_slot = nn.Parameter(torch.zeros(cfg.latent_dim))
        self.memory = memory
        self._explicit_retriever = retriever
        self._retriever: Retriever | None = None
        self._retriever_key: Any = None
        self.buffer = ShortTermBuffer(cfg.short_term_len, c=self.c)
        self.instruction: str = ""
        self.episode_id: str = ""
        self.source_name: str = ""
        self.traces: list[dict] = []
        self.pending: list[Any] = []  # entries recorded this episode (also appended to a bank's pool)
        self._lookups = 0
        # EchoConfig.query="episode_start": (z_1, log0 z_1, its retrieval, the retriever it came from)
        self._start: tuple[Any, Any, Retrieved | None, Any] | None = None
        # run a single query without autograd on numpy (same numbers as the torch pathway, to float32
        # rounding); False forces the torch pathway everywhere
        self.fast_inference = True
        self._np_cache: tuple[Any, NumpyStep | None] | None = None  # backends.numpy_step's

    # ------------------------------------------------------------------------------------ properties
    @property
    def c(self) -> float:
        return float(self.hae.c)

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def last_trace(self) -> dict | None:
        return self.traces[-1] if self.traces else None

    def pathway_parameters(self) -> list[nn.Parameter]:
        """The memory pathway's trainable parameters: alignment, gate, proj, null slot (not the HAE)."""
        mods = [self.alignment, self.gate, self.injector]
        return [p for m in mods for p in m.parameters()] + [self.null_slot]

    # ------------------------------------------------------------------------------------- encoding
    def encode_state(self, h: torch.Tensor, h_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(h_last [B, D], z [B, n+1])``: the current latent state on the Lorentz manifold."""
        h_last = pick_last(h, h_mask).float()
        return h_last, self.hae.encode(h_last)

    # ------------------------------------------------------------------------------------ retrieval
    def _tree(self) -> Any:
        from echo_vla.memory import ConeTree

        if isinstance(self.memory, ConeTree):
            return self.memory
        tree = getattr(self.memory, "tree", None)
        if not isinstance(tree, ConeTree):
            raise ValueError(f"memory must be a MemoryBank or a ConeTree, got {type(self.memory).__name__}")
        return tree

    @property
    def retriever(self) -> Retriever | None:
        """The retriever of this variant, rebuilt when the memory's tree changes (flat kNN indexes it)."""
        if self._explicit_retriever is not None:
            return self._explicit_retriever
        if not self.config.uses_retrieval:
            return None
        from echo_vla.memory import ConeTreeRetriever, EuclideanKNN, HyperbolicKNN, OutcomeRetriever

        kind = self.config.retriever_kind
        tree = self._tree()
        key = (kind, id(tree), len(tree))
        if self._retriever is None or self._retriever_key != key:
            if kind == "cone_tree":
                # a bank as source: the retriever reads the bank's current tree on every search
                self._retriever = ConeTreeRetriever(self.memory, beam_width=self.config.beam_width,
                                                    rank=self.config.rank, max_leaves=self.config.max_leaves)
            elif kind == "hyperbolic":
                self._retriever = HyperbolicKNN(self.memory)
            else:
                table = tree.table
                tangent = geometry.logmap0(torch.from_numpy(np.asarray(table.z, dtype=np.float32)), c=tree.c)
                self._retriever = EuclideanKNN(tangent, table)
            if self.config.lookahead == "outcome":
                self._retriever = OutcomeRetriever(self._retriever)
            self._retriever_key = key
        return self._retriever

    @torch.no_grad()
    def retrieve(self, z: torch.Tensor) -> Retrieved:
        """Search the memory for each row of ``z [B, n+1]``; pads to ``K_ret`` slots with a validity mask."""
        return self._retrieve(TorchStep(self), z.detach().float(), None)

    def _retrieve(self, ops: StepBackend, z: Any, q: Any | None) -> Retrieved:
        """:meth:`retrieve` on ``ops``' arrays; ``q = log0 z`` when the caller has it (flat kNN searches tangent
        vectors, every other retriever Lorentz points)."""
        cfg = self.config
        retr = self.retriever
        if retr is None:
            raise ValueError(f"variant {cfg.variant!r} has no retriever")
        if self._explicit_retriever is None and cfg.retriever_kind == "euclidean":
            z_query = ops.logmap0(z) if q is None else q
        else:
            z_query = z
        hits: list[Hit] = [self._search_row(retr, row) for row in ops.queries(z_query)]
        mem, valid, scores = ops.pad(hits, cfg.k_ret, z.shape[-1])
        return Retrieved(mem, valid, scores, [h[2] for h in hits], [h[3] for h in hits])

    def lookup(self, z: torch.Tensor) -> Retrieved:
        """What one online lookup retrieves for ``z [B, n+1]``: the memories for ``z`` itself
        (``query="current"``) or for the episode's first looked-up state (``query="episode_start"``; the first
        call of an episode records it). The per-robot step of a batched server, which fuses the batch itself."""
        return self._lookup(TorchStep(self), z.detach().float(), None)

    def _lookup(self, ops: StepBackend, z: Any, q: Any) -> Retrieved:
        if self._start is None:
            self._start = (z, q, None, None)  # the episode's first looked-up state
        return self._start_retrieval(ops) if self.config.query == "episode_start" else self._retrieve(ops, z, q)

    def _start_retrieval(self, ops: StepBackend) -> Retrieved:
        """``query="episode_start"``: the episode's first state asks once; it asks again only when the retriever
        changes (a bank that was committed to or consolidated) or the backend does."""
        retr = self.retriever
        z1, q1, found, seen = self._start
        key = (id(retr), self._retriever_key, type(ops))
        if found is None or seen != key:
            found = self._retrieve(ops, z1, q1)
            self._start = (z1, q1, found, key)
        return found

    def _search_row(self, retr: Any, q: torch.Tensor) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
        """One query's hits, at most K_ret: ``(vectors [m, n+1], scores [m], ids, retriever trace)`` (float32
        numpy), dropping this episode's own entries when ``exclude_same_episode`` is set."""
        K = self.config.k_ret
        extra = K if self.config.exclude_same_episode and self.episode_id else 0
        res = retr.search(q, K + extra)  # a batch of one
        entries, sc = res.entries[0], res.scores[0]
        vecs = None if res.vectors is None else res.vectors[0]
        n_hits = len(entries)
        # entries are built lazily by the memory package; touch them only to filter by episode
        if extra:
            keep = [i for i in range(n_hits) if getattr(entries[i], "episode_id", "") != self.episode_id][:K]
        else:
            keep = list(range(min(n_hits, K)))
        m = len(keep)
        sel: list[int] | slice = keep if extra else slice(0, m)
        if not m:
            z_hits = np.zeros((0, q.shape[-1]), dtype=np.float32)
            s_hits = np.zeros(0, dtype=np.float32)
        elif vecs is None:
            z_hits = np.stack([_np32(entries[i].z) for i in keep])
        else:
            z_hits = _np32(vecs)[sel]
        if m:
            s_hits = _np32(sc)[sel]
        all_ids = getattr(entries, "ids", None)
        ids = [all_ids[i] for i in keep] if isinstance(all_ids, list) else [entries[i].id for i in keep]
        return z_hits, s_hits, ids, dict(res.trace[0])

    def buffer_slots(self, batch: int, n1: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The equal-capacity short-term control's memory slots: the last ``k_ret`` buffered states, newest
        first, ``([B, K, n+1], valid [B, K])`` (the same layout :meth:`retrieve` returns)."""
        K = self.config.k_ret
        recent = list(self.buffer._items)[-K:][::-1]
        out = torch.zeros(batch, K, n1)
        out[..., 0] = 1.0 / self.c ** 0.5
        valid = torch.zeros(batch, K, dtype=torch.bool)
        for i, p in enumerate(recent):
            out[:, i] = p
            valid[:, i] = True
        return out, valid

    # ---------------------------------------------------------------------------------------- slots
    def memory_slots(self, z: torch.Tensor, mem_z: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The K_ret + 1 tangent slots ``[B, K+1, n]`` and their validity (App. C.2, docs/fusion.md).

        Slot K is the synthesised memory z_syn = Exp_{z_1}(rho Log_{z_1}(z_2)) between the two best hits
        (Eq. 6, rho from their normalised similarities to the query) when synthesis is on and two hits exist;
        otherwise the learned null slot, which lets attention put its mass on "nothing relevant".
        """
        slots, slot_valid, _ = TorchStep(self).memory_slots(z.float(), mem_z, valid, self.config.synthesis)
        return slots, slot_valid

    # ----------------------------------------------------------------------------------------- fuse
    def fuse(
        self,
        h_last: torch.Tensor,
        z: torch.Tensor,
        z_short: torch.Tensor | None,
        mem_z: torch.Tensor | None = None,
        mem_valid: torch.Tensor | None = None,
        mem_scores: torch.Tensor | None = None,
    ) -> FusionOutput:
        """The differentiable part: alignment, gate, decode and injection for a batch.

        ``z_short [B, n]`` (tangent mean of the buffer; ``None`` uses log0 z), ``mem_z [B, K, n+1]`` with
        ``mem_valid [B, K]`` (``None`` for the variants without retrieval), ``mem_scores [B, K]`` the
        retriever's scores of those memories (``Retrieved.scores``; needed with ``EchoConfig.match_tau``).
        """
        cfg = self.config
        ops = TorchStep(self)
        z = z.float()
        q = ops.logmap0(z)
        if cfg.variant == "vanilla":
            B = h_last.shape[0]
            zero = torch.zeros(B)
            return FusionOutput(torch.zeros(B, 1, self.expert_dim), zero, zero, zero, h_last.detach().float(), q,
                                None, None)
        if (cfg.uses_retrieval or cfg.attends_buffer) and (mem_z is None or mem_valid is None):
            what = "the buffer's states" if cfg.attends_buffer else "retrieved memories"
            raise ValueError(f"variant {cfg.variant!r} needs {what} (mem_z, mem_valid)")
        if cfg.match_tau is not None and cfg.uses_retrieval and mem_scores is None:
            raise ValueError("EchoConfig.match_tau takes s_t from the retrieval's scores: pass mem_scores")
        return self._fuse(ops, h_last, z, q, q if z_short is None else z_short,
                          None if mem_z is None else mem_z.float(), mem_valid, mem_scores)

    def _fuse(self, ops: StepBackend, h_last: torch.Tensor, z: Any, q: Any, z_short: Any, mem: Any | None,
              valid: Any | None, scores: Any | None = None) -> FusionOutput:
        """Slots, attention, gate, decode and injection (Sec. 3.3-3.4) on ``ops``; ``q = log0 z``, ``mem`` None
        for the variants without long-term memory (and without the buffer's states as slots); ``scores`` the
        retriever's scores of ``mem`` (s_t with ``match_tau``)."""
        z_mem = attn = None
        tau = self.config.match_tau
        if mem is not None:
            slots, slot_valid, s_t = ops.memory_slots(z, mem, valid, self.config.synthesis)
            if tau is not None and scores is not None:  # the buffer's slots (short_term) have no scores
                s_t = ops.match_similarity(scores, valid, tau)
            z_mem, attn = ops.attend(q, slots, slot_valid)
            beta, z_ctx = ops.gate(z_short, z_mem)  # Eq. (8)
        else:  # short-term only: z_ctx = z_short, and alpha follows how well the buffer matches now
            beta, s_t = ops.short_term(z, z_short)
            z_ctx = z_short
        v_prior = ops.decode(z_ctx)
        residual, alpha_t = ops.inject(v_prior, h_last, s_t)  # Eq. (9)
        return FusionOutput(residual, alpha_t, beta, s_t, v_prior, z_ctx, z_mem, attn)

    # ------------------------------------------------------------------------------ control loop API
    def reset(self, instruction: str, episode_id: str | None = None, source: str = "") -> None:
        """Start an episode: clear the short-term buffer, the traces and the pending entries."""
        self.instruction = str(instruction)
        self.episode_id = episode_id or uuid.uuid4().hex[:16]
        self.source_name = source
        self.buffer.reset()
        self.traces = []
        self.pending = []
        self._lookups = 0
        self._start = None

    def _backend(self, h: torch.Tensor) -> StepBackend:
        """The numpy backend for one query without autograd, where it applies; else the torch one (batches,
        ``fast_inference`` off, autograd, training mode's dropout, autocast, a non-CPU input or weights, the
        short-term control's buffer slots, a non-default module layout)."""
        if (h.shape[0] == 1 and self.fast_inference and not self.training and not torch.is_grad_enabled()
                and h.device.type == "cpu" and not _autocast_on() and not self.config.attends_buffer):
            step = numpy_step(self)
            if step is not None:
                return step
        return TorchStep(self)

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        """``ResidualSource``: one memory lookup, ``[B, 1, D_expert]`` to add to ``suffix``."""
        t0 = time.perf_counter()
        B = h.shape[0]
        cfg = self.config
        trace: dict[str, Any] = {"lookup": self._lookups, "variant": self.variant}
        self._lookups += 1
        if self.variant == "vanilla":
            self.traces.append(trace)
            return torch.zeros(B, 1, suffix.shape[-1], dtype=suffix.dtype)
        ops = self._backend(h)
        h_last = pick_last(h, h_mask).float()
        z = ops.encode(h_last)
        q = ops.logmap0(z)
        if len(self.buffer) and self.buffer._items[-1].shape[0] != B:
            self.buffer.reset()  # a different batch is a different rollout
            self._start = None
        z_short = ops.push(self.buffer, z, q)
        t1 = time.perf_counter()
        mem = valid = scores = None
        if cfg.attends_buffer:
            mem, valid = self.buffer_slots(B, z.shape[-1])
        elif cfg.uses_retrieval:
            found = self._lookup(ops, z, q)
            mem, valid, scores = found.z, found.valid, found.scores
            trace.update(ids=found.ids[0] if B == 1 else found.ids, scores=_trace_value(found.scores, B),
                         retrieval=found.traces[0] if B == 1 else found.traces)
        t2 = time.perf_counter()
        out = self._fuse(ops, h_last, z, q, z_short, mem, valid, scores)
        t3 = time.perf_counter()
        trace.update(s_t=_trace_value(out.s_t, B), alpha_t=_trace_value(out.alpha_t, B),
                     beta=_trace_value(out.beta, B), buffer=len(self.buffer),
                     ms={"encode": 1e3 * (t1 - t0), "retrieve": 1e3 * (t2 - t1), "fuse": 1e3 * (t3 - t2)})
        if out.attention is not None:
            trace["attention"] = _trace_value(out.attention, B)
        self.traces.append(trace)
        return out.residual.to(dtype=suffix.dtype)

    def step(self, h: torch.Tensor, h_mask: torch.Tensor, suffix_embeddings: torch.Tensor) -> torch.Tensor:
        """``E'_suffix = E_suffix + proj(alpha_t (v_prior - h_last))`` (Eq. 9), one lookup."""
        return suffix_embeddings + self.residual(h, h_mask, suffix_embeddings)

    @torch.no_grad()
    def record_transition(self, h: torch.Tensor, subgoal: str, action_chunk: Any, h_mask: torch.Tensor | None = None,
                          step: int | None = None) -> Any:
        """Encode a sub-goal transition state into a ``MemoryEntry`` of this episode.

        ``h``: ``[D]``, ``[1, D]`` (already ``h_last``) or ``[1, L, D]`` with ``h_mask``. The entry goes to the
        bank's unconsolidated pool (``MemoryBank.append``) and to ``self.pending``; nothing reaches the
        long-term tree before ``end_episode(success=True)``.
        """
        from echo_vla.memory import MemoryEntry

        if not self.instruction:
            raise RuntimeError("call reset(instruction) before record_transition")
        h = torch.as_tensor(h, dtype=torch.float32)
        if h.dim() == 1:
            h = h.unsqueeze(0)
        if h.shape[0] != 1:
            raise ValueError(f"record_transition takes one state, got batch {h.shape[0]}")
        _, z = self.encode_state(h, h_mask)
        entry = MemoryEntry(
            z=z[0].detach().cpu(), instruction=self.instruction, subgoal=str(subgoal),
            actions=torch.as_tensor(np.asarray(action_chunk, dtype=np.float32)), episode_id=self.episode_id,
            step=int(self._lookups if step is None else step), source=self.source_name,
        )
        self.pending.append(entry)
        if hasattr(self.memory, "append"):
            self.memory.append(entry)
        return entry

    def end_episode(self, success: bool) -> dict[str, Any]:
        """Commit this episode's entries if it succeeded (and passed the caller's consistency check), else
        discard them; the echo variant then consolidates. Returns a summary."""
        summary: dict[str, Any] = {"episode_id": self.episode_id, "entries": len(self.pending),
                                   "committed": False, "consolidated": False, "lookups": self._lookups}
        mem = self.memory
        if mem is not None and hasattr(mem, "commit"):
            if success:
                mem.commit(self.episode_id)
                summary["committed"] = True
                if self.config.consolidates:
                    mem.consolidate()
                    summary["consolidated"] = True
            else:
                mem.discard(self.episode_id)
        elif mem is not None and success and self.pending and self.config.consolidates:
            # a bare ConeTree is immutable: consolidation returns the next version
            from echo_vla.memory import EntryTable

            self.memory = mem.consolidated(EntryTable.from_entries(self.pending))
            summary.update(committed=True, consolidated=True)
        self.pending = []
        return summary

    # ------------------------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write the pathway (alignment, gate, proj, null slot) to ``path/echo.safetensors`` + ``echo.json``.

        The HAE and the memory bank have their own files.
        """
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items() if not k.startswith("hae.")}
        save_file(tensors, str(out / "echo.safetensors"))
        meta = {"format": FORMAT, "version": 1, "config": self.config.to_dict(), "expert_dim": self.expert_dim,
                "in_dim": int(self.hae.in_dim)}
        (out / "echo.json").write_text(json.dumps(meta, indent=2))
        return out

    @classmethod
    def load(cls, path: str | Path, hae: nn.Module, memory: Any | None = None, retriever: Any | None = None,
             **overrides: Any) -> EchoMemory:
        """Load a pathway saved by :meth:`save`; ``overrides`` change config fields (e.g. ``variant``)."""
        src = Path(path)
        meta_file, weights = src / "echo.json", src / "echo.safetensors"
        if not meta_file.is_file() or not weights.is_file():
            raise ValueError(f"{src} is not an ECHO pathway checkpoint (needs echo.json and echo.safetensors)")
        meta = json.loads(meta_file.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_file} is not an ECHO pathway file (format={meta.get('format')!r})")
        if int(meta["in_dim"]) != int(hae.in_dim):
            raise ValueError(f"pathway was trained for D={meta['in_dim']}, the HAE has in_dim={hae.in_dim}")
        cfg = EchoConfig.from_dict({**meta["config"], **overrides})
        echo = cls(hae, int(meta["expert_dim"]), memory=memory, config=cfg, retriever=retriever)
        missing, unexpected = echo.load_state_dict(load_file(str(weights)), strict=False)
        bad = [k for k in missing if not k.startswith("hae.")] + list(unexpected)
        if bad:
            raise ValueError(f"{weights} does not match the pathway: {bad[:5]}")
        return echo


def short_term_means(z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, stride: int, max_len: int,
                     c: float = 1.0) -> torch.Tensor:
    """z_short for offline samples, as the online buffer would have held it (Eq. 7).

    For sample i (episode e, step t) the buffer holds the lookups at steps t, t - stride, ... of the same
    episode, at most ``max_len`` of them. ``z [N, n+1]`` are the samples' latent states; returns ``[N, n]``.
    """
    v = geometry.logmap0(z.float(), c=c)
    out = torch.zeros_like(v)
    for i, rows in enumerate(_buffer_rows(episode, step, stride, max_len)):
        out[i] = v[rows].mean(dim=0)
    return out


def _buffer_rows(episode: torch.Tensor, step: torch.Tensor, stride: int, max_len: int) -> list[list[int]]:
    """Per sample, the rows the online buffer would hold at its lookup, newest first."""
    key = {(int(e), int(t)): i for i, (e, t) in enumerate(zip(episode.tolist(), step.tolist(), strict=True))}
    return [[key[(e, s)] for s in range(t, -1, -stride)[:max_len] if (e, s) in key]
            for e, t in zip(episode.tolist(), step.tolist(), strict=True)]


def short_term_slots(z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, stride: int, max_len: int,
                     k: int, c: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The equal-capacity short-term control's slots for offline samples: the ``k`` newest states the online
    buffer would hold (:meth:`EchoMemory.buffer_slots`), ``([N, k, n+1], valid [N, k])``."""
    out = torch.zeros(z.shape[0], k, z.shape[1])
    out[..., 0] = 1.0 / c ** 0.5  # padding slots hold the origin (masked anyway)
    valid = torch.zeros(z.shape[0], k, dtype=torch.bool)
    for i, rows in enumerate(_buffer_rows(episode, step, stride, max_len)):
        rows = rows[:k]
        out[i, : len(rows)] = z[rows].float()
        valid[i, : len(rows)] = True
    return out, valid


__all__ = ["EchoMemory", "FusionOutput", "Retrieved", "pick_last", "short_term_means", "short_term_slots",
           "tangent_mean"]
