"""TinyPi0 itself: the prefix encoder, the action expert, pi0's flow-matching math and the checkpoint format.

``sample_actions`` integrates the learned velocity field with 10 Euler steps from noise (t = 1) to actions
(t = 0); ``compute_loss`` is pi0's flow-matching loss: x_t = t·noise + (1-t)·actions, target u = noise -
actions, t ~ Beta(1.5, 1) scaled to [0.001, 1]. States and actions are normalised with statistics stored in
the checkpoint, so the flow runs in normalised action space and ``sample_actions`` returns raw actions.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from echo_vla.policies.text import TextEncoder

from .configuration import TinyPi0Config

FORMAT_VERSION = 1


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
        prefix: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Per-sample flow-matching loss ``[B]``: mean over valid chunk steps of ``|v - (noise - actions)|^2``.

        ``prefix``: these samples' ``embed_prefix`` output, computed by the caller (a frozen policy's prefix
        cached across training steps); ``embed_prefix`` and its hooks are then not called."""
        B = state.shape[0]
        target = self.normalize_actions(actions)
        if noise is None:
            noise = torch.randn(target.shape, generator=generator)
        if time is None:
            time = sample_flow_time(B, generator)
        x_t, u_t = flow_matching_target(target, noise, time)
        if prefix is None:
            h, mask = self.embed_prefix(state, lang_tokens, lang_masks, image_features, image_masks)
        else:
            h, mask = prefix
            if h.dim() != 3 or h.shape[0] != B or mask.shape != h.shape[:2]:
                raise ValueError(f"prefix must be (h [{B}, L, D], mask [{B}, L]), got {tuple(h.shape)} and "
                                 f"{tuple(mask.shape)}")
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

