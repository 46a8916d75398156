"""Tiny random LeRobot pi0 / pi0.5 / SmolVLA policies, built offline, for tests and for trying the adapters.

They are the real LeRobot 0.6.1 classes (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``) with their real
code paths, only narrow: a 2-layer Gemma (width 64) and expert (width 32) with a 1-layer SigLIP for
pi0/pi0.5; a 2-layer SmolVLM (width 64) for SmolVLA. Nothing is downloaded:

* pi0/pi0.5 fix their Gemma sizes by variant name (``gemma_2b``/``gemma_300m``) and PaliGemma's SigLIP and
  vocabulary inside their constructor, so :func:`tiny_backbones` swaps, for the duration of a ``with``
  block, the three names the constructor looks up in ``modeling_pi0``/``modeling_pi05`` for ones that
  build narrow modules, and points the PaliGemma tokenizer step of their processors at a local tokenizer.
  Build *and* reload (``from_pretrained``) a tiny pi0/pi0.5 inside that block.
* SmolVLA reads its VLM config and processor from ``config.vlm_model_name``, which may be a folder:
  :func:`write_tiny_smolvlm` writes a tiny SmolVLM config and processor there.

The tokenizer is a word-level ``tokenizers`` model over a small vocabulary (task words, digits 0-255 for
pi0.5's discretised state, punctuation, SmolVLM's special tokens), saved as a ``PreTrainedTokenizerFast``.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from echo_vla.policies.lerobot import SUPPORTED_TYPES, require_lerobot

_SPECIALS = (
    "<pad>",
    "<unk>",
    "<|im_start|>",
    "<end_of_utterance>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
    "<video>",
    "<bos>",
    "<eos>",
)
_WORDS = (
    "pick up the a an red green blue block cube bowl plate place put it in on into and then open close "
    "drawer door push button move to left right top bottom task state action of turn stove pot "
    "mug basket"
).split()
_PUNCT = (",", ".", ":", ";", "\n", "?", "!", "-", "_", "/")


@dataclass
class TinySpec:
    """Sizes of a tiny policy: small enough to build and run on a CPU in well under a second."""

    state_dim: int = 3
    action_dim: int = 2
    chunk_size: int = 4
    num_steps: int = 3  # denoising steps
    image_size: int = 32
    cameras: Sequence[str] = field(default_factory=lambda: ("observation.images.front",))
    max_state_dim: int = 8
    max_action_dim: int = 8
    tokenizer_max_length: int = 12
    vlm_width: int = 64
    expert_width: int = 32
    depth: int = 2


def build_tiny_tokenizer(folder: str | Path) -> Path:
    """Write a word-level tokenizer (with SmolVLM's special tokens) to ``folder``; returns the folder."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    folder = Path(folder)
    vocab: dict[str, int] = {}
    for token in (*_SPECIALS, *_WORDS, *_PUNCT, *(str(i) for i in range(256))):
        vocab.setdefault(token, len(vocab))
    model = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    model.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=model,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<bos>",
        eos_token="<eos>",
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "image_token": "<image>",
            "global_image_token": "<global-img>",
            "end_of_utterance_token": "<end_of_utterance>",
            "video_token": "<video>",
        },
    )
    tokenizer.save_pretrained(folder)
    return folder


def _vocab_size(tokenizer_folder: Path) -> int:
    from transformers import AutoTokenizer

    return len(AutoTokenizer.from_pretrained(str(tokenizer_folder)))


