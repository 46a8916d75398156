"""Fixtures for the LeRobot integration tests (run by `make test-lerobot` in .venv-lerobot, Python 3.12).

Nothing here imports LeRobot at import time: under the main Python 3.11 suite the test modules skip
themselves with ``pytest.importorskip("lerobot")`` and this file must still load.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from lerobot_helpers import KINDS, ProjSource, widths


@pytest.fixture(params=KINDS)
def kind(request) -> str:
    return request.param


@pytest.fixture
def tiny(kind, tmp_path):
    from echo_vla.policies.lerobot_tiny import build_tiny_policy

    return build_tiny_policy(kind, tmp_path / kind, seed=0)


@pytest.fixture
def source(tiny) -> ProjSource:
    return ProjSource(*widths(tiny.policy))
