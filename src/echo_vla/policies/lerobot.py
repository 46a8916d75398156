"""ECHO on LeRobot's pi0, pi0.5 and SmolVLA (Sec. 3.4, Eq. 9).

The adapters attach to a LeRobot policy object (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``, LeRobot
0.6.1) without touching its weights or classes:

* ``embed_prefix`` and ``embed_suffix`` of the policy's flow-matching core (``policy.model``) are wrapped on
  the instance; ``detach`` deletes the wrappers, which brings back the class methods exactly.
* ``h [B, L_prefix, D]`` is read from a forward hook on the VLM language model's final norm: the VLM
  wrappers are invoked as ``.forward(...)`` (so hooks on them never fire) while the norm is called normally.
  Its mask is the prefix pad mask returned by ``embed_prefix`` (False on padded language tokens and missing
  cameras, whose hidden states are garbage).
* The residual ``proj(alpha_t (v_prior - h_last))`` from the :class:`ResidualSource` is added to every
  suffix embedding. In inference (``select_action``, ``predict_action_chunk``) the prefix pass runs before
  the 10 denoising steps, so the hook has ``h`` when the first ``embed_suffix`` comes and the residual is
  computed once per chunk. In training (``forward``) LeRobot embeds the suffix *before* the joint
  prefix+suffix pass; the adapter then runs one prefix-only pass itself (no gradient) to get ``h``.

``h`` is handed to ECHO as a detached float32 query: gradients reach ECHO's parameters through the residual
and the action expert, never the backbone through ``h``. ``freeze_backbone=True`` also turns off
``requires_grad`` on every policy parameter while attached (restored on detach).

LeRobot needs Python >= 3.12; this module imports it lazily, so ``echo_vla`` itself runs without it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from echo_vla.policies.base import BackboneAdapter, ResidualSource

SUPPORTED_TYPES = ("pi0", "pi05", "smolvla")
LEROBOT_SPEC_PREFIX = "lerobot:"
_HOOKED = ("embed_prefix", "embed_suffix")
_WEIGHTS_FILE = "model.safetensors"


def require_lerobot() -> Any:
    """Import ``lerobot`` or raise an ImportError saying how to get it."""
    try:
        return importlib.import_module("lerobot")
    except ImportError as exc:
        raise ImportError(
            "LeRobot is not installed: it needs Python >= 3.12. Install it with "
            "`pip install 'echo-vla[lerobot]'` in a Python 3.12 environment (`make test-lerobot` builds one "
            "in .venv-lerobot)."
        ) from exc


class _PrefixCaptured(Exception):
    """Raised by the suffix wrapper to end an inference call once ``h`` is captured (prefix-only mode)."""


class LeRobotAdapter(BackboneAdapter):
    """Common part of the LeRobot adapters; subclasses name the final norm and the prefix-only pass."""

    policy_type: ClassVar[str] = ""

    def __init__(self, *, freeze_backbone: bool = False) -> None:
        super().__init__()
        self.freeze_backbone = freeze_backbone
        self._core: Any | None = None
        self._hook: Any | None = None
        self._pending: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._grad_flags: dict[str, bool] | None = None
        self._stop_after_prefix = False

    def prefix_only(self, call: Callable[[], Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Run ``call`` (an inference call of the attached policy, e.g. ``predict_action_chunk``) only as far
        as its prefix pass and return the captured ``(h [B, L, D], mask [B, L])``.

        The call stops at the first suffix embedding, before any memory lookup or denoising step, so it
        costs one VLM prefix pass and reuses the policy's own image and language preprocessing.
        """
        if not self.attached:
            raise RuntimeError("prefix_only needs an attached adapter")
        self.last_hidden = self.last_mask = None
        self._stop_after_prefix = True
        try:
            call()
        except _PrefixCaptured:
            pass
        finally:
            self._stop_after_prefix = False
        if self.last_hidden is None or self.last_mask is None:
            raise RuntimeError("the call ended without a prefix pass reaching the language model's final norm")
        return self.last_hidden, self.last_mask

    # -- per policy type
    def final_norm(self, core: Any) -> torch.nn.Module:
        """The language model's final norm, whose output on the prefix is ``h``."""
        raise NotImplementedError

    def run_prefix_pass(self, core: Any, embs: torch.Tensor, pad: torch.Tensor, att: torch.Tensor) -> None:
        """Run the VLM over the prefix alone, as the policy's own ``sample_actions`` does."""
        raise NotImplementedError

    # -- BackboneAdapter
    def _install(self, policy: Any) -> None:
        kind = getattr(getattr(policy, "config", None), "type", None)
        if kind != self.policy_type:
            raise TypeError(
                f"{type(self).__name__} attaches to LeRobot '{self.policy_type}' policies, got "
                f"{type(policy).__name__} (config type {kind!r}); use adapter_for(policy)"
            )
        core = policy.model
        for name in _HOOKED:
            if name in core.__dict__:
                raise RuntimeError(f"{name} is already wrapped on this policy (another adapter attached?)")
        original_prefix, original_suffix = core.embed_prefix, core.embed_suffix

        def embed_prefix(*args: Any, **kwargs: Any) -> Any:
            out = original_prefix(*args, **kwargs)
            embs, pad, att = out
            # A new prefix: the next call of the final norm on a tensor of this length is h.
            self._pending = (embs, pad, att)
            return out

        def embed_suffix(*args: Any, **kwargs: Any) -> Any:
            out = original_suffix(*args, **kwargs)
            if self._pending is not None:
                # Training order: no prefix pass has run yet for this prefix.
                with torch.no_grad():
                    self.run_prefix_pass(core, *self._pending)
                if self._pending is not None:
                    raise RuntimeError("the prefix pass did not reach the language model's final norm")
            if self._stop_after_prefix:
                raise _PrefixCaptured
            return (self.inject(out[0]), *out[1:])

        object.__setattr__(core, "embed_prefix", embed_prefix)
        object.__setattr__(core, "embed_suffix", embed_suffix)
        self._hook = self.final_norm(core).register_forward_hook(self._on_final_norm)
        self._core = core
        if self.freeze_backbone:
            self._grad_flags = {name: p.requires_grad for name, p in policy.named_parameters()}
            for p in policy.parameters():
                p.requires_grad_(False)

    def _uninstall(self, policy: Any) -> None:
        core = policy.model
        for name in _HOOKED:
            core.__dict__.pop(name, None)
        if self._hook is not None:
            self._hook.remove()
        if self._grad_flags is not None:
            for name, p in policy.named_parameters():
                p.requires_grad_(self._grad_flags[name])
        self._hook = self._core = self._pending = self._grad_flags = None

    def _on_final_norm(self, module: torch.nn.Module, inputs: Any, output: Any) -> None:
        if self._pending is None:
            return
        h = output[0] if isinstance(output, tuple) else output
        pad = self._pending[1]
        if h.dim() != 3 or h.shape[:2] != pad.shape:
            return
        self._pending = None
        self.capture(h.detach().float(), pad)