def write_tiny_smolvlm(folder: str | Path, spec: TinySpec | None = None) -> Path:
    """Write a tiny SmolVLM config and processor (tokenizer, image and video processors) to ``folder``."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    spec = spec or TinySpec()
    folder = build_tiny_tokenizer(folder)
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(folder))
    patch = spec.image_size // 2
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=1,
    )
    processor.save_pretrained(folder)
    heads = 4
    SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": spec.vlm_width,
            "intermediate_size": 2 * spec.vlm_width,
            "num_hidden_layers": spec.depth,
            "num_attention_heads": heads,
            "num_key_value_heads": 2,
            "head_dim": spec.vlm_width // heads,
            "vocab_size": len(tokenizer),
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": spec.image_size,
            "patch_size": patch,
        },
        scale_factor=2,
        image_token_id=tokenizer.convert_tokens_to_ids("<image>"),
    ).save_pretrained(folder)
    return folder


@contextlib.contextmanager
def tiny_backbones(
    policy_type: str, tokenizer_folder: str | Path, spec: TinySpec | None = None
) -> Iterator[None]:
    """While active, LeRobot's pi0 / pi0.5 constructors build narrow Gemma/SigLIP modules and their
    processors use the local tokenizer. A no-op for SmolVLA (it needs no patching)."""
    if policy_type not in SUPPORTED_TYPES:
        raise ValueError(f"unknown policy type {policy_type!r}; expected one of {SUPPORTED_TYPES}")
    if policy_type == "smolvla":
        yield
        return
    require_lerobot()
    from unittest import mock

    spec = spec or TinySpec()
    modeling = importlib.import_module(f"lerobot.policies.{policy_type}.modeling_{policy_type}")
    processing = importlib.import_module(f"lerobot.policies.{policy_type}.processor_{policy_type}")
    vocab = _vocab_size(Path(tokenizer_folder))
    real_vlm, real_expert = modeling.PaliGemmaForConditionalGenerationWithPiGemma, modeling.PiGemmaForCausalLM
    real_tokenizer_step = processing.TokenizerProcessorStep

    def gemma_config(variant: str) -> Any:
        # num_heads stays 8: LeRobot's joint attention reshapes with a literal 8 heads.
        width = spec.vlm_width if variant == "gemma_2b" else spec.expert_width
        return modeling.GemmaConfig(
            width=width, depth=spec.depth, mlp_dim=2 * width, num_heads=8, num_kv_heads=1, head_dim=8
        )

    def vlm(config: Any) -> Any:
        vision = config.vision_config
        vision.hidden_size, vision.intermediate_size = 32, 64
        vision.num_hidden_layers, vision.num_attention_heads = 1, 2
        vision.patch_size = spec.image_size // 2
        vision.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = vocab
        config.image_token_index = vocab - 1
        return real_vlm(config)

    def expert(config: Any) -> Any:
        config.vocab_size = vocab
        return real_expert(config)

    tokenizer_step = functools.partial(_local_tokenizer_step, real_tokenizer_step, str(tokenizer_folder))
    with (
        mock.patch.object(modeling, "get_gemma_config", gemma_config),
        mock.patch.object(modeling, "PaliGemmaForConditionalGenerationWithPiGemma", vlm),
        mock.patch.object(modeling, "PiGemmaForCausalLM", expert),
        mock.patch.object(processing, "TokenizerProcessorStep", tokenizer_step),
    ):
        yield


def _local_tokenizer_step(real: Any, folder: str, *args: Any, **kwargs: Any) -> Any:
    kwargs["tokenizer_name"] = folder
    return real(*args, **kwargs)


def tiny_config(policy_type: str, folder: str | Path, spec: TinySpec | None = None) -> Any:
    """A LeRobot config for a tiny policy of ``policy_type`` (SmolVLA's VLM files are written to ``folder``)."""
    require_lerobot()
    from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig

    spec = spec or TinySpec()
    features_in = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(spec.state_dim,))}
    for cam in spec.cameras:
        features_in[cam] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, spec.image_size, spec.image_size))
    common: dict[str, Any] = {
        "input_features": features_in,
        "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,))},
        "chunk_size": spec.chunk_size,
        "n_action_steps": spec.chunk_size,
        "max_state_dim": spec.max_state_dim,
        "max_action_dim": spec.max_action_dim,
        "tokenizer_max_length": spec.tokenizer_max_length,
        "device": "cpu",
        "push_to_hub": False,
    }
    cls = PreTrainedConfig.get_choice_class(policy_type)
    if policy_type == "smolvla":
        vlm = write_tiny_smolvlm(Path(folder), spec)
        return cls(
            **common,
            vlm_model_name=str(vlm),
            load_vlm_weights=False,
            num_steps=spec.num_steps,
            resize_imgs_with_padding=(spec.image_size, spec.image_size),
        )
    return cls(
        **common, image_resolution=(spec.image_size, spec.image_size), num_inference_steps=spec.num_steps
    )


