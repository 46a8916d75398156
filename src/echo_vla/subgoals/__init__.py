"""Sub-goal planning, transition detection and the global consistency check (Sec. 3.4, App. D.1)."""

from __future__ import annotations

from .base import SubgoalJudge, SubgoalTracker, gate_episode
from .gripper import GripperConfig, GripperEventJudge, gripper_width, speed_minima
from .oracle import OracleJudge
from .vlm import PLAN_SCHEMA, TRANSITION_SCHEMA, VERIFY_SCHEMA, VLMConfig, VLMJudge, encode_png, schema_errors

__all__ = [
    "SubgoalJudge", "SubgoalTracker", "gate_episode", "OracleJudge", "GripperEventJudge", "GripperConfig",
    "gripper_width", "speed_minima", "VLMJudge", "VLMConfig", "PLAN_SCHEMA", "TRANSITION_SCHEMA",
    "VERIFY_SCHEMA", "encode_png", "schema_errors",
]
