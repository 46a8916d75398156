"""The two backends of one ECHO control step: batched torch and one-query numpy (Sec. 3.3, 3.4, App. C.2, D.2).

:meth:`EchoMemory.residual <echo_vla.fusion.EchoMemory.residual>` is one pipeline (encode, buffer, retrieve,
slots, attend, gate, decode, inject) written against :class:`StepBackend`:

* :class:`TorchStep` runs the modules themselves on batches, differentiably (training, batches, autocast);
* :class:`NumpyStep` runs the same operations for one query without autograd on float32 numpy vectors, where
  each of the step's ~100 small operations costs about a microsecond instead of a torch call's several (the
  15 Hz control loop). Its weights come from :func:`numpy_step`, the one place that reads them off the
  modules. ``tests/test_echo_memory_fast.py`` checks that both give the same numbers.

Both use the unchecked Lorentz kernels of :mod:`echo_vla.geometry.kernels` on points the pathway made itself.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from echo_vla.fusion.modules import (
    gate_mix,
    match_similarity,
    match_similarity_np,
    synthesis_weight,
    synthesis_weight_np,
)
from echo_vla.geometry import kernels as K

if TYPE_CHECKING:
    from echo_vla.fusion.echo import EchoMemory

Hit = tuple[np.ndarray, np.ndarray, list[str], dict]  # EchoMemory._search_row's (vectors, scores, ids, trace)


class StepBackend(Protocol):
    """The operations of one control step on one kind of array (torch batches or numpy rows)."""

    c: float  # the HAE's curvature magnitude

    def encode(self, h_last: Tensor) -> Any:
        """``z = E(h_last)`` on L^n (App. A.1)."""

    def logmap0(self, z: Any) -> Any:
        """The tangent vector at the origin of ``z`` (the query, App. C.2)."""

    def push(self, buffer: Any, z: Any, q: Any) -> Any:
        """Push ``z`` (``q = log0 z``) into the short-term buffer; returns z_short (Eq. 7)."""

    def queries(self, x: Any) -> list[Tensor]:
        """One search query per row of ``x``."""

    def pad(self, hits: list[Hit], k: int, n1: int) -> tuple[Any, Any, Any]:
        """The hits as ``k`` memory slots of ``n1`` coordinates: ``(points, valid, scores)``, the origin in
        empty slots."""

    def memory_slots(self, z: Any, mem: Any, valid: Any, synthesis: bool) -> tuple[Any, Any, Any]:
        """``(tangent slots [K+1], their validity, s_t)``: log0 of the memories plus the synthesised (Eq. 6) or
        null slot; ``s_t = exp(-d_L(z, m_1))``, 0 without a hit."""

    def match_similarity(self, scores: Any, valid: Any, tau: float) -> Any:
        """s_t from the retrieval's best match (``EchoConfig.match_tau``): ``exp(-d_L(q, m_1) / tau)`` read off
        the retriever's score of its first hit, 0 without a hit."""

    def attend(self, q: Any, slots: Any, valid: Any) -> tuple[Any, Any]:
        """``(z_mem, attention weights)``: the alignment's cross-attention (App. C.2)."""

    def gate(self, z_short: Any, z_mem: Any) -> tuple[Any, Any]:
        """``(beta, z_ctx)`` of Eq. (8)."""

    def short_term(self, z: Any, z_short: Any) -> tuple[Any, Any]:
        """``(beta = 1, s_t)`` without long-term memory: s_t is how well the buffer matches ``z`` now."""

    def decode(self, z_ctx: Any) -> Any:
        """``v_prior = D(z_ctx)`` (App. A.1)."""

    def inject(self, v_prior: Any, h_last: Tensor, s_t: Any) -> tuple[Tensor, Any]:
        """``(proj(alpha_t (v_prior - h_last)) [B, 1, D_expert], alpha_t)`` (Eq. 9, App. D.2)."""


