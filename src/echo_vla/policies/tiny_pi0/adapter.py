"""How ECHO attaches to a :class:`~echo_vla.policies.tiny_pi0.TinyPi0`: instance hooks on its prefix and suffix."""

from __future__ import annotations

from typing import Any

import torch

from echo_vla.policies.base import BackboneAdapter, ResidualSource

from .modeling import TinyPi0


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