class PI0Adapter(LeRobotAdapter):
    """pi0: suffix ``[state, noisy actions] -> [B, 1+chunk, D_expert]``; h from PaliGemma's Gemma norm."""

    policy_type = "pi0"

    def final_norm(self, core: Any) -> torch.nn.Module:
        return core.paligemma_with_expert.paligemma.model.language_model.norm

    def run_prefix_pass(self, core: Any, embs: torch.Tensor, pad: torch.Tensor, att: torch.Tensor) -> None:
        from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

        core.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(make_att_2d_masks(pad, att)),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=False,
        )


class PI05Adapter(PI0Adapter):
    """pi0.5: suffix ``[noisy actions] -> [B, chunk, D_expert]`` (no state token); same VLM as pi0."""

    policy_type = "pi05"


class SmolVLAAdapter(LeRobotAdapter):
    """SmolVLA: prefix ``[images, language, state]``; h from the (layer-truncated) SmolVLM text model norm."""

    policy_type = "smolvla"

    def final_norm(self, core: Any) -> torch.nn.Module:
        return core.vlm_with_expert.get_vlm_model().text_model.norm

    def run_prefix_pass(self, core: Any, embs: torch.Tensor, pad: torch.Tensor, att: torch.Tensor) -> None:
        from lerobot.policies.common.vla_utils import make_att_2d_masks

        # use_cache=True is the only prefix-only mode SmolVLA supports (its cross-attention layers read K/V
        # from the cache); the cache is thrown away.
        core.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )


