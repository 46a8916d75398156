"""Without LeRobot (the main Python 3.11 suite) the adapter module still imports and says what is missing."""

from __future__ import annotations

import importlib.util

import pytest

if importlib.util.find_spec("lerobot") is not None:
    pytest.skip("LeRobot is installed: the integration tests cover it", allow_module_level=True)

from echo_vla.policies import lerobot as adapters  # noqa: E402


def test_loader_explains_how_to_get_lerobot():
    with pytest.raises(ImportError, match=r"Python >= 3\.12.*make test-lerobot"):
        adapters.load_lerobot_policy("lerobot:lerobot/pi0_base")


def test_spec_is_checked_before_importing_lerobot():
    with pytest.raises(ValueError, match="empty LeRobot policy spec"):
        adapters.load_lerobot_policy("lerobot:")


def test_adapter_table_covers_the_three_policy_types():
    assert set(adapters.ADAPTERS) == {"pi0", "pi05", "smolvla"}
    assert adapters.ADAPTERS["pi05"].policy_type == "pi05"
    with pytest.raises(ValueError, match="no ECHO adapter"):
        adapters.adapter_for(object())
