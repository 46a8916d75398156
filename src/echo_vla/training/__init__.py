"""Training ECHO's memory pathway with the base policy frozen (Sec. 3.4): on the built-in TinyPi0
(``pathway``) and on LeRobot's pi0 / pi0.5 / SmolVLA (``lerobot``, LeRobot imported on first use).
Sits above ``policies``: both trainers drive a policy through its adapter. See docs/fusion.md."""

from echo_vla.training.lerobot import LeRobotPathwayConfig, open_lerobot_dataset, train_lerobot_pathway
from echo_vla.training.pathway import LatentCache, PathwayTrainConfig, train_memory_pathway

__all__ = [
    "LatentCache",
    "LeRobotPathwayConfig",
    "PathwayTrainConfig",
    "open_lerobot_dataset",
    "train_lerobot_pathway",
    "train_memory_pathway",
]
