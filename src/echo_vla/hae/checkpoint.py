"""HAE checkpoints: a directory with ``model.safetensors`` (weights) and ``config.json`` (architecture)."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from echo_vla.hae.model import HyperbolicAutoencoder

FORMAT = "echo-vla-hae"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
_ARCH_KEYS = ("in_dim", "latent_dim", "hidden_dim", "dropout", "c", "learn_curvature", "max_radius")


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what the caller expects."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def save_hae(model: HyperbolicAutoencoder, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write ``model`` to the directory ``path`` (created if needed) and return it.

    Files are written to temporary names first and renamed into place, so an interrupted save leaves any
    earlier checkpoint in that directory readable. ``extra`` (JSON-serialisable) is stored under
    ``"extra"`` in ``config.json`` (e.g. the training config or data description).
    """
    if not isinstance(model, HyperbolicAutoencoder):
        raise ValueError(f"save_hae expects a HyperbolicAutoencoder, got {type(model).__name__}")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CheckpointError(f"checkpoint path {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"refusing to save: model tensor {name!r} contains NaN or Inf")
    weights_tmp = out / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(weights_tmp), metadata={"format": FORMAT, "version": str(FORMAT_VERSION)})
    from echo_vla import __version__

    config = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "echo_vla_version": __version__,
        **model.config_dict(),
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
        "weights_sha256": _sha256(weights_tmp),
    }
    if extra is not None:
        try:
            json.dumps(extra)
        except TypeError as exc:
            raise ValueError(f"extra must be JSON-serialisable: {exc}") from exc
        config["extra"] = extra
    # Weights first, then the config that vouches for them: a crash in between leaves a config whose
    # checksum no longer matches, which load_hae reports instead of loading mismatched weights.
    os.replace(weights_tmp, out / WEIGHTS_FILE)
    _atomic_write_json(out / CONFIG_FILE, config)
    return out


def read_hae_config(path: str | os.PathLike) -> dict:
    """Read and validate a checkpoint's ``config.json`` without loading the weights."""
    root = Path(path)
    if not root.is_dir():
        raise CheckpointError(f"no HAE checkpoint directory at {root}")
    cfg_path = root / CONFIG_FILE
    if not cfg_path.is_file():
        raise CheckpointError(f"{root} is not an HAE checkpoint: {CONFIG_FILE} is missing")
    try:
        config = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{cfg_path} is not valid JSON (corrupt or truncated): {exc}") from exc
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise CheckpointError(
            f"{cfg_path} is not an {FORMAT} config (format={config.get('format') if isinstance(config, dict) else None!r})"
        )
    if config.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{cfg_path} has format version {config.get('version')!r}; this echo-vla reads version {FORMAT_VERSION}"
        )
    missing = [k for k in (*_ARCH_KEYS, "tensors", "weights_sha256") if k not in config]
    if missing:
        raise CheckpointError(f"{cfg_path} lacks {', '.join(missing)}")
    for key in ("in_dim", "latent_dim", "hidden_dim"):
        if not isinstance(config[key], int) or isinstance(config[key], bool) or config[key] < 1:
            raise CheckpointError(f"{cfg_path}: {key} must be a positive integer, got {config[key]!r}")
    if not isinstance(config["c"], (int, float)) or not math.isfinite(config["c"]) or config["c"] <= 0:
        raise CheckpointError(f"{cfg_path}: c must be a finite positive number, got {config['c']!r}")
    return config


def load_hae(
    path: str | os.PathLike,
    in_dim: int | None = None,
    latent_dim: int | None = None,
    map_location: str | torch.device = "cpu",
) -> HyperbolicAutoencoder:
    """Load a checkpoint written by :func:`save_hae`; the model comes back in eval mode.

    ``in_dim`` / ``latent_dim``, when given, are what the caller's pipeline needs: a checkpoint for other
    widths is refused. A missing, truncated or altered weights file (checked against the SHA-256 in the
    config, then parsed), missing or misshapen tensors, or non-finite weights raise
    :class:`CheckpointError` (a ``ValueError``) naming the problem.
    """
    root = Path(path)
    config = read_hae_config(root)
    for name, want in (("in_dim", in_dim), ("latent_dim", latent_dim)):
        if want is not None and config[name] != want:
            raise CheckpointError(
                f"checkpoint {root} has {name}={config[name]}, but {name}={want} was expected"
            )
    weights = root / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"checkpoint {root} has no {WEIGHTS_FILE}")
    if _sha256(weights) != config["weights_sha256"]:
        raise CheckpointError(
            f"{weights} does not match the checksum in {CONFIG_FILE}: the file is corrupt, truncated or "
            "was replaced after the checkpoint was written"
        )
    try:
        tensors = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights} is not a readable safetensors file: {exc}") from exc
    try:
        model = HyperbolicAutoencoder(**{k: config[k] for k in _ARCH_KEYS})
    except ValueError as exc:
        raise CheckpointError(f"{root}/{CONFIG_FILE} describes an invalid model: {exc}") from exc
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if set(expected) != set(got):
        missing, unexpected = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
        raise CheckpointError(
            f"{weights} does not fit the configured model: missing {missing}, unexpected {unexpected}"
        )
    wrong = [f"{k}: {got[k]} != {expected[k]}" for k in expected if got[k] != expected[k]]
    if wrong:
        raise CheckpointError(f"{weights} has tensors of the wrong shape for the config: {'; '.join(wrong)}")
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointError(f"{weights} has NaN or Inf in {bad}")
    model.load_state_dict(tensors)
    return model.to(map_location).eval()