# ------------------------------------------------------------------------------------------------ torch
def attend(attn: nn.MultiheadAttention, query: Tensor, memory: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor]:
    """App. C.2 cross-attention with ``attn``'s parameters: ``(out [B, n], head-averaged weights [B, S])``.

    The same function as ``attn(query[:, None], memory, memory, key_padding_mask=~valid)``, reassociated for
    one query over few slots: instead of projecting every slot to keys and values (2 S matrix-vector
    products), the query is pulled back through W_k (``score_hs = (W_k,h^T q_h) . m_s``) and the values are
    mixed before W_v (``sum_s a_hs W_v,h m_s = W_v,h (sum_s a_hs m_s)``, the weights summing to 1), so each
    projection is applied once. ``q_h . b_k,h`` is the same for every slot of a head and cancels in the
    softmax. Requires the packed in-projection with biases (``nn.MultiheadAttention``'s default layout).
    """
    B, S, n = memory.shape
    H = attn.num_heads
    d = n // H
    w, b = attn.in_proj_weight, attn.in_proj_bias
    qh = torch.nn.functional.linear(query, w[:n], b[:n]) * (d**-0.5)  # [B, n], heads contiguous
    # per head: W_k,h^T q_h, batched over heads: [H, B, d] @ [H, d, n] -> [H, B, n]
    qk = torch.bmm(qh.view(B, H, d).transpose(0, 1), w[n : 2 * n].view(H, d, n))
    scores = torch.bmm(qk.transpose(0, 1), memory.transpose(1, 2))  # [B, H, S]
    if valid is not None:
        scores = scores.masked_fill(~valid.unsqueeze(1), float("-inf"))
    a = torch.softmax(scores, dim=-1)
    mixed = torch.bmm(a, memory)  # [B, H, n]
    # per head: W_v,h (sum_s a_hs m_s): [H, B, n] @ [H, n, d] -> [H, B, d]
    vals = torch.bmm(mixed.transpose(0, 1), w[2 * n :].view(H, d, n).transpose(1, 2))
    out = torch.nn.functional.linear(vals.transpose(0, 1).reshape(B, n) + b[2 * n :], attn.out_proj.weight,
                                     attn.out_proj.bias)
    return out, a.mean(dim=1)


