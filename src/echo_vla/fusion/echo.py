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
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from echo_vla import geometry
from echo_vla.fusion import _fast
from echo_vla.fusion.config import EchoConfig
from echo_vla.fusion.modules import (
    FusionGate,
    MemoryAlignment,
    ResidualInjector,
    ShortTermBuffer,
    gate_mix,
    synthesis_weight,
    tangent_mean,
)
from echo_vla.hae.model import mlp_np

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
    """``h_last [B, D]``: ``h [B, D]`` as is, or the last valid position of ``h [B, L, D]``."""
    if h.dim() == 2:
        return h
    if h_mask is None:
        return h[:, -1]
    # a prefix whose last position is valid in every row (the usual, unpadded one) ends there: one check
    # instead of the general search for the last valid position
    if h_mask.shape == h.shape[:2] and h.shape[1] > 0 and bool(h_mask[:, -1].bool().all()):
        return h[:, -1]
    from echo_vla.policies.base import BackboneAdapter

    return BackboneAdapter.pick_last(h, h_mask)


@dataclass
class FusionOutput:
    """Everything one fusion pass computes (all batched, ``B`` rows)."""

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
    """Memories found for a batch of queries, padded to ``K_ret`` slots."""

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
        retriever: overrides the retriever built from ``memory`` (anything with ``search(query, k)``).
    """

    def __init__(self, hae: nn.Module, expert_dim: int, memory: Any | None = None, config: EchoConfig | None = None,
                 retriever: Any | None = None) -> None:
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
        self._retriever: Any | None = None
        self._retriever_key: Any = None
        self.buffer = ShortTermBuffer(cfg.short_term_len, c=self.c)
        self.instruction: str = ""
        self.episode_id: str = ""
        self.source_name: str = ""
        self.traces: list[dict] = []
        self.pending: list[Any] = []  # entries recorded this episode (also appended to a bank's pool)
        self._lookups = 0
        # run a single query without autograd on numpy (same numbers as the torch pathway, to float32
        # rounding); False forces the torch pathway everywhere
        self.fast_inference = True
        self._np_cache: tuple[Any, dict[str, Any] | None] | None = None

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
    def retriever(self) -> Any | None:
        """The retriever of this variant, rebuilt when the memory's tree changes (flat kNN indexes it)."""
        if self._explicit_retriever is not None:
            return self._explicit_retriever
        if not self.config.uses_retrieval:
            return None
        from echo_vla.memory import ConeTreeRetriever, EuclideanKNN, HyperbolicKNN

        kind = self.config.retriever_kind
        tree = self._tree()
        key = (kind, id(tree), len(tree))
        if self._retriever is None or self._retriever_key != key:
            if kind == "cone_tree":
                # a bank as source: the retriever reads the bank's current tree on every search
                self._retriever = ConeTreeRetriever(self.memory, beam_width=self.config.beam_width,
                                                    rank=self.config.rank)
            elif kind == "hyperbolic":
                self._retriever = HyperbolicKNN(self.memory)
            else:
                table = tree.table
                tangent = geometry.logmap0(torch.from_numpy(np.asarray(table.z, dtype=np.float32)), c=tree.c)
                self._retriever = EuclideanKNN(tangent, table)
            self._retriever_key = key
        return self._retriever

    def _query(self, z: torch.Tensor) -> torch.Tensor:
        # flat kNN searches tangent vectors; every other retriever searches Lorentz points
        if self._explicit_retriever is None and self.config.retriever_kind == "euclidean":
            return _fast.logmap0(z, self.c)
        return z

    @torch.no_grad()
    def retrieve(self, z: torch.Tensor) -> Retrieved:
        """Search the memory for each row of ``z [B, n+1]``; pads to ``K_ret`` slots with a validity mask."""
        cfg = self.config
        retr = self.retriever
        if retr is None:
            raise ValueError(f"variant {cfg.variant!r} has no retriever")
        B, n1 = z.shape
        K = cfg.k_ret
        out_z = torch.zeros(B, K, n1)
        out_z[..., 0] = 1.0 / self.c ** 0.5  # padding slots hold the origin (masked anyway)
        valid = torch.zeros(B, K, dtype=torch.bool)
        scores = torch.zeros(B, K)
        ids: list[list[str]] = []
        traces: list[dict] = []
        q = self._query(z.detach().float())
        for b in range(B):
            vecs, sc, row_ids, trace = self._search_row(retr, q[b])
            m = len(row_ids)
            if m:
                out_z[b, :m] = torch.from_numpy(vecs)
                scores[b, :m] = torch.from_numpy(sc)
                valid[b, :m] = True
            ids.append(row_ids)
            traces.append(trace)
        return Retrieved(out_z, valid, scores, ids, traces)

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
        """The K_ret + 1 tangent slots ``[B, K+1, n]`` and their validity (App. C.2, DESIGN "Memory slots").

        Slot K is the synthesised memory z_syn = Exp_{z_1}(rho Log_{z_1}(z_2)) between the two best hits
        (Eq. 6, rho from their normalised similarities to the query) when synthesis is on and two hits exist;
        otherwise the learned null slot, which lets attention put its mass on "nothing relevant".
        """
        c = self.c
        z, mem_z = z.float(), mem_z.float()
        return self._slots(z, mem_z, valid, c, self._top_dists(z, mem_z, c))

    @staticmethod
    def _top_dists(z: torch.Tensor, mem_z: torch.Tensor, c: float) -> torch.Tensor:
        """``[B, 3]``: d_L(z, m_1), d_L(z, m_2), d_L(m_1, m_2) for the two best hits, in one call (``[B, 1]``
        when K_ret = 1). They give s_t (Eq. 9), rho and the geodesic (Eq. 6); nothing else measures them."""
        if mem_z.shape[1] < 2:
            return _fast.dist(z.unsqueeze(1), mem_z[:, :1], c)
        x = torch.cat([z.unsqueeze(1).expand(-1, 2, -1), mem_z[:, :1]], dim=1)
        y = torch.cat([mem_z[:, :2], mem_z[:, 1:2]], dim=1)
        return _fast.dist(x, y, c)

    def _slots(self, z: torch.Tensor, mem_z: torch.Tensor, valid: torch.Tensor, c: float,
               d_top: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`memory_slots` given ``d_top`` from :meth:`_top_dists`."""
        B, K, _ = mem_z.shape
        slots = _fast.logmap0(mem_z, c)
        extra = self.null_slot.expand(B, -1)
        if self.config.synthesis and K >= 2:
            two = valid[:, 0] & valid[:, 1]
            s_top = torch.exp(-d_top[:, :2])
            rho = synthesis_weight(s_top[:, 0], s_top[:, 1])
            # a row with fewer than two hits keeps the null slot; its (padding) geodesic is computed and dropped
            syn = _fast.geodesic(mem_z[:, 0], mem_z[:, 1], rho, c, d=d_top[:, 2])
            extra = torch.where(two.unsqueeze(-1), _fast.logmap0(syn, c), extra)
        slots = torch.cat([slots, extra.unsqueeze(1)], dim=1)
        slot_valid = torch.cat([valid.bool(), torch.ones(B, 1, dtype=torch.bool)], dim=1)
        return slots, slot_valid

    # ----------------------------------------------------------------------------------------- fuse
    def fuse(
        self,
        h_last: torch.Tensor,
        z: torch.Tensor,
        z_short: torch.Tensor | None,
        mem_z: torch.Tensor | None = None,
        mem_valid: torch.Tensor | None = None,
    ) -> FusionOutput:
        """The differentiable part: alignment, gate, decode and injection for a batch.

        ``z_short [B, n]`` (tangent mean of the buffer; ``None`` uses log0 z), ``mem_z [B, K, n+1]`` with
        ``mem_valid [B, K]`` (``None`` for the variants without retrieval).
        """
        cfg = self.config
        B = h_last.shape[0]
        c = self.c
        z = z.float()
        q = _fast.logmap0(z, c)
        zero = torch.zeros(B)
        if cfg.variant == "vanilla":
            res = torch.zeros(B, 1, self.expert_dim)
            return FusionOutput(res, zero, zero, zero, h_last.detach().float(), q, None, None)
        if z_short is None:
            z_short = q
        z_mem = attn = None
        if cfg.uses_retrieval or cfg.attends_buffer:
            if mem_z is None or mem_valid is None:
                what = "the buffer's states" if cfg.attends_buffer else "retrieved memories"
                raise ValueError(f"variant {cfg.variant!r} needs {what} (mem_z, mem_valid)")
            mem_z = mem_z.float()
            # distances among the query and the two best memories, computed once: s_t (Eq. 9), rho (Eq. 6)
            d_top = self._top_dists(z, mem_z, c)
            slots, slot_valid = self._slots(z, mem_z, mem_valid, c, d_top)
            # the extra slot is always valid, so no row is fully masked; same weights as self.alignment.attn
            z_mem, attn = _fast.attend(self.alignment.attn, q, slots, slot_valid)
            beta = self.gate(z_short, z_mem)
            z_ctx = gate_mix(beta, z_short, z_mem)
            # s_t: similarity of the current state to the best retrieved memory; 0 when nothing was found
            s_t = torch.where(mem_valid[:, 0].bool(), torch.exp(-d_top[:, 0]), zero)
        else:  # short-term only: z_ctx = z_short, and alpha follows how well the buffer matches now
            beta = torch.ones(B, 1)
            z_ctx = z_short
            s_t = _fast.similarity(z, _fast.expmap0(z_short, c), c)
        v_prior = self.hae.decode_tangent(z_ctx)
        residual, alpha_t = self.injector(v_prior, h_last, s_t)
        return FusionOutput(residual, alpha_t, beta.reshape(-1), s_t, v_prior, z_ctx, z_mem, attn)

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

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        """``ResidualSource``: one memory lookup, ``[B, 1, D_expert]`` to add to ``suffix``."""
        t0 = time.perf_counter()
        B = h.shape[0]
        trace: dict[str, Any] = {"lookup": self._lookups, "variant": self.variant}
        self._lookups += 1
        if self.variant == "vanilla":
            self.traces.append(trace)
            return torch.zeros(B, 1, suffix.shape[-1], dtype=suffix.dtype)
        arrays = self._inference_arrays(h) if B == 1 and not self.config.attends_buffer else None
        if arrays is not None:
            return self._residual_np(h, h_mask, suffix, trace, arrays, t0)
        h_last, z = self.encode_state(h, h_mask)
        if len(self.buffer) and self.buffer._items[-1].shape[0] != B:
            self.buffer.reset()  # a different batch is a different rollout
        self.buffer.push(z)
        z_short = self.buffer.mean()
        t1 = time.perf_counter()
        mem_z = mem_valid = None
        if self.config.attends_buffer:
            mem_z, mem_valid = self.buffer_slots(B, z.shape[-1])
        elif self.config.uses_retrieval:
            found = self.retrieve(z)
            mem_z, mem_valid = found.z, found.valid
            trace.update(ids=found.ids[0] if B == 1 else found.ids,
                         scores=found.scores[0].tolist() if B == 1 else found.scores.tolist(),
                         retrieval=found.traces[0] if B == 1 else found.traces)
        t2 = time.perf_counter()
        out = self.fuse(h_last, z, z_short, mem_z, mem_valid)
        t3 = time.perf_counter()
        row = (lambda x: float(x.detach()[0])) if B == 1 else (lambda x: x.detach().tolist())
        trace.update(s_t=row(out.s_t), alpha_t=row(out.alpha_t), beta=row(out.beta), buffer=len(self.buffer),
                     ms={"encode": 1e3 * (t1 - t0), "retrieve": 1e3 * (t2 - t1), "fuse": 1e3 * (t3 - t2)})
        if out.attention is not None:
            trace["attention"] = out.attention.detach()[0].tolist() if B == 1 else out.attention.detach().tolist()
        self.traces.append(trace)
        return out.residual.to(dtype=suffix.dtype)

    # ------------------------------------------------------------------- one query, no autograd (numpy)
    def _inference_arrays(self, h: torch.Tensor) -> dict[str, Any] | None:
        """The weights for :meth:`_residual_np` as float32 numpy views, or ``None`` where that path does
        not apply and the torch pathway runs: ``fast_inference`` off, autograd on, training mode (dropout),
        autocast, a non-CPU input, non-float32 or non-CPU weights, or a non-default module layout."""
        if (not self.fast_inference or self.training or torch.is_grad_enabled() or h.device.type != "cpu"
                or _autocast_on()):
            return None
        hae_arrays = getattr(self.hae, "inference_arrays", None)
        hae_arrays = hae_arrays() if hae_arrays is not None else None
        if hae_arrays is None:
            return None
        # the modules' own dicts, not attribute lookups (a microsecond a name, on every call)
        mods = self._modules
        try:
            attn = mods["alignment"]._modules["attn"]
            out_p = attn._modules["out_proj"]._parameters
            net = mods["gate"]._modules["net"]
            g0, g2 = net._modules["0"]._parameters, net._modules["2"]._parameters
            a = attn._parameters
            tensors = (a["in_proj_weight"], a["in_proj_bias"], out_p["weight"], out_p["bias"], g0["weight"],
                       g0["bias"], g2["weight"], g2.get("bias"), mods["injector"]._modules["proj"]._parameters["weight"],
                       self._parameters["null_slot"])
        except KeyError:  # modules of another layout: the torch pathway handles them
            return None
        key = (id(hae_arrays), *(None if t is None else t.data_ptr() for t in tensors))
        cached = self._np_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        arrays = None
        layout_ok = (len(net) == 3 and type(net[1]) is nn.GELU and net[1].approximate == "none"
                     and self.injector.proj.bias is None)
        if layout_ok and all(t is not None and t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors):
            names = ("w_in", "b_in", "w_out", "b_out", "gate_w1", "gate_b1", "gate_w2", "gate_b2", "proj", "null")
            # detached views, not copies: an in-place update of the parameters (an optimiser step) shows
            # through; the matrices stay torch tensors for the products (see hae.model.mlp_np)
            arrays = {k: t.detach() for k, t in zip(names, tensors, strict=True)}
            arrays["null"] = arrays["null"].numpy()
            arrays["hae"] = hae_arrays
        self._np_cache = (key, arrays)
        return arrays

    def _residual_np(self, h: torch.Tensor, h_mask: torch.Tensor | None, suffix: torch.Tensor, trace: dict[str, Any],
                     w: dict[str, Any], t0: float) -> torch.Tensor:
        """:meth:`residual` for one query without autograd: the same pathway (encode, buffer, retrieve, slots,
        attention, gate, decode, injection) on float32 numpy vectors, where each of the step's ~100 small
        operations costs about a microsecond instead of a torch call's several. ``tests/test_echo_memory_fast.py``
        checks it against the torch pathway."""
        cfg = self.config
        hw = w["hae"]
        c = hw["c"]
        f32 = np.float32
        h_last_t = pick_last(h, h_mask).float()
        h_last = h_last_t.detach().numpy()[0]
        z = self.hae.encode_np(h_last, hw)  # [n+1]
        if len(self.buffer) and self.buffer._items[-1].shape[0] != 1:
            self.buffer.reset()  # a different batch is a different rollout
        z_short = self.buffer.push_np(z, _fast.np_logmap0(z, c))
        t1 = time.perf_counter()
        q = _fast.np_logmap0(z, c)
        attn_w = None
        if cfg.uses_retrieval:
            retr = self.retriever
            if retr is None:
                raise ValueError(f"variant {cfg.variant!r} has no retriever")
            query = q if self._explicit_retriever is None and cfg.retriever_kind == "euclidean" else z
            vecs, sc, ids, rtrace = self._search_row(retr, torch.from_numpy(query))
            m = len(ids)
            K = cfg.k_ret
            scores = np.zeros(K, dtype=f32)
            scores[:m] = sc
            trace.update(ids=ids, scores=scores.tolist(), retrieval=rtrace)
            t2 = time.perf_counter()
            mem = np.zeros((K, z.shape[0]), dtype=f32)
            mem[:, 0] = 1.0 / c**0.5  # padding slots hold the origin (masked anyway)
            mem[:m] = vecs
            # d_L(z, m_1), d_L(z, m_2), d_L(m_1, m_2) in one call: s_t (Eq. 9), rho and the geodesic (Eq. 6)
            if K >= 2:
                d_top = _fast.np_dist(np.stack([z, z, mem[0]]), mem[[0, 1, 1]], c)
            else:
                d_top = _fast.np_dist(z[None], mem[:1], c)
            slots = np.empty((K + 1, q.shape[0]), dtype=f32)
            slots[:K] = _fast.np_logmap0(mem, c)
            if cfg.synthesis and K >= 2 and m >= 2:
                s1, s2 = (max(float(x), 0.0) for x in np.exp(-d_top[:2]))
                rho = s2 / (s1 + s2) if s1 + s2 > 0 else 0.5  # synthesis_weight
                slots[K] = _fast.np_logmap0(_fast.np_geodesic(mem[0], mem[1], rho, c, float(d_top[2])), c)
            else:
                slots[K] = w["null"]
            valid = np.zeros(K + 1, dtype=bool)
            valid[:m] = True
            valid[K] = True
            z_mem, attn_w = _fast.np_attend(w["w_in"], w["b_in"], w["w_out"], w["b_out"], self.alignment.heads, q,
                                            slots, valid)
            logit = mlp_np(np.concatenate([z_short, z_mem]), w["gate_w1"], w["gate_b1"], w["gate_w2"], w["gate_b2"])
            beta = float(1.0 / (1.0 + np.exp(-logit))[0])  # Eq. (8)
            z_ctx = f32(beta) * z_short + f32(1.0 - beta) * z_mem
            s_t = float(np.exp(-d_top[0])) if m else 0.0
        else:  # short-term only
            t2 = t1
            beta = 1.0
            z_ctx = z_short
            s_t = float(np.exp(-_fast.np_dist(z, _fast.np_expmap0(z_short, c), c)))
        v_prior = self.hae.decode_tangent_np(z_ctx, hw)
        alpha_t = float(f32(self.injector.alpha_0) * f32(min(max(s_t, 0.0), 1.0)))  # App. D.2
        res = torch.mv(w["proj"], torch.from_numpy(f32(alpha_t) * (v_prior - h_last)))  # Eq. (9)
        t3 = time.perf_counter()
        trace.update(s_t=s_t, alpha_t=alpha_t, beta=beta, buffer=len(self.buffer),
                     ms={"encode": 1e3 * (t1 - t0), "retrieve": 1e3 * (t2 - t1), "fuse": 1e3 * (t3 - t2)})
        if attn_w is not None:
            trace["attention"] = attn_w.tolist()
        self.traces.append(trace)
        return res.reshape(1, 1, -1).to(dtype=suffix.dtype)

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
