"""Action-chunk latency of LeRobot pi0 and SmolVLA with and without ECHO (every variant), and peak GPU memory.

Random weights, built from LeRobot 0.6.1 configs of the real sizes (``--size full``: pi0 = PaliGemma
gemma_2b + gemma_300m expert with SigLIP; SmolVLA = a SmolVLM2-500M-sized VLM truncated to 16 layers), so
nothing is downloaded: the tokenizer is the local word-level one of ``echo_vla.policies.lerobot_tiny``
(the token ids differ from the real tokenizer's, the compute does not). ECHO searches a cone tree of
``--memories`` entries (hierarchical synthetic hidden states encoded by a random HAE, latent 512 at full size).
``--size tiny`` runs the same code on the tiny policies (the CPU dry run). Writes ``--out`` as JSON.

    python benchmarks/gpu_check.py --device cuda --size full --memories 100000   # scripts/gpu_check.sh
    python benchmarks/gpu_check.py --device cpu --size tiny --memories 2000      # gpu_check.sh --dry-run
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

KINDS = ("pi0", "smolvla")


def _features(image: int) -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,))}
    for cam in ("observation.images.image", "observation.images.image2"):
        inputs[cam] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image, image))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}


def _write_smolvlm_500m(folder: Path) -> Path:
    """A SmolVLM2-500M-sized config (text 960 x 32 layers, SigLIP 768 x 12 at 512 px) with the local tokenizer."""
    from transformers import AutoTokenizer, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    from echo_vla.policies.lerobot_tiny import build_tiny_tokenizer

    build_tiny_tokenizer(folder)
    tok = AutoTokenizer.from_pretrained(str(folder))
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(), tokenizer=tok, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=64).save_pretrained(folder)
    SmolVLMConfig(
        text_config={"model_type": "llama", "hidden_size": 960, "intermediate_size": 2560, "num_hidden_layers": 32,
                     "num_attention_heads": 15, "num_key_value_heads": 5, "head_dim": 64, "vocab_size": 49280,
                     "rope_theta": 100000.0},
        vision_config={"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12,
                       "num_attention_heads": 12, "image_size": 512, "patch_size": 16},
        scale_factor=4, image_token_id=tok.convert_tokens_to_ids("<image>"),
    ).save_pretrained(folder)
    return folder


def build_policy(kind: str, size: str, device: str, folder: Path) -> Any:
    """``(policy, preprocessor)`` of ``kind`` at ``size``, random weights, on ``device``."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from echo_vla.policies.lerobot_tiny import TinySpec, build_tiny_policy, build_tiny_tokenizer

    stats = {k: {"mean": torch.zeros(d), "std": torch.ones(d), "min": -torch.ones(d), "max": torch.ones(d),
                 "q01": -torch.ones(d), "q99": torch.ones(d)} for k, d in (("observation.state", 8), ("action", 7))}
    if size == "tiny":
        spec = TinySpec(state_dim=8, action_dim=7, cameras=("observation.images.image", "observation.images.image2"))
        tiny = build_tiny_policy(kind, folder, spec=spec)
        return tiny.policy.to(device), tiny.preprocessor
    inputs, outputs = _features(224)
    cls = PreTrainedConfig.get_choice_class(kind)
    if kind == "smolvla":
        config = cls(input_features=inputs, output_features=outputs, device=device, push_to_hub=False,
                     vlm_model_name=str(_write_smolvlm_500m(folder)), load_vlm_weights=False)
        policy = get_policy_class(kind)(config)
        pre, _ = make_pre_post_processors(config, dataset_stats=stats)
        return policy.to(device), pre
    import contextlib
    from unittest import mock

    processing = __import__(f"lerobot.policies.{kind}.processor_{kind}", fromlist=["TokenizerProcessorStep"])
    real_step = processing.TokenizerProcessorStep
    tok = str(build_tiny_tokenizer(folder))

    def local_step(*args: Any, **kwargs: Any) -> Any:
        kwargs["tokenizer_name"] = tok  # the real PaliGemma tokenizer is gated and would be downloaded
        return real_step(*args, **kwargs)

    config = cls(input_features=inputs, output_features=outputs, device=device, push_to_hub=False)
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(processing, "TokenizerProcessorStep", local_step))
        policy = get_policy_class(kind)(config)
        pre, _ = make_pre_post_processors(config, dataset_stats=stats)
    return policy.to(device), pre