@dataclass
class TinyPolicy:
    """A tiny policy with its processors and the folder holding its tokenizer / VLM files."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    folder: Path
    spec: TinySpec


def build_tiny_policy(
    policy_type: str, folder: str | Path, *, spec: TinySpec | None = None, seed: int = 0
) -> TinyPolicy:
    """Build a random tiny LeRobot policy and its pre/post-processors (identity normalisation stats)."""
    require_lerobot()
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    spec = spec or TinySpec()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = tiny_config(policy_type, folder, spec)
    tokenizer_folder = folder if policy_type == "smolvla" else build_tiny_tokenizer(folder)
    stats = {"observation.state": _identity_stats(spec.state_dim), "action": _identity_stats(spec.action_dim)}
    torch.manual_seed(seed)
    with tiny_backbones(policy_type, tokenizer_folder, spec):
        policy = get_policy_class(policy_type)(config)
        preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=stats)
    policy.eval()
    return TinyPolicy(policy, preprocessor, postprocessor, folder, spec)


def _identity_stats(dim: int) -> dict[str, torch.Tensor]:
    """Statistics under which every normalisation mode LeRobot uses (mean/std, min/max, quantiles) maps
    [-1, 1] to itself or to a fixed affine image of it."""
    zeros, ones = torch.zeros(dim), torch.ones(dim)
    return {
        "mean": zeros,
        "std": ones,
        "min": -ones,
        "max": ones,
        "q01": -ones,
        "q99": ones,
        "q10": -ones,
        "q90": ones,
    }


def tiny_batch(
    tiny: TinyPolicy,
    batch_size: int = 2,
    *,
    seed: int = 0,
    lengths: Sequence[int] | None = None,
    with_actions: bool = False,
) -> dict[str, torch.Tensor]:
    """A model-ready batch (already tokenised: ``observation.language.tokens`` / ``attention_mask``).

    ``lengths`` gives each row's number of valid language tokens (the rest is right padding); by default
    the rows have different lengths so that padding is exercised.
    """
    spec = tiny.spec
    g = torch.Generator().manual_seed(seed)
    max_len = spec.tokenizer_max_length
    lengths = list(lengths) if lengths is not None else [max(1, max_len - 3 * i) for i in range(batch_size)]
    if len(lengths) != batch_size or not all(1 <= n <= max_len for n in lengths):
        raise ValueError(f"lengths must be {batch_size} values in [1, {max_len}], got {lengths}")
    mask = torch.arange(max_len)[None, :] < torch.tensor(lengths)[:, None]
    tokens = torch.randint(len(_SPECIALS), len(_SPECIALS) + len(_WORDS), (batch_size, max_len), generator=g)
    tokens = torch.where(mask, tokens, torch.zeros_like(tokens))  # pad id 0
    batch: dict[str, torch.Tensor] = {
        "observation.state": torch.randn(batch_size, spec.state_dim, generator=g),
        "observation.language.tokens": tokens,
        "observation.language.attention_mask": mask,
    }
    for cam in spec.cameras:
        batch[cam] = torch.rand(batch_size, 3, spec.image_size, spec.image_size, generator=g)
    if with_actions:
        batch["action"] = torch.randn(batch_size, spec.chunk_size, spec.action_dim, generator=g)
    return batch
