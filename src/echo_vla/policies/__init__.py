"""Policies ECHO attaches to: the adapter protocol, the built-in TinyPi0, and (optionally) LeRobot's.

``policies.lerobot`` is imported on demand only (it needs LeRobot, Python >= 3.12).
"""

from echo_vla.policies.base import BackboneAdapter, ResidualSource
from echo_vla.policies.text import MiniLMEncoder, TextEncoder, default_text_encoder
from echo_vla.policies.tiny_pi0 import (
    ChunkDataset,
    PolicyTrainConfig,
    TinyPi0,
    TinyPi0Adapter,
    TinyPi0Config,
    TinyPi0Controller,
    attach_echo,
    train_policy,
)

__all__ = [
    "BackboneAdapter",
    "ChunkDataset",
    "MiniLMEncoder",
    "PolicyTrainConfig",
    "ResidualSource",
    "TextEncoder",
    "TinyPi0",
    "TinyPi0Adapter",
    "TinyPi0Config",
    "TinyPi0Controller",
    "attach_echo",
    "default_text_encoder",
    "train_policy",
]
