"""Helpers shared by the LeRobot integration tests (importable without LeRobot)."""

from __future__ import annotations

import torch

KINDS = ("pi0", "pi05", "smolvla")


class ProjSource(torch.nn.Module):
    """A minimal ResidualSource: ``proj(h_last)`` with a zero-initialised linear proj (as in Eq. 9).

    Counts its calls so tests can check there is one lookup per action chunk.
    """

    def __init__(self, width: int, expert_width: int) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(width, expert_width)
        torch.nn.init.zeros_(self.proj.weight)
        torch.nn.init.zeros_(self.proj.bias)
        self.calls = 0
        self.seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def residual(self, h: torch.Tensor, h_mask: torch.Tensor, suffix: torch.Tensor) -> torch.Tensor:
        from echo_vla.policies.base import BackboneAdapter

        self.calls += 1
        self.seen.append((h, h_mask))
        return self.proj(BackboneAdapter.pick_last(h, h_mask)).unsqueeze(1)

    def randomize(self, seed: int = 0, std: float = 0.5) -> None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            self.proj.weight.copy_(torch.randn(self.proj.weight.shape, generator=g) * std)
            self.proj.bias.copy_(torch.randn(self.proj.bias.shape, generator=g) * std)


def widths(policy) -> tuple[int, int]:
    """(D, D_expert) of a LeRobot policy."""
    from echo_vla.policies.lerobot import policy_widths

    return policy_widths(policy)


def chunk(policy, batch, seed: int = 123) -> torch.Tensor:
    """predict_action_chunk with fixed noise (LeRobot draws the noise from the global generator)."""
    policy.reset()
    torch.manual_seed(seed)
    return policy.predict_action_chunk(dict(batch))


# --------------------------------------------------------------------------- LIBERO-shaped tiny policies
def libero_spec():
    """A tiny policy with LIBERO's 8-d state, 7-d action and LeRobot's LIBERO camera names."""
    from echo_vla.policies.lerobot_tiny import TinySpec

    return TinySpec(state_dim=8, action_dim=7, chunk_size=4,
                    cameras=("observation.images.image", "observation.images.image2"))


class ScriptedEnv:
    """A scripted stand-in for a simulator (the ``Env`` protocol): the cameras show the state, sub-goal
    ``grasp`` fires at step 2, ``place`` at step 4, and the episode ends there, successful when ``succeed``.

    It lets a random tiny policy produce judged, successful episodes, so memory collection can be tested
    end to end (a random policy never completes a LIBERO task).
    """

    def __init__(self, succeed: bool = True, name: str = "scripted:pick") -> None:
        self.name, self.suite, self.task = name, "scripted", name.split(":")[-1]
        self.instruction = "pick up the red block and place it in the bowl"
        self.max_steps, self.action_dim = 10, 7
        self.succeed = succeed
        self.init_state = None

    def subgoal_names(self) -> list[str]:
        return ["grasp", "place"]

    def _obs(self):
        import numpy as np

        level = int(np.clip(128 + 60 * self.state[0], 0, 255))
        image = np.full((32, 32, 3), level, dtype=np.uint8)
        image[: 4 + 4 * self.t] = 255 - level
        sig = {"grasp": self.t >= 2, "place": self.t >= 4}
        done = self.t >= 4
        return {"state": self.state.copy(), "image": image, "wrist_image": image[::-1].copy(), "subgoals": sig,
                "success": bool(done and self.succeed), "instruction": self.instruction}

    def reset(self, seed=None, init_state=None):
        import numpy as np

        self.t = 0
        self.state = np.random.default_rng(seed).normal(scale=0.3, size=8).astype(np.float32)
        return self._obs()

    def step(self, action):
        import numpy as np

        self.t += 1
        self.state = (self.state + 0.1 * np.resize(np.asarray(action, np.float32), 8)).astype(np.float32)
        obs = self._obs()
        return obs, float(obs["success"]), self.t >= 4, {}

    def close(self) -> None:
        pass


def write_dataset(root, episodes: int = 6, frames: int = 8, seed: int = 0):
    """A small LeRobotDataset (v3) in LIBERO's layout, written with LeRobot's own writer: the actions are
    a fixed function of the state (learnable), the images show the state."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    image = {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    features = {"observation.state": {"dtype": "float32", "shape": (8,), "names": None},
                "observation.images.image": image, "observation.images.image2": image,
                "action": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("local/echo-tiny", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        state = rng.normal(scale=0.3, size=8).astype(np.float32)
        for _ in range(frames):
            level = int(np.clip(128 + 60 * state[0], 0, 255))
            img = np.full((32, 32, 3), level, dtype=np.uint8)
            action = np.tanh(0.5 + 0.8 * state[:7]).astype(np.float32)
            ds.add_frame({"observation.state": state, "observation.images.image": img,
                          "observation.images.image2": img[::-1].copy(), "action": action,
                          "task": "pick up the red block and place it in the bowl"})
            state = (state + 0.05 * np.resize(action, 8)).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return root


def tiny_hae(width: int, seed: int = 0):
    import torch

    from echo_vla.hae import HyperbolicAutoencoder

    torch.manual_seed(seed)
    return HyperbolicAutoencoder(width, latent_dim=16, hidden_dim=32, dropout=0.0).eval()


def tiny_echo_config(variant: str, **kw):
    from echo_vla.fusion import EchoConfig

    return EchoConfig(variant=variant, latent_dim=16, heads=2, gate_hidden=16, k_ret=2, **kw)
