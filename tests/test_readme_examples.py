"""The README's Python examples run and print what their comments promise."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_block_after(heading: str) -> str:
    text = README.read_text(encoding="utf-8")
    start = text.index(heading)
    match = re.search(r"```python\n(.*?)```", text[start:], flags=re.S)
    assert match, f"no python block after {heading!r} in README.md"
    return match.group(1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geometry_five_liner_prints_a_quarter(seed):
    code = _python_block_after("### The geometry in five lines")
    assert len(code.strip().splitlines()) == 5
    torch.manual_seed(seed)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), {})
    lines = out.getvalue().strip().splitlines()
    assert lines[-1] == "tensor(0.2500)"
    d, phi, omega = (float(v) for v in re.findall(r"tensor\(([-0-9.e]+)\)", lines[0]))
    # the comment's values: d_L ~5.1, phi ~3.03, omega ~0.023
    assert 4.5 < d < 5.7 and 2.9 < phi < 3.1 and 0.015 < omega < 0.035