class TorchStep:
    """:class:`StepBackend` on the modules of ``echo``, batched and differentiable."""

    def __init__(self, echo: EchoMemory) -> None:
        self.echo, self.c = echo, echo.c

    def encode(self, h_last: Tensor) -> Tensor:
        return self.echo.hae.encode(h_last)

    def logmap0(self, z: Tensor) -> Tensor:
        return K.logmap0(z.float(), self.c)

    def push(self, buffer: Any, z: Tensor, q: Tensor) -> Tensor:
        buffer.push(z)
        return buffer.mean()

    def queries(self, x: Tensor) -> list[Tensor]:
        return list(x.detach().float())

    def pad(self, hits: list[Hit], k: int, n1: int) -> tuple[Tensor, Tensor, Tensor]:
        B = len(hits)
        out = torch.zeros(B, k, n1)
        out[..., 0] = 1.0 / self.c**0.5  # padding slots hold the origin (masked anyway)
        valid = torch.zeros(B, k, dtype=torch.bool)
        scores = torch.zeros(B, k)
        for b, (vecs, sc, ids, _) in enumerate(hits):
            m = len(ids)
            if m:
                out[b, :m] = torch.from_numpy(vecs)
                scores[b, :m] = torch.from_numpy(sc)
                valid[b, :m] = True
        return out, valid, scores

    def top_dists(self, z: Tensor, mem: Tensor) -> Tensor:
        """``[B, 3]``: d_L(z, m_1), d_L(z, m_2), d_L(m_1, m_2) for the two best hits, in one call (``[B, 1]``
        when K_ret = 1). They give s_t (Eq. 9), rho and the geodesic (Eq. 6); nothing else measures them."""
        if mem.shape[1] < 2:
            return K.dist(z.unsqueeze(1), mem[:, :1], self.c)
        x = torch.cat([z.unsqueeze(1).expand(-1, 2, -1), mem[:, :1]], dim=1)
        y = torch.cat([mem[:, :2], mem[:, 1:2]], dim=1)
        return K.dist(x, y, self.c)

    def memory_slots(self, z: Tensor, mem: Tensor, valid: Tensor, synthesis: bool) -> tuple[Tensor, Tensor, Tensor]:
        c = self.c
        z, mem = z.float(), mem.float()
        d_top = self.top_dists(z, mem)
        B, k, _ = mem.shape
        slots = K.logmap0(mem, c)
        extra = self.echo.null_slot.expand(B, -1)
        if synthesis and k >= 2:
            two = valid[:, 0] & valid[:, 1]
            s_top = torch.exp(-d_top[:, :2])
            rho = synthesis_weight(s_top[:, 0], s_top[:, 1])
            # a row with fewer than two hits keeps the null slot; its (padding) geodesic is computed and dropped
            syn = K.geodesic(mem[:, 0], mem[:, 1], rho, c, d=d_top[:, 2])
            extra = torch.where(two.unsqueeze(-1), K.logmap0(syn, c), extra)
        slots = torch.cat([slots, extra.unsqueeze(1)], dim=1)
        slot_valid = torch.cat([valid.bool(), torch.ones(B, 1, dtype=torch.bool)], dim=1)
        # s_t: similarity of the current state to the best retrieved memory; 0 when nothing was found
        s_t = torch.where(valid[:, 0].bool(), torch.exp(-d_top[:, 0]), torch.zeros(B))
        return slots, slot_valid, s_t

    def match_similarity(self, scores: Tensor, valid: Tensor, tau: float) -> Tensor:
        return torch.where(valid[:, 0].bool(), match_similarity(scores[:, 0], tau), torch.zeros(scores.shape[0]))

    def attend(self, q: Tensor, slots: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        # the extra slot is always valid, so no row is fully masked; same weights as echo.alignment.attn
        return attend(self.echo.alignment.attn, q, slots, valid)

    def gate(self, z_short: Tensor, z_mem: Tensor) -> tuple[Tensor, Tensor]:
        beta = self.echo.gate(z_short, z_mem)
        return beta.reshape(-1), gate_mix(beta, z_short, z_mem)

    def short_term(self, z: Tensor, z_short: Tensor) -> tuple[Tensor, Tensor]:
        c = self.c
        return torch.ones(z.shape[0]), torch.exp(-K.dist(z, K.expmap0(z_short, c), c))

    def decode(self, z_ctx: Tensor) -> Tensor:
        return self.echo.hae.decode_tangent(z_ctx)

    def inject(self, v_prior: Tensor, h_last: Tensor, s_t: Tensor) -> tuple[Tensor, Tensor]:
        return self.echo.injector(v_prior, h_last, s_t)


# ------------------------------------------------------------------------------------------------ numpy
def np_softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def np_attend(w_in: Tensor, b_in: Tensor, w_out: Tensor, b_out: Tensor, heads: int, query: np.ndarray,
              memory: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`attend` for one query ``[n]`` over ``memory [S, n]`` (``valid [S]`` bool) with the packed
    in-projection ``w_in [3n, n]``, ``b_in [3n]`` and the out-projection: ``(out [n], head-averaged weights
    [S])``, the same reassociation (W_k pulled back onto the query, slots mixed before W_v).

    The products with the weight matrices run in torch (its thread pool; see ``hae.model.mlp_np``), the
    ``[H, S]`` scores and the softmax in numpy.
    """
    S, n = memory.shape
    H = heads
    d = n // H
    qh = torch.addmv(b_in[:n], w_in[:n], torch.from_numpy(query)) * (d**-0.5)  # [n], heads contiguous
    qk = torch.bmm(qh.view(H, 1, d), w_in[n : 2 * n].view(H, d, n)).view(H, n).numpy()
    scores = qk @ memory.T  # [H, S]
    if not valid.all():
        scores = np.where(valid[None], scores, np.float32(-np.inf))
    a = np_softmax(scores)
    mixed = torch.from_numpy(a @ memory)  # [H, n]
    vals = torch.bmm(w_in[2 * n :].view(H, d, n), mixed.view(H, n, 1)).view(n)
    out = torch.addmv(b_out, w_out, vals + b_in[2 * n :])
    return out.numpy(), a.mean(axis=0)


class NumpyStep:
    """:class:`StepBackend` for one query without autograd: float32 numpy rows (``z [n+1]``, slots ``[K+1, n]``),
    python floats for beta, s_t and alpha_t. Built by :func:`numpy_step`."""

    def __init__(self, hae: nn.Module, hae_arrays: dict[str, Any], w: dict[str, Any], heads: int,
                 alpha_0: float) -> None:
        self.hae, self.hw, self.w, self.heads, self.alpha_0 = hae, hae_arrays, w, heads, alpha_0
        self.c = hae_arrays["c"]

    def encode(self, h_last: Tensor) -> np.ndarray:
        return self.hae.encode_np(h_last.detach().numpy()[0], self.hw)

    def logmap0(self, z: np.ndarray) -> np.ndarray:
        return K.np_logmap0(z, self.c)

    def push(self, buffer: Any, z: np.ndarray, q: np.ndarray) -> np.ndarray:
        return buffer.push_np(z, q)

    def queries(self, x: np.ndarray) -> list[Tensor]:
        return [torch.from_numpy(x)]

    def pad(self, hits: list[Hit], k: int, n1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ((vecs, sc, ids, _),) = hits
        m = len(ids)
        mem = np.zeros((k, n1), dtype=np.float32)
        mem[:, 0] = 1.0 / self.c**0.5  # padding slots hold the origin (masked anyway)
        mem[:m] = vecs
        scores = np.zeros(k, dtype=np.float32)
        scores[:m] = sc
        valid = np.zeros(k, dtype=bool)
        valid[:m] = True
        return mem, valid, scores

    def memory_slots(self, z: np.ndarray, mem: np.ndarray, valid: np.ndarray,
                     synthesis: bool) -> tuple[np.ndarray, np.ndarray, float]:
        c = self.c
        k = mem.shape[0]
        # d_L(z, m_1), d_L(z, m_2), d_L(m_1, m_2) in one call: s_t (Eq. 9), rho and the geodesic (Eq. 6)
        if k >= 2:
            d_top = K.np_dist(np.stack([z, z, mem[0]]), mem[[0, 1, 1]], c)
        else:
            d_top = K.np_dist(z[None], mem[:1], c)
        slots = np.empty((k + 1, mem.shape[1] - 1), dtype=np.float32)
        slots[:k] = K.np_logmap0(mem, c)
        if synthesis and k >= 2 and valid[1]:
            s1, s2 = np.exp(-d_top[:2])
            rho = synthesis_weight_np(float(s1), float(s2))
            slots[k] = K.np_logmap0(K.np_geodesic(mem[0], mem[1], rho, c, float(d_top[2])), c)
        else:
            slots[k] = self.w["null"]
        slot_valid = np.append(valid, True)
        return slots, slot_valid, float(np.exp(-d_top[0])) if valid[0] else 0.0

    def match_similarity(self, scores: np.ndarray, valid: np.ndarray, tau: float) -> float:
        return match_similarity_np(float(scores[0]), tau) if valid[0] else 0.0

    def attend(self, q: np.ndarray, slots: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = self.w
        return np_attend(w["w_in"], w["b_in"], w["w_out"], w["b_out"], self.heads, q, slots, valid)

    def gate(self, z_short: np.ndarray, z_mem: np.ndarray) -> tuple[float, np.ndarray]:
        w1, b1, w2, b2 = self.w["gate"]
        x = torch.from_numpy(np.concatenate([z_short, z_mem]))
        logit = torch.addmv(b2, w2, torch.nn.functional.gelu(torch.addmv(b1, w1, x))).numpy()  # FusionGate.net
        beta = float(1.0 / (1.0 + np.exp(-logit))[0])  # Eq. (8)
        return beta, np.float32(beta) * z_short + np.float32(1.0 - beta) * z_mem

    def short_term(self, z: np.ndarray, z_short: np.ndarray) -> tuple[float, float]:
        c = self.c
        return 1.0, float(np.exp(-K.np_dist(z, K.np_expmap0(z_short, c), c)))

    def decode(self, z_ctx: np.ndarray) -> np.ndarray:
        return self.hae.decode_tangent_np(z_ctx, self.hw)

    def inject(self, v_prior: np.ndarray, h_last: Tensor, s_t: float) -> tuple[Tensor, float]:
        f32 = np.float32
        alpha_t = float(f32(self.alpha_0) * f32(min(max(s_t, 0.0), 1.0)))  # injection_strength (App. D.2)
        diff = f32(alpha_t) * (v_prior - h_last.detach().numpy()[0])
        return torch.mv(self.w["proj"], torch.from_numpy(diff)).reshape(1, 1, -1), alpha_t


def numpy_step(echo: EchoMemory) -> NumpyStep | None:
    """The numpy backend for ``echo``'s current weights, or ``None`` where it does not apply (non-float32 or
    non-CPU weights, a module layout other than the default one, an HAE without ``inference_arrays``).

    The weights are detached views, not copies (an in-place update of the parameters, as an optimiser step
    or ``load_state_dict`` does, shows through); the matrices stay torch tensors for the products (see
    ``hae.model.mlp_np``). Cached on ``echo``, rebuilt when a parameter is replaced or the HAE's arrays change.
    """
    hae_arrays = getattr(echo.hae, "inference_arrays", None)
    hae_arrays = hae_arrays() if hae_arrays is not None else None
    if hae_arrays is None:
        return None
    try:
        attn, net, proj = echo.alignment.attn, echo.gate.net, echo.injector.proj
        tensors = (attn.in_proj_weight, attn.in_proj_bias, attn.out_proj.weight, attn.out_proj.bias, net[0].weight,
                   net[0].bias, net[2].weight, net[2].bias, proj.weight, echo.null_slot)
    except (AttributeError, IndexError, TypeError):  # modules of another layout: the torch backend handles them
        return None
    key = (id(hae_arrays), *(None if t is None else t.data_ptr() for t in tensors))
    cached = echo._np_cache
    if cached is not None and cached[0] == key:
        return cached[1]
    step = None
    layout_ok = len(net) == 3 and type(net[1]) is nn.GELU and net[1].approximate == "none" and proj.bias is None
    if layout_ok and all(t is not None and t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors):
        w_in, b_in, w_out, b_out, g_w1, g_b1, g_w2, g_b2, w_proj, null = (t.detach() for t in tensors)
        w = {"w_in": w_in, "b_in": b_in, "w_out": w_out, "b_out": b_out, "gate": (g_w1, g_b1, g_w2, g_b2),
             "proj": w_proj, "null": null.numpy()}
        step = NumpyStep(echo.hae, hae_arrays, w, echo.alignment.heads, echo.injector.alpha_0)
    echo._np_cache = (key, step)
    return step