def policy_widths(policy: Any) -> tuple[int, int]:
    """``(D, D_expert)``: the width of ``h`` (the HAE's ``in_dim``) and of the suffix embeddings (the
    ``expert_dim`` of ``EchoMemory``) for a LeRobot pi0 / pi0.5 / SmolVLA policy."""
    kind = getattr(getattr(policy, "config", None), "type", None)
    core = policy.model
    if kind == "smolvla":
        return int(core.vlm_with_expert.config.text_config.hidden_size), int(
            core.vlm_with_expert.expert_hidden_size
        )
    if kind in ("pi0", "pi05"):
        return (
            int(core.paligemma_with_expert.paligemma.config.text_config.hidden_size),
            int(core.action_in_proj.out_features),
        )
    raise ValueError(
        f"no ECHO adapter for LeRobot policy type {kind!r}; supported: {', '.join(SUPPORTED_TYPES)}"
    )


class CpuBridge:
    """Runs a CPU ``ResidualSource`` (an ``EchoMemory``: its bank, retriever and numpy fast path live on the
    CPU) for a policy on another device: ``h`` comes to the CPU, the adapter moves the residual back."""

    def __init__(self, source: Any) -> None:
        self.source = source

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        return self.source.residual(h.detach().cpu(), h_mask.cpu(), suffix.detach()[:, :1].cpu())

ADAPTERS: dict[str, type[LeRobotAdapter]] = {
    "pi0": PI0Adapter,
    "pi05": PI05Adapter,
    "smolvla": SmolVLAAdapter,
}


def adapter_for(policy: Any, *, freeze_backbone: bool = False) -> LeRobotAdapter:
    """A new (unattached) adapter for ``policy``, chosen by its config type."""
    kind = getattr(getattr(policy, "config", None), "type", None)
    if kind not in ADAPTERS:
        raise ValueError(
            f"no ECHO adapter for LeRobot policy type {kind!r}; supported: {', '.join(SUPPORTED_TYPES)}"
        )
    return ADAPTERS[kind](freeze_backbone=freeze_backbone)


def attach_echo(policy: Any, source: ResidualSource, *, freeze_backbone: bool = False) -> LeRobotAdapter:
    """``adapter_for(policy).attach(policy, source)``."""
    return adapter_for(policy, freeze_backbone=freeze_backbone).attach(policy, source)


# ----------------------------------------------------------------------------------- checkpoints
@dataclass
class LeRobotPolicy:
    """A loaded LeRobot checkpoint: the policy with its pre- and post-processing pipelines."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    policy_type: str
    source: str

    @property
    def config(self) -> Any:
        return self.policy.config

    def attach(self, source: ResidualSource, *, freeze_backbone: bool = False) -> LeRobotAdapter:
        """Attach ECHO; the returned adapter's ``detach()`` restores the policy."""
        return attach_echo(self.policy, source, freeze_backbone=freeze_backbone)

    def reset(self) -> None:
        """Clear the action queue; call at every episode start."""
        self.policy.reset()

    @torch.no_grad()
    def select_action(self, observation: dict[str, Any]) -> torch.Tensor:
        """One action ``[B, action_dim]`` in the robot's units from a raw LeRobot observation dict
        (``observation.state``, ``observation.images.*``, ``task``), through the checkpoint's processors."""
        batch = self.preprocessor(observation)
        return self.postprocessor(self.policy.select_action(batch))

    @torch.no_grad()
    def predict_action_chunk(self, observation: dict[str, Any]) -> torch.Tensor:
        """A whole chunk ``[B, chunk, action_dim]`` in the robot's units."""
        batch = self.preprocessor(observation)
        return self.postprocessor(self.policy.predict_action_chunk(batch))

    def to_observation(
        self, obs: dict[str, Any], instruction: str, cameras: Mapping[str, str] | None = None
    ) -> dict[str, Any]:
        """Convert an echo-vla env observation (``state``, ``image``, ``wrist_image``; see
        ``echo_vla.envs.base``) into LeRobot's raw observation dict for this checkpoint.

        Each of the checkpoint's camera keys is matched to an env camera by name (:func:`match_cameras`;
        ``cameras`` maps checkpoint keys to env keys explicitly).
        """
        return env_observation_to_lerobot(obs, instruction, self.config, cameras)


