"""ECHO's configuration; every ablation of Table 3 is one value of ``variant``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

# Table 3, in the paper's order.
VARIANTS = ("vanilla", "short_term", "flat_knn", "hyperbolic_knn", "cone_tree", "echo")

LOOKAHEAD_MODES = ("none", "outcome")  # EchoConfig.lookahead
QUERY_MODES = ("current", "episode_start")  # EchoConfig.query

# variant -> which retriever it searches the memory bank with
RETRIEVER_OF = {"flat_knn": "euclidean", "hyperbolic_knn": "hyperbolic", "cone_tree": "cone_tree", "echo": "cone_tree"}


@dataclass
class EchoConfig:
    """Settings of :class:`~echo_vla.fusion.EchoMemory` (paper defaults where the paper gives one).

    ``variant``:
      * ``vanilla``: ECHO off; the residual is exactly zero.
      * ``short_term``: z_ctx = z_short (Eq. 7) only; no long-term memory.
      * ``flat_knn``: memories retrieved by Euclidean kNN on their tangent vectors log0(z).
      * ``hyperbolic_knn``: exact Lorentz-distance kNN.
      * ``cone_tree``: hierarchical beam search in the entailment-cone tree; episodes are committed but the
        tree is not consolidated.
      * ``echo``: cone tree + background consolidation (full ECHO).
    All retrieval variants share the gate, the alignment, the short-term buffer and the injector, as in the
    paper's ablation protocol.
    """

    variant: str = "echo"
    k_ret: int = 4  # retrieved memories (K_ret); the paper does not state a value
    beam_width: int = 3  # App. C.1
    # scan only this many of the beam's collected leaves, the nearest by the beam's key (memory.beam.select_leaves);
    # None scans them all, as App. C.1 (a wide beam with a budget scans fewer entries for a recall, docs/memory.md)
    max_leaves: int | None = None
    # how the cone-tree beam ranks a node's children: "distance" (Lorentz distance to the child's centroid) or
    # the paper's "phi" (exterior angle, contained children first, App. C.1). Distance is the default: on the
    # memory-matters benchmark phi found a memory of the query's own configuration in 35% of lookups (top-1)
    # and distance in 92%, exact kNN in 95% (docs/eval.md "Memory that matters")
    rank: str = "distance"
    # which memory a match reads: "none" the matched sub-goal memory itself (the paper), "outcome" the last
    # sub-goal memory of the matched episode (memory.OutcomeRetriever; a departure, docs/architecture.md)
    lookahead: str = "none"
    # which latent state queries the long-term memory: "current" z_t (the paper), or "episode_start" z_1, the
    # episode's first looked-up state (the scene as the task was given: compared with the bank's "start"
    # memories, eval.pipeline.memory_entries(start=True)); a departure, docs/architecture.md
    query: str = "current"
    # s_t (Eq. 9, App. D.2) from the retrieval's match with a temperature: None, the paper's exp(-d_L(z_t, m_1))
    # with m_1 the first memory slot (with lookahead="outcome" that is the outcome memory); tau,
    # exp(-d_L(q, m) / tau) with q the vector that asked (z_1 for query="episode_start") and m the memory it
    # matched (fusion.modules.match_similarity): a small tau injects only when the scene is one the memory has
    # seen, and nothing when the best match is another scene; a departure, docs/architecture.md
    match_tau: float | None = None
    alpha_0: float = 0.03  # App. D.2
    synthesis: bool = True  # one synthesised slot (Eq. 6); a learned null slot when off
    latent_dim: int = 512  # n (App. A.2); must match the HAE
    heads: int = 8  # App. C.2 (d_k = 64)
    gate_hidden: int = 256
    short_term_len: int = 64  # buffer bound, in action chunks
    consolidate_on_end: bool | None = None  # None: only the echo variant consolidates after an episode
    exclude_same_episode: bool = False  # never retrieve memories recorded in the current episode
    # short_term only: attend over the last k_ret buffer states with the same alignment, gate and proj as the
    # retrieval variants (an equal-capacity pathway without long-term memory); False: Table 3's z_ctx = z_short
    short_term_attention: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown ECHO variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.k_ret < 1:
            raise ValueError(f"k_ret must be >= 1, got {self.k_ret}")
        if self.beam_width < 1:
            raise ValueError(f"beam_width must be >= 1, got {self.beam_width}")
        if self.max_leaves is not None and self.max_leaves < 1:
            raise ValueError(f"max_leaves must be >= 1 or None, got {self.max_leaves}")
        if self.rank not in ("phi", "distance"):
            raise ValueError(f"rank must be 'phi' or 'distance', got {self.rank!r}")
        if self.lookahead not in LOOKAHEAD_MODES:
            raise ValueError(f"lookahead must be one of {', '.join(LOOKAHEAD_MODES)}, got {self.lookahead!r}")
        if self.query not in QUERY_MODES:
            raise ValueError(f"query must be one of {', '.join(QUERY_MODES)}, got {self.query!r}")
        if self.match_tau is not None:
            if not self.match_tau > 0:
                raise ValueError(f"match_tau must be > 0 (or None for the paper's s_t), got {self.match_tau}")
            if self.retriever_kind == "euclidean":
                raise ValueError("match_tau reads the retriever's score as exp(-d_L); the flat_knn variant's "
                                 "Euclidean retriever scores otherwise: leave match_tau unset for it")
        if not 0.0 <= self.alpha_0 <= 1.0:
            raise ValueError(f"alpha_0 must be in [0, 1], got {self.alpha_0}")
        if self.latent_dim % self.heads:
            raise ValueError(f"latent_dim {self.latent_dim} must be divisible by heads {self.heads}")
        if self.short_term_len < 1 or self.gate_hidden < 1:
            raise ValueError("short_term_len and gate_hidden must be >= 1")

    @property
    def uses_retrieval(self) -> bool:
        return self.variant in RETRIEVER_OF

    @property
    def attends_buffer(self) -> bool:
        """The equal-capacity short-term control: buffer states fill the memory slots."""
        return self.variant == "short_term" and self.short_term_attention

    @property
    def uses_short_term(self) -> bool:
        return self.variant != "vanilla"

    @property
    def retriever_kind(self) -> str | None:
        return RETRIEVER_OF.get(self.variant)

    @property
    def consolidates(self) -> bool:
        return self.variant == "echo" if self.consolidate_on_end is None else bool(self.consolidate_on_end)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EchoConfig:
        # a pathway saved before ``rank`` existed searched with the paper's phi ranking
        data = {"rank": "phi", **data}
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown EchoConfig keys: {sorted(unknown)}")
        return cls(**data)
