"""Suite-wide test settings."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread per test: the models are tiny and the machine has two shared cores, where extra
    threads spin against each other (several times slower under load) and make results less steady."""
    try:
        import torch
    except ImportError:  # the LeRobot venv's tests import torch themselves; nothing to set without it
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
