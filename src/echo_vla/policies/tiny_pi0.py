"""TinyPi0: a small flow-matching policy with pi0's structure and method names, trainable on a CPU.

Like pi0 (Black et al., 2024) it has two parts:

* a **prefix** encoder over ``[state, image features..., instruction tokens...]`` whose output goes through a
  final norm and comes with a padding mask: the task-conditioned hidden states ``h [B, L, D]`` ECHO reads;
* an **action expert** over the suffix tokens ``[state, noisy action chunk]`` (``[B, 1+H, D_expert]``) with the
  flow-matching timestep fused into the action tokens by pi0's ``action_time_mlp``; it attends to the prefix
  hidden states (cross-attention here, where pi0 shares attention layers with the VLM).

``sample_actions`` integrates the learned velocity field with 10 Euler steps from noise (t = 1) to actions
(t = 0); ``compute_loss`` is pi0's flow-matching loss: x_t = t·noise + (1-t)·actions, target u = noise -
actions, t ~ Beta(1.5, 1) scaled to [0.001, 1]. States and actions are normalised with statistics stored in
the checkpoint, so the flow runs in normalised action space and ``sample_actions`` returns raw actions.

ECHO attaches through :class:`TinyPi0Adapter`, which hooks ``embed_prefix`` (capture ``h``) and
``embed_suffix`` (add the residual) on the instance only; ``detach`` removes the hooks.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from echo_vla.policies.base import BackboneAdapter, ResidualSource
from echo_vla.policies.text import TEXT_DIM, TextEncoder

FORMAT_VERSION = 1


@dataclass
class TinyPi0Config:
    """Sizes of the built-in policy. Defaults fit Meta-World (39-d state, 4-d actions) and train on a CPU."""

    state_dim: int = 39
    action_dim: int = 4
    chunk_size: int = 10
    text_dim: int = TEXT_DIM
    image_dim: int = 0  # 0: no image tokens; else the width of precomputed image features
    width: int = 128  # prefix hidden size D (what ECHO's HAE encodes)
    depth: int = 2
    heads: int = 4
    expert_width: int = 64  # D_expert
    expert_depth: int = 2
    expert_heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    max_lang_tokens: int = 32
    num_steps: int = 10  # Euler steps in sample_actions
    # token order of the prefix: False = pi0's [state, image..., language...] (h_last is the last instruction
    # token); True = pi0.5's [image..., language..., state] (the state follows the prompt, so h_last is the
    # state token, conditioned on the task and carrying the observation at full resolution)
    state_last: bool = False

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "chunk_size", "text_dim", "width", "depth", "heads",
                     "expert_width", "expert_depth", "expert_heads", "max_lang_tokens", "num_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TinyPi0Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.image_dim < 0:
            raise ValueError(f"TinyPi0Config.image_dim must be >= 0, got {self.image_dim}")
        if self.width % self.heads or self.expert_width % self.expert_heads:
            raise ValueError("width and expert_width must be divisible by their head counts")
        if self.expert_width % 2:
            raise ValueError("expert_width must be even (sine-cosine timestep embedding)")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TinyPi0Config:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TinyPi0Config keys: {sorted(unknown)}")
        return cls(**data)


def sinusoidal_time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sine-cosine embedding of the flow time t in [0, 1]: ``[B] -> [B, dim]``.

    Periods are spaced geometrically between ``min_period`` and ``max_period``, so both the coarse and
    the fine structure of t are visible to the action expert.
    """
    t = t.to(torch.float32).reshape(-1)
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2.0 * math.pi / period)[None, :] * t[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def sample_flow_time(batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """pi0's training time distribution: Beta(1.5, 1) scaled into [0.001, 1] (more mass near noise)."""
    # Beta(1.5, 1) by inverse CDF: F(x) = x^1.5, so x = u^(2/3).
    u = torch.rand(batch, generator=generator)
    return u.pow(2.0 / 3.0) * 0.999 + 0.001


def flow_matching_target(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pi0's linear path: ``x_t = t·noise + (1-t)·actions`` and its velocity ``u_t = noise - actions``."""
    tt = t.reshape(-1, *([1] * (actions.dim() - 1)))
    return tt * noise + (1.0 - tt) * actions, noise - actions


class TinyPi0(nn.Module):
    """The built-in pi0-like policy; see the module docstring."""

    def __init__(self, config: TinyPi0Config | None = None, text_encoder: TextEncoder | None = None) -> None:
        super().__init__()
        self.config = cfg = config or TinyPi0Config()
        self.text_encoder = text_encoder
        D, E = cfg.width, cfg.expert_width

        # prefix
        self.state_proj = nn.Linear(cfg.state_dim, D)
        self.lang_proj = nn.Linear(cfg.text_dim, D)
        self.image_proj = nn.Linear(cfg.image_dim, D) if cfg.image_dim else None
        self.type_embedding = nn.Parameter(torch.randn(3, D) * 0.02)  # state, image, language
        self.lang_pos = nn.Parameter(torch.randn(cfg.max_lang_tokens, D) * 0.02)
        layer = nn.TransformerEncoderLayer(D, cfg.heads, int(D * cfg.mlp_ratio), cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.prefix_encoder = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.prefix_norm = nn.LayerNorm(D)  # pi0's final norm on the prefix hidden states

        # suffix / action expert
        self.state_proj_expert = nn.Linear(cfg.state_dim, E)
        self.action_in_proj = nn.Linear(cfg.action_dim, E)
        self.action_time_mlp_in = nn.Linear(2 * E, E)
        self.action_time_mlp_out = nn.Linear(E, E)
        self.suffix_pos = nn.Parameter(torch.randn(1 + cfg.chunk_size, E) * 0.02)
        self.prefix_to_expert = nn.Linear(D, E)
        dec = nn.TransformerDecoderLayer(E, cfg.expert_heads, int(E * cfg.mlp_ratio), cfg.dropout,
                                         activation="gelu", batch_first=True, norm_first=True)
        self.action_expert = nn.TransformerDecoder(dec, cfg.expert_depth)
        self.expert_norm = nn.LayerNorm(E)
        self.action_out_proj = nn.Linear(E, cfg.action_dim)

        # normalisation statistics (set from data by train_policy; saved with the weights)
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self._instruction: str | None = None

    # ----------------------------------------------------------------- construction and persistence
    @classmethod
    def from_config(cls, config: TinyPi0Config | dict[str, Any] | None = None, **overrides: Any) -> TinyPi0:
        """Build a fresh policy from a config (dataclass or dict) with keyword overrides."""
        if isinstance(config, dict):
            config = TinyPi0Config.from_dict(config)
        base = asdict(config) if config is not None else {}
        base.update(overrides)
        return cls(TinyPi0Config.from_dict(base))

    def save(self, path: str | Path) -> Path:
        """Write ``path/model.safetensors`` and ``path/config.json``."""
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(tensors, str(out / "model.safetensors"))
        meta = {"format": "echo-vla/tiny-pi0", "version": FORMAT_VERSION, "config": asdict(self.config)}
        (out / "config.json").write_text(json.dumps(meta, indent=2))
        return out

    @classmethod
    def load(cls, path: str | Path, text_encoder: TextEncoder | None = None) -> TinyPi0:
        """Load a policy written by :meth:`save`."""
        src = Path(path)
        cfg_file, weights = src / "config.json", src / "model.safetensors"
        if not cfg_file.is_file() or not weights.is_file():
            raise ValueError(f"{src} is not a TinyPi0 checkpoint (needs config.json and model.safetensors)")
        meta = json.loads(cfg_file.read_text())
        if meta.get("format") != "echo-vla/tiny-pi0":
            raise ValueError(f"{cfg_file} is not a TinyPi0 config (format={meta.get('format')!r})")
        model = cls(TinyPi0Config.from_dict(meta["config"]), text_encoder=text_encoder)
        model.load_state_dict(load_file(str(weights)), strict=True)
        model.eval()
        return model

    def set_normalization(self, states: torch.Tensor, actions: torch.Tensor) -> None:
        """Per-dimension mean/std from data; constant dimensions get std 1 so they pass through."""
        states = torch.as_tensor(states, dtype=torch.float32).reshape(-1, self.config.state_dim)
        actions = torch.as_tensor(actions, dtype=torch.float32).reshape(-1, self.config.action_dim)
        for prefix, x in (("state", states), ("action", actions)):
            std = x.std(dim=0, unbiased=False)
            std = torch.where(std < 1e-6, torch.ones_like(std), std)
            getattr(self, f"{prefix}_mean").copy_(x.mean(dim=0))
            getattr(self, f"{prefix}_std").copy_(std)

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state.to(torch.float32) - self.state_mean) / self.state_std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions.to(torch.float32) - self.action_mean) / self.action_std

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean

    # ----------------------------------------------------------------------------------- pi0 methods
    def embed_prefix(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        image_features: torch.Tensor | None = None,
        image_masks: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix hidden states ``h [B, L, D]`` (after the final norm) and their pad mask ``[B, L]``.

        Token order is ``[state, image..., language...]`` so the last valid position is the last instruction
        token, as in pi0 where the prefix ends with the language tokens; with ``config.state_last`` it is
        ``[image..., language..., state]`` (pi0.5 puts the state after the prompt) and the last position is the
        state token.
        """
        cfg = self.config
        if state.dim() != 2 or state.shape[1] != cfg.state_dim:
            raise ValueError(f"state must be [B, {cfg.state_dim}], got {tuple(state.shape)}")
        if lang_tokens.dim() != 3 or lang_tokens.shape[2] != cfg.text_dim or lang_tokens.shape[0] != state.shape[0]:
            raise ValueError(f"lang_tokens must be [B, L, {cfg.text_dim}], got {tuple(lang_tokens.shape)}")
        if lang_masks.shape != lang_tokens.shape[:2]:
            raise ValueError(f"lang_masks must be {tuple(lang_tokens.shape[:2])}, got {tuple(lang_masks.shape)}")
        lang_tokens = lang_tokens[:, : cfg.max_lang_tokens].to(torch.float32)
        lang_masks = lang_masks[:, : cfg.max_lang_tokens].bool()
        B = state.shape[0]
        state_tok = self.state_proj(self.normalize_state(state))[:, None] + self.type_embedding[0]
        state_mask = torch.ones(B, 1, dtype=torch.bool, device=state.device)
        parts, masks = ([], []) if cfg.state_last else ([state_tok], [state_mask])
        if image_features is not None:
            if self.image_proj is None:
                raise ValueError("this TinyPi0 was built with image_dim=0; it takes no image features")
            if image_features.dim() != 3 or image_features.shape[2] != cfg.image_dim:
                raise ValueError(f"image_features must be [B, N, {cfg.image_dim}], got {tuple(image_features.shape)}")
            parts.append(self.image_proj(image_features.to(torch.float32)) + self.type_embedding[1])
            masks.append(image_masks.bool() if image_masks is not None
                         else torch.ones(B, image_features.shape[1], dtype=torch.bool, device=state.device))
        n = lang_tokens.shape[1]
        parts.append(self.lang_proj(lang_tokens) + self.type_embedding[2] + self.lang_pos[:n])
        masks.append(lang_masks)
        if cfg.state_last:
            parts.append(state_tok)
            masks.append(state_mask)
        x = torch.cat(parts, dim=1)
        mask = torch.cat(masks, dim=1)
        h = self.prefix_norm(self.prefix_encoder(x, src_key_padding_mask=~mask))
        return h, mask

    def embed_suffix(self, state: torch.Tensor, noisy_actions: torch.Tensor, timestep: torch.Tensor) -> torch.Tensor:
        """Suffix embeddings ``[B, 1+H, D_expert]``: the state token, then the noisy actions fused with time.

        pi0's fusion: ``action_time_mlp_out(swish(action_time_mlp_in([action_emb, time_emb])))``.
        """
        cfg = self.config
        B, H = noisy_actions.shape[0], noisy_actions.shape[1]
        if noisy_actions.shape[2] != cfg.action_dim or H > cfg.chunk_size:
            raise ValueError(f"noisy_actions must be [B, <= {cfg.chunk_size}, {cfg.action_dim}], got {tuple(noisy_actions.shape)}")
        timestep = torch.as_tensor(timestep, dtype=torch.float32, device=noisy_actions.device).expand(B)
        state_tok = self.state_proj_expert(self.normalize_state(state))[:, None]
        act = self.action_in_proj(noisy_actions.to(torch.float32))
        temb = sinusoidal_time_embedding(timestep, cfg.expert_width)[:, None].expand(B, H, -1)
        act = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([act, temb], dim=-1))))
        return torch.cat([state_tok, act], dim=1) + self.suffix_pos[: 1 + H]

    def denoise_step(
        self,
        state: torch.Tensor,
        prefix_hidden: torch.Tensor,
        prefix_pad_masks: torch.Tensor,
        x_t: torch.Tensor,
        timestep: torch.Tensor,
    ) -> torch.Tensor:
        """Velocity ``v_t [B, H, action_dim]`` at the noisy chunk ``x_t`` and flow time ``timestep``."""
        suffix = self.embed_suffix(state, x_t, timestep)
        memory = self.prefix_to_expert(prefix_hidden)
        out = self.action_expert(suffix, memory, memory_key_padding_mask=~prefix_pad_masks.bool())
        return self.action_out_proj(self.expert_norm(out[:, 1:]))

    @torch.no_grad()
    def sample_actions(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        image_features: torch.Tensor | None = None,
        image_masks: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Raw action chunks ``[B, H, action_dim]`` by Euler integration of the flow from t=1 to t=0.

        One prefix pass per chunk; the ``num_steps`` denoising steps reuse its hidden states (pi0 reuses
        the prefix KV cache the same way).
        """
        cfg = self.config
        steps = int(num_steps or cfg.num_steps)
        if steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {steps}")
        B = state.shape[0]
        h, mask = self.embed_prefix(state, lang_tokens, lang_masks, image_features, image_masks)
        if noise is None:
            noise = torch.randn(B, cfg.chunk_size, cfg.action_dim, generator=generator)
        if noise.shape != (B, cfg.chunk_size, cfg.action_dim):
            raise ValueError(f"noise must be {(B, cfg.chunk_size, cfg.action_dim)}, got {tuple(noise.shape)}")
        x = noise.to(torch.float32).clone()
        dt = -1.0 / steps
        for i in range(steps):
            t = torch.full((B,), 1.0 + i * dt, dtype=torch.float32)
            x = x + dt * self.denoise_step(state, h, mask, x, t)
        return self.unnormalize_actions(x)

    def compute_loss(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        actions: torch.Tensor,
        action_is_pad: torch.Tensor | None = None,
        image_features: torch.Tensor | None = None,
        image_masks: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Per-sample flow-matching loss ``[B]``: mean over valid chunk steps of ``|v - (noise - actions)|^2``."""
        B = state.shape[0]
        target = self.normalize_actions(actions)
        if noise is None:
            noise = torch.randn(target.shape, generator=generator)
        if time is None:
            time = sample_flow_time(B, generator)
        x_t, u_t = flow_matching_target(target, noise, time)
        h, mask = self.embed_prefix(state, lang_tokens, lang_masks, image_features, image_masks)
        v_t = self.denoise_step(state, h, mask, x_t, time)
        err = (v_t - u_t).pow(2).mean(dim=-1)  # [B, H]
        if action_is_pad is None:
            return err.mean(dim=1)
        valid = (~action_is_pad.bool()).to(err.dtype)
        return (err * valid).sum(dim=1) / valid.sum(dim=1).clamp_min(1.0)

    # ------------------------------------------------------------------------------ control helpers
    def encode_instructions(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token embeddings for instructions through this policy's text encoder (MiniLM by default)."""
        if self.text_encoder is None:
            from echo_vla.policies.text import default_text_encoder

            self.text_encoder = default_text_encoder()
        tokens, mask = self.text_encoder.encode(list(instructions))
        return tokens[:, : self.config.max_lang_tokens], mask[:, : self.config.max_lang_tokens]

    def set_instruction(self, instruction: str) -> None:
        """The instruction ``act`` uses when the observation carries none."""
        self._instruction = instruction

    def _obs_inputs(self, obs: dict[str, Any], instruction: str | None) -> tuple[torch.Tensor, ...]:
        text = instruction or obs.get("instruction") or self._instruction
        if not text:
            raise ValueError("act() needs an instruction: pass it, put it in obs['instruction'], or set_instruction()")
        if "state" not in obs:
            raise ValueError(f"obs needs a 'state' entry, got keys {sorted(obs)}")
        state = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32)).reshape(1, -1)
        tokens, mask = self.encode_instructions([text])
        image = obs.get("image_features")
        image = None if image is None else torch.as_tensor(np.asarray(image, dtype=np.float32)).reshape(1, -1, self.config.image_dim)
        return state, tokens, mask, image

    @torch.no_grad()
    def act(
        self,
        obs: dict[str, Any],
        instruction: str | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> np.ndarray:
        """One raw action chunk ``[H, action_dim]`` for one observation (``obs['state']``, optional
        ``obs['image_features']``). With an adapter attached, ECHO's residual is injected automatically."""
        was_training = self.training
        self.eval()
        try:
            state, tokens, mask, image = self._obs_inputs(obs, instruction)
            chunk = self.sample_actions(state, tokens, mask, image, noise=noise, generator=generator)
        finally:
            self.train(was_training)
        return chunk[0].cpu().numpy()

    @torch.no_grad()
    def prefix_hidden(self, obs: dict[str, Any], instruction: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(h [1, L, D], mask [1, L])`` for one observation: what ECHO encodes into memory."""
        state, tokens, mask, image = self._obs_inputs(obs, instruction)
        return self.embed_prefix(state, tokens, mask, image)


def language_pool(h: torch.Tensor, h_mask: torch.Tensor, lang_mask: torch.Tensor, state_last: bool) -> torch.Tensor:
    """Mean prefix hidden state over the valid instruction tokens, ``[B, D]`` (the ECHO parent node of an
    instruction). The instruction tokens end the prefix, or precede the one state token with ``state_last``."""
    n = lang_mask.shape[1]
    lang = torch.zeros_like(h_mask)
    end = h_mask.shape[1] - (1 if state_last else 0)
    lang[:, end - n: end] = lang_mask
    return (h * lang[..., None]).sum(1) / lang.sum(1, keepdim=True)


class TinyPi0Adapter(BackboneAdapter):
    """Attach ECHO to a :class:`TinyPi0` by wrapping ``embed_prefix`` and ``embed_suffix`` on the instance.

    The class's methods and every weight stay untouched; ``detach`` deletes the instance wrappers, which
    restores the original bound methods exactly.
    """

    _HOOKED = ("embed_prefix", "embed_suffix")

    def _install(self, policy: Any) -> None:
        if not isinstance(policy, TinyPi0):
            raise TypeError(f"TinyPi0Adapter attaches to TinyPi0, got {type(policy).__name__}")
        for name in self._HOOKED:
            if name in policy.__dict__:
                raise RuntimeError(f"{name} is already wrapped on this policy (another adapter attached?)")
        original_prefix, original_suffix = policy.embed_prefix, policy.embed_suffix

        def embed_prefix(*args: Any, **kwargs: Any) -> tuple[torch.Tensor, torch.Tensor]:
            h, mask = original_prefix(*args, **kwargs)
            self.capture(h, mask)
            return h, mask

        def embed_suffix(*args: Any, **kwargs: Any) -> torch.Tensor:
            return self.inject(original_suffix(*args, **kwargs))

        object.__setattr__(policy, "embed_prefix", embed_prefix)
        object.__setattr__(policy, "embed_suffix", embed_suffix)

    def _uninstall(self, policy: Any) -> None:
        for name in self._HOOKED:
            policy.__dict__.pop(name, None)


def attach_echo(policy: TinyPi0, source: ResidualSource) -> TinyPi0Adapter:
    """Convenience: ``TinyPi0Adapter().attach(policy, source)``."""
    return TinyPi0Adapter().attach(policy, source)


# ------------------------------------------------------------------------------- behaviour cloning
@dataclass
class PolicyTrainConfig:
    """Behaviour-cloning settings for :func:`train_policy`."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    val_fraction: float = 0.1  # of episodes, held out for the validation loss
    eval_every: int = 200
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def _field(ep: Any, *names: str) -> Any:
    for name in names:
        value = ep.get(name) if isinstance(ep, dict) else getattr(ep, name, None)
        if value is not None:
            return value
    raise ValueError(f"episode has none of the fields {names}")


@dataclass
class ChunkDataset:
    """Every step of every episode as a BC sample: state, instruction index, the next H actions, pad mask.

    Chunks that run past an episode's end are padded by repeating the last action and marked in
    ``is_pad`` so the loss ignores them (pi0's ``action_is_pad``).
    """

    states: torch.Tensor  # [N, S]
    actions: torch.Tensor  # [N, H, A]
    is_pad: torch.Tensor  # [N, H] bool
    instr_index: torch.Tensor  # [N] long, into ``instructions``
    episode_index: torch.Tensor  # [N] long
    step: torch.Tensor  # [N] long
    instructions: list[str]

    @classmethod
    def from_episodes(cls, episodes: list[Any], chunk_size: int) -> ChunkDataset:
        if not episodes:
            raise ValueError("need at least one episode")
        instructions: list[str] = []
        lookup: dict[str, int] = {}
        S, A, P, Ix, E, T = [], [], [], [], [], []
        for e, ep in enumerate(episodes):
            state = np.asarray(_field(ep, "state", "states"), dtype=np.float32)
            action = np.asarray(_field(ep, "action", "actions"), dtype=np.float32)
            text = str(_field(ep, "instruction"))
            if state.ndim != 2 or action.ndim != 2 or state.shape[0] != action.shape[0] or state.shape[0] == 0:
                raise ValueError(f"episode {e}: state {state.shape} and action {action.shape} must be [T, .] with T >= 1")
            n = state.shape[0]
            idx = np.minimum(np.arange(n)[:, None] + np.arange(chunk_size)[None, :], n - 1)
            pad = (np.arange(n)[:, None] + np.arange(chunk_size)[None, :]) >= n
            if text not in lookup:
                lookup[text] = len(instructions)
                instructions.append(text)
            S.append(state)
            A.append(action[idx])
            P.append(pad)
            Ix.append(np.full(n, lookup[text]))
            E.append(np.full(n, e))
            T.append(np.arange(n))
        return cls(
            states=torch.from_numpy(np.concatenate(S)),
            actions=torch.from_numpy(np.concatenate(A)),
            is_pad=torch.from_numpy(np.concatenate(P)),
            instr_index=torch.from_numpy(np.concatenate(Ix)).long(),
            episode_index=torch.from_numpy(np.concatenate(E)).long(),
            step=torch.from_numpy(np.concatenate(T)).long(),
            instructions=instructions,
        )

    def __len__(self) -> int:
        return int(self.states.shape[0])


class InstructionTable:
    """Instruction token embeddings looked up by index, encoded once."""

    def __init__(self, policy: TinyPi0, instructions: list[str]) -> None:
        self.tokens, self.mask = policy.encode_instructions(instructions)

    def __call__(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.tokens[index], self.mask[index]


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Episode indices for training and validation (at least one training episode)."""
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = min(int(round(n * val_fraction)), n - 1)
    return sorted(order[n_val:]), sorted(order[:n_val])


@torch.no_grad()
def evaluate_flow_loss(
    policy: TinyPi0, data: ChunkDataset, table: InstructionTable, rows: torch.Tensor, seed: int = 1234,
    batch_size: int = 256,
) -> float:
    """Mean flow-matching loss over ``rows`` with fixed noise and times (comparable across calls)."""
    if rows.numel() == 0:
        return float("nan")
    g = torch.Generator().manual_seed(seed)
    total, count = 0.0, 0
    was = policy.training
    policy.eval()
    for start in range(0, rows.numel(), batch_size):
        r = rows[start : start + batch_size]
        tokens, mask = table(data.instr_index[r])
        loss = policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=g)
        total += float(loss.sum())
        count += int(r.numel())
    policy.train(was)
    return total / count


def train_policy(policy: TinyPi0, episodes: list[Any], config: PolicyTrainConfig | None = None) -> dict[str, Any]:
    """Behaviour cloning of ``policy`` on ``episodes`` with the flow-matching loss.

    Sets the normalisation statistics from the training episodes, trains with AdamW, and returns a history
    ``{"step": [...], "train_loss": [...], "val_loss": [...], "train_episodes": n, "val_episodes": m}``
    where ``val_loss`` uses fixed noise so successive values are comparable.
    """
    cfg = config or PolicyTrainConfig()
    episodes = list(episodes)
    torch.manual_seed(cfg.seed)
    data = ChunkDataset.from_episodes(episodes, policy.config.chunk_size)
    if data.states.shape[1] != policy.config.state_dim or data.actions.shape[2] != policy.config.action_dim:
        raise ValueError(
            f"episodes have state {data.states.shape[1]}-d and actions {data.actions.shape[2]}-d; the policy "
            f"expects {policy.config.state_dim} and {policy.config.action_dim}"
        )
    train_eps, val_eps = split_episodes(len(episodes), cfg.val_fraction, cfg.seed)
    is_train = torch.isin(data.episode_index, torch.tensor(train_eps))
    train_rows, val_rows = torch.nonzero(is_train).flatten(), torch.nonzero(~is_train).flatten()
    policy.set_normalization(data.states[train_rows], data.actions[train_rows][:, 0])
    table = InstructionTable(policy, data.instructions)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr * 0.1)
    g = torch.Generator().manual_seed(cfg.seed)
    history: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [],
                               "train_episodes": len(train_eps), "val_episodes": len(val_eps),
                               "samples": len(data)}
    iterator = range(1, cfg.steps + 1)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(iterator, desc="train-policy", unit="step")
        iterator = bar
    policy.train()
    running = 0.0
    for step in iterator:
        r = train_rows[torch.randint(train_rows.numel(), (cfg.batch_size,), generator=g)]
        tokens, mask = table(data.instr_index[r])
        loss = policy.compute_loss(data.states[r], tokens, mask, data.actions[r], data.is_pad[r], generator=g).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        running += float(loss.detach())
        if step % cfg.eval_every == 0 or step == cfg.steps:
            n = cfg.eval_every if step % cfg.eval_every == 0 else step % cfg.eval_every
            history["step"].append(step)
            history["train_loss"].append(running / n)
            history["val_loss"].append(evaluate_flow_loss(policy, data, table, val_rows))
            running = 0.0
            if bar is not None:
                bar.set_postfix(train=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}")
    policy.eval()
    return history


class TinyPi0Controller:
    """Closed-loop control with a :class:`TinyPi0` in the ``echo_vla.envs`` policy convention.

    ``reset(instruction)`` returns the instruction hidden state (mean of the prefix states over the language
    tokens, the ECHO parent node); calling it with an observation returns ``PolicyOutput(action, hidden)``
    where ``hidden`` is ``h_last`` of that observation's prefix. A new chunk is sampled every
    ``replan_every`` steps (open-loop in between); with ECHO attached, one memory lookup per chunk.
    """

    def __init__(self, policy: TinyPi0, replan_every: int | None = None, echo: Any | None = None, seed: int = 0) -> None:
        self.policy = policy
        self.replan_every = int(replan_every or policy.config.chunk_size)
        if not 1 <= self.replan_every <= policy.config.chunk_size:
            raise ValueError(f"replan_every must be in [1, {policy.config.chunk_size}], got {replan_every}")
        self.echo = echo
        self.generator = torch.Generator().manual_seed(seed)
        self._chunk: np.ndarray | None = None
        self._cursor = 0
        self.instruction: str | None = None

    def reset(self, instruction: str) -> np.ndarray:
        self.instruction = instruction
        self.policy.set_instruction(instruction)
        self._chunk, self._cursor = None, 0
        if self.echo is not None:
            self.echo.reset(instruction)
        tokens, mask = self.policy.encode_instructions([instruction])
        dummy = torch.zeros(1, self.policy.config.state_dim) + self.policy.state_mean
        with torch.no_grad():
            h, hmask = TinyPi0.embed_prefix(self.policy, dummy, tokens, mask)  # class method: no ECHO capture
        return language_pool(h, hmask, mask, self.policy.config.state_last)[0].numpy().astype(np.float32)

    def __call__(self, obs: dict[str, Any]) -> Any:
        from echo_vla.envs.base import PolicyOutput

        if self._chunk is None or self._cursor >= self.replan_every:
            self._chunk = self.policy.act(obs, self.instruction, generator=self.generator)
            self._cursor = 0
        # the class method, not the instance hook: recording the hidden state must not count as a lookup
        state, tokens, mask, image = self.policy._obs_inputs(obs, self.instruction)
        with torch.no_grad():
            h, mask = TinyPi0.embed_prefix(self.policy, state, tokens, mask, image)
        hidden = BackboneAdapter.pick_last(h, mask)[0].detach().numpy().astype(np.float32)
        action = self._chunk[self._cursor]
        self._cursor += 1
        return PolicyOutput(action=action.astype(np.float32), hidden=hidden)
