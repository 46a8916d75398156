"""Serve echo-vla policies over openpi's websocket protocol, with ECHO memory per connection.

``PolicyServer`` + a ``PolicyService`` (``LinearPolicyService`` for wiring checks, ``EchoPolicyService``
in ``echo_vla.serve.echo`` for TinyPi0 with ECHO, ``LeRobotPolicyService`` in ``echo_vla.serve.lerobot`` for
a LeRobot pi0 / pi0.5 / SmolVLA checkpoint with ECHO); ``PolicyClient`` / ``RemotePolicy`` on the client side.
See docs/serve.md.
"""

from echo_vla.serve.client import (
    PolicyClient,
    RemotePolicy,
    ServerError,
    is_remote_policy,
    remote_policy_from_url,
)
from echo_vla.serve.codec import ProtocolError, pack, unpack
from echo_vla.serve.protocol import PolicyService, ServedPolicy
from echo_vla.serve.reference import LinearPolicyService
from echo_vla.serve.server import BackgroundServer, PolicyServer, ServerConfig
from echo_vla.serve.spec import ArraySpec, ObservationSpec, libero_spec

__all__ = [
    "ArraySpec",
    "BackgroundServer",
    "LinearPolicyService",
    "ObservationSpec",
    "PolicyClient",
    "PolicyServer",
    "PolicyService",
    "ProtocolError",
    "RemotePolicy",
    "ServedPolicy",
    "ServerConfig",
    "ServerError",
    "is_remote_policy",
    "libero_spec",
    "pack",
    "remote_policy_from_url",
    "unpack",
]
