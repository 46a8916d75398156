"""TinyPi0: a small flow-matching policy with pi0's structure and method names, trainable on a CPU.

Like pi0 (Black et al., 2024) it has two parts:

* a **prefix** encoder over ``[state, image features..., instruction tokens...]`` whose output goes through a
  final norm and comes with a padding mask: the task-conditioned hidden states ``h [B, L, D]`` ECHO reads;
* an **action expert** over the suffix tokens ``[state, noisy action chunk]`` (``[B, 1+H, D_expert]``) with the
  flow-matching timestep fused into the action tokens by pi0's ``action_time_mlp``; it attends to the prefix
  hidden states (cross-attention here, where pi0 shares attention layers with the VLM).

ECHO attaches through :class:`TinyPi0Adapter`, which hooks ``embed_prefix`` (capture ``h``) and
``embed_suffix`` (add the residual) on the instance only; ``detach`` removes the hooks.

The package splits the way LeRobot splits a policy: :mod:`.configuration` (``TinyPi0Config``),
:mod:`.modeling` (``TinyPi0``, its flow-matching math and checkpoint format), :mod:`.adapter` (the ECHO
hooks), :mod:`.training` (behaviour cloning) and :mod:`.controller` (closed-loop control).
"""

from .adapter import TinyPi0Adapter, attach_echo
from .configuration import TinyPi0Config
from .controller import TinyPi0Controller
from .modeling import (
    FORMAT_VERSION,
    TinyPi0,
    flow_matching_target,
    sample_flow_time,
    sinusoidal_time_embedding,
)
from .training import (
    ChunkDataset,
    InstructionTable,
    PolicyTrainConfig,
    evaluate_flow_loss,
    split_episodes,
    train_policy,
)

__all__ = [
    "FORMAT_VERSION",
    "ChunkDataset",
    "InstructionTable",
    "PolicyTrainConfig",
    "TinyPi0",
    "TinyPi0Adapter",
    "TinyPi0Config",
    "TinyPi0Controller",
    "attach_echo",
    "evaluate_flow_loss",
    "flow_matching_target",
    "sample_flow_time",
    "sinusoidal_time_embedding",
    "split_episodes",
    "train_policy",
]