def build_memory(width: int, latent: int, n: int, seed: int = 0) -> tuple[Any, Any]:
    """A random HAE (in_dim = the policy's D) and a cone tree of ``n`` encoded hierarchical states."""
    from echo_vla.hae import HyperbolicAutoencoder
    from echo_vla.memory import ConeTree, EntryTable

    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((64, width)).astype(np.float32)
    h = centres[rng.integers(64, size=n)] + 0.3 * rng.standard_normal((n, width)).astype(np.float32)
    torch.manual_seed(seed)
    hae = HyperbolicAutoencoder(width, latent_dim=latent, hidden_dim=2 * latent, dropout=0.0).eval()
    with torch.no_grad():
        z = torch.cat([hae.encode(torch.from_numpy(h[i: i + 4096])) for i in range(0, n, 4096)]).numpy()
    return hae, ConeTree.build(EntryTable.from_arrays(z))


def time_chunks(policy: Any, batch: dict[str, Any], noise: torch.Tensor, repeats: int, device: str) -> dict[str, float]:
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(2):  # warm-up (kernels, caches)
        policy.predict_action_chunk(dict(batch), noise=noise)
    sync()
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.predict_action_chunk(dict(batch), noise=noise)
        sync()
        ms.append(1e3 * (time.perf_counter() - t0))
    return {"p50_ms": float(np.median(ms)), "mean_ms": float(np.mean(ms)), "min_ms": float(np.min(ms)),
            "repeats": repeats}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--size", choices=("tiny", "full"), default="full")
    ap.add_argument("--memories", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/gpu_check.json"))
    args = ap.parse_args(argv)

    from echo_vla.eval.lerobot import CpuBridge
    from echo_vla.fusion import VARIANTS, EchoConfig, EchoMemory
    from echo_vla.policies.lerobot import attach_echo, policy_widths

    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no CUDA device (use --dry-run on a CPU machine)")
    latent = 512 if args.size == "full" else 16
    report: dict[str, Any] = {"device": args.device, "size": args.size, "memories": args.memories,
                              "torch": torch.__version__, "python": platform.python_version(),
                              "gpu": torch.cuda.get_device_name(0) if cuda else None, "policies": {}}
    for kind in [k.strip() for k in args.kinds.split(",") if k.strip()]:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            policy, pre = build_policy(kind, args.size, args.device, Path(tmp))
            policy.eval()
            width, expert = policy_widths(policy)
            img = torch.rand(1, 3, 224, 224)
            batch = pre({"observation.state": torch.zeros(1, 8), "observation.images.image": img,
                         "observation.images.image2": img.flip(-1), "task": ["pick up the red block"]})
            cfg = policy.config
            noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
            noise = noise.to(args.device)
            built_s = time.perf_counter() - t0
            hae, tree = build_memory(width, latent, args.memories)
            entry: dict[str, Any] = {"D": width, "D_expert": expert, "chunk_size": int(cfg.chunk_size),
                                     "params_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 1),
                                     "build_s": round(built_s, 1), "variants": {}}
            with torch.no_grad():
                for v in VARIANTS:
                    if cuda:
                        torch.cuda.reset_peak_memory_stats()
                    if v == "vanilla":
                        row = time_chunks(policy, batch, noise, args.repeats, args.device)
                    else:
                        heads = 8 if latent % 8 == 0 else 2
                        echo = EchoMemory(hae, expert, memory=None if v == "short_term" else tree,
                                          config=EchoConfig(variant=v, latent_dim=latent, heads=heads)).eval()
                        echo.injector.proj.weight.normal_(std=0.02)  # a non-zero residual: the whole pathway runs
                        echo.reset("pick up the red block")
                        adapter = attach_echo(policy, CpuBridge(echo) if cuda else echo)
                        try:
                            row = time_chunks(policy, batch, noise, args.repeats, args.device)
                        finally:
                            adapter.detach()
                        lookups = [t["ms"] for t in echo.traces if "ms" in t]
                        row["echo_ms"] = {k: float(np.median([t[k] for t in lookups])) for k in lookups[0]}
                    if cuda:
                        row["peak_gpu_mem_GiB"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
                    entry["variants"][v] = row
            base = entry["variants"]["vanilla"]["p50_ms"]
            for row in entry["variants"].values():
                row["overhead_vs_vanilla"] = round(row["p50_ms"] / base - 1.0, 4)
            report["policies"][kind] = entry
            del policy
            if cuda:
                torch.cuda.empty_cache()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: {v: round(r["p50_ms"], 2) for v, r in e["variants"].items()}
                      for k, e in report["policies"].items()}))
    return report


if __name__ == "__main__":
    main()