# The env's cameras (echo_vla.envs.base) and the checkpoint camera names that mean each of them: LeRobot's
# LIBERO datasets (`image`, `image2`), openpi's (`base_0_rgb`, `left_wrist_0_rgb`), robosuite's raw names.
CAMERA_ALIASES: dict[str, tuple[str, ...]] = {
    "image": ("image", "image1", "image_1", "agentview", "agentview_image", "agentview_rgb", "front", "base",
              "base_0_rgb", "base_rgb", "main", "top", "scene", "exterior_image_1_left", "cam_high"),
    "wrist_image": ("wrist_image", "image2", "image_2", "wrist", "wrist_0_rgb", "left_wrist_0_rgb", "wrist_rgb",
                    "eye_in_hand", "eye_in_hand_image", "robot0_eye_in_hand_image", "eye_in_hand_rgb", "hand",
                    "gripper", "cam_wrist"),
}


def match_cameras(camera_keys: list[str] | tuple[str, ...], explicit: Mapping[str, str] | None = None
                  ) -> dict[str, str]:
    """``{checkpoint camera key: env camera key}``, matched by the name after ``observation.images.``.

    ``explicit`` (checkpoint key -> env key, e.g. from ``--camera observation.images.cam0=image``) wins over
    the name rules in :data:`CAMERA_ALIASES`. Raises ValueError naming the keys for a camera whose name
    matches no env camera, an explicit key the checkpoint lacks, or two checkpoint cameras on one env camera.
    """
    explicit = dict(explicit or {})
    unknown = sorted(set(explicit) - set(camera_keys))
    if unknown:
        raise ValueError(f"--camera names {unknown}, which the checkpoint does not have; its cameras: "
                         f"{list(camera_keys)}")
    bad_env = sorted({v for v in explicit.values() if v not in CAMERA_ALIASES})
    if bad_env:
        raise ValueError(f"--camera maps to {bad_env}; the env's cameras are {list(CAMERA_ALIASES)}")
    by_name = {alias: env for env, aliases in CAMERA_ALIASES.items() for alias in aliases}
    out: dict[str, str] = {}
    unmatched: list[str] = []
    for key in camera_keys:
        if key in explicit:
            out[key] = explicit[key]
            continue
        name = key.split(".")[-1].lower()
        if name in by_name:
            out[key] = by_name[name]
        else:
            unmatched.append(key)
    if unmatched:
        raise ValueError(
            f"cannot match the checkpoint's camera(s) {unmatched} to an env camera by name (env cameras: "
            f"'image' = {', '.join(CAMERA_ALIASES['image'][:4])}, ...; 'wrist_image' = "
            f"{', '.join(CAMERA_ALIASES['wrist_image'][:4])}, ...). Map them explicitly, e.g. "
            f"--camera {unmatched[0]}=image"
        )
    taken: dict[str, str] = {}
    for key, env in out.items():
        if env in taken:
            raise ValueError(f"checkpoint cameras {taken[env]} and {key} both match the env camera {env!r}; "
                             "map one of them explicitly with --camera KEY=ENV_CAMERA")
        taken[env] = key
    return out


