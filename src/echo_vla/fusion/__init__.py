"""Fusion and injection (Sec. 3.3 "Memory alignment", Sec. 3.4, App. C.2, D.2) and the ``EchoMemory``
orchestrator. See docs/fusion.md."""

from echo_vla.fusion.config import RETRIEVER_OF, VARIANTS, EchoConfig
from echo_vla.fusion.echo import (
    EchoMemory,
    FusionOutput,
    Retrieved,
    pick_last,
    short_term_means,
    short_term_slots,
)
from echo_vla.fusion.modules import (
    FusionGate,
    MemoryAlignment,
    ResidualInjector,
    ShortTermBuffer,
    gate_mix,
    injection_strength,
    prior_difference,
    synthesis_weight,
    tangent_mean,
)

__all__ = [
    "RETRIEVER_OF",
    "VARIANTS",
    "EchoConfig",
    "EchoMemory",
    "FusionGate",
    "FusionOutput",
    "MemoryAlignment",
    "ResidualInjector",
    "Retrieved",
    "ShortTermBuffer",
    "gate_mix",
    "injection_strength",
    "pick_last",
    "prior_difference",
    "short_term_means",
    "short_term_slots",
    "synthesis_weight",
    "tangent_mean",
]