def env_observation_to_lerobot(
    obs: dict[str, Any], instruction: str, config: Any, cameras: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """See :meth:`LeRobotPolicy.to_observation`. Raises ValueError for a state of the wrong width, a camera
    that cannot be matched, or a matched camera the observation lacks (render the env: ``render=True``)."""
    if "state" not in obs:
        raise ValueError("observation has no 'state'")
    # np.array copies: arrays that arrive from a worker (Ray's object store) are read-only
    state = torch.from_numpy(np.array(obs["state"], dtype=np.float32)).reshape(-1)
    want = config.input_features["observation.state"].shape[0]
    if state.shape[0] != want:
        raise ValueError(f"observation state has {state.shape[0]} dims, the checkpoint expects {want}")
    out: dict[str, Any] = {"observation.state": state, "task": instruction}
    for key, env_key in match_cameras(list(config.image_features), cameras).items():
        image = obs.get(env_key)
        if image is None:
            have = [k for k in CAMERA_ALIASES if obs.get(k) is not None]
            raise ValueError(f"the checkpoint's camera {key} is the env camera {env_key!r}, which the observation "
                             f"lacks (it has {have or 'no camera'}; build the env with render=True)")
        img = torch.from_numpy(np.array(image)) if isinstance(image, np.ndarray) else torch.as_tensor(image)
        if img.dim() != 3 or img.shape[-1] != 3:
            raise ValueError(f"expected an HxWx3 image for {key}, got shape {tuple(img.shape)}")
        scale = 255.0 if img.dtype == torch.uint8 else 1.0
        out[key] = img.permute(2, 0, 1).to(torch.float32) / scale
    return out


def stack_observations(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Raw LeRobot observations (from :func:`env_observation_to_lerobot`, one per row) as one raw batch for
    the checkpoint's preprocessor: tensors stacked on a new batch axis, the ``task`` strings as a list."""
    if not rows:
        raise ValueError("no observation to stack")
    raw: dict[str, Any] = {k: torch.stack([r[k] for r in rows]) for k in rows[0] if k != "task"}
    raw["task"] = [r["task"] for r in rows]
    return raw

def _resolve_weights(path: str) -> Path:
    """The local ``model.safetensors`` of a checkpoint folder or hub repo (cached when offline)."""
    local = Path(path).expanduser()
    if local.is_dir():
        weights = local / _WEIGHTS_FILE
        if not weights.is_file():
            raise ValueError(f"{local} has no {_WEIGHTS_FILE}: not a LeRobot policy checkpoint")
        return weights
    if local.exists():
        raise ValueError(f"{local} is a file; give the checkpoint folder or a hub repo id")
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(path, _WEIGHTS_FILE))
    except Exception as exc:  # offline without a cached copy, unknown repo, no access
        raise ValueError(
            f"cannot get {_WEIGHTS_FILE} of {path!r}: not a local folder, and the hub copy is unavailable "
            f"({type(exc).__name__}: {exc}). Download it first (`hf download {path}`) or pass a local path."
        ) from exc


def _verify_weights_loaded(policy: Any, weights: Path, limit: int = 8) -> None:
    """LeRobot's pi0/pi0.5 ``from_pretrained`` prints and carries on with random weights when loading
    fails; compare a few tensors with the file so that never passes silently."""
    from safetensors import safe_open

    state = policy.state_dict()
    checked = 0
    with safe_open(str(weights), framework="pt") as f:
        for key in f.keys():  # noqa: SIM118 - safe_open has keys(), not iteration
            own = state.get(key) if key in state else state.get(f"model.{key}")
            if own is None:
                continue
            stored = f.get_tensor(key)
            if own.shape != stored.shape or not torch.equal(own.detach().cpu().to(stored.dtype), stored):
                raise RuntimeError(
                    f"weights of {weights.parent} did not load into the policy ({key} differs)"
                )
            checked += 1
            if checked >= limit:
                break
    if checked == 0:
        raise RuntimeError(f"no tensor of {weights} matches the policy's parameters: wrong checkpoint type?")


def load_lerobot_policy(spec: str, *, device: str | None = None) -> LeRobotPolicy:
    """Load a LeRobot pi0 / pi0.5 / SmolVLA checkpoint for ECHO.

    ``spec`` is ``lerobot:<repo-or-path>`` (the CLI's ``--policy`` value) or just the repo id / folder.
    ``device`` overrides the checkpoint's (``cuda``, ``cpu``, ...). Raises ValueError for an unsupported
    policy type or a missing checkpoint, RuntimeError if the weights did not load.
    """
    target = spec[len(LEROBOT_SPEC_PREFIX) :] if spec.startswith(LEROBOT_SPEC_PREFIX) else spec
    if not target.strip():
        raise ValueError(f"empty LeRobot policy spec {spec!r}; expected lerobot:<repo-or-path>")
    require_lerobot()
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    weights = _resolve_weights(target)
    config = PreTrainedConfig.from_pretrained(target)
    if config.type not in ADAPTERS:
        raise ValueError(
            f"{target} is a LeRobot {config.type!r} policy; ECHO adapts {', '.join(SUPPORTED_TYPES)}"
        )
    if device is not None:
        config.device = device
    policy = get_policy_class(config.type).from_pretrained(target, config=config)
    _verify_weights_loaded(policy, weights)
    policy.eval()
    overrides = {"device_processor": {"device": str(config.device)}} if config.device else {}
    try:
        preprocessor, postprocessor = make_pre_post_processors(
            config, pretrained_path=target, preprocessor_overrides=overrides
        )
    except FileNotFoundError as exc:
        raise ValueError(f"{target} has no policy_preprocessor.json / policy_postprocessor.json") from exc
    return LeRobotPolicy(policy, preprocessor, postprocessor, config.type, target)
