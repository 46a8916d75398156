"""Every `echo-vla <verb> --help` at 80 columns reads as a newcomer needs it: each command listed with its
whole summary, each option described, no type shown on a flag, no default cut off."""

from __future__ import annotations

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from echo_vla.cli import app

runner = CliRunner()
ROOT = get_command(app)


def _paths(group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):  # a group (typer bundles its own click)
            out += _paths(cmd, (*prefix, name))
        else:
            out.append((*prefix, name))
    return out


def _command(path: tuple[str, ...]):
    cmd = ROOT
    for name in path:
        cmd = cmd.commands[name]
    return cmd


def _help(path: tuple[str, ...]) -> str:
    res = runner.invoke(app, [*path, "--help"], terminal_width=80, env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.parametrize("path", _paths(ROOT), ids=lambda p: " ".join(p) or "echo-vla")
def test_help_at_80_columns(path):
    out = _help(path)
    assert "<bool>" not in out  # flags take no value
    assert "…" not in out and "│" not in out  # nothing cut off by a table column
    assert all(len(line) <= 80 for line in out.splitlines())
    cmd = _command(path)
    for param in cmd.params:
        if param.param_type_name == "option" and "--help" not in param.opts:
            assert param.help, f"{' '.join(path)} {param.opts[0]} has no description"
    if hasattr(cmd, "commands"):
        listing = out.split("Commands:", 1)[1]
        assert "..." not in listing, f"a summary is cut off:\n{listing}"  # first sentences fit the listing


def test_defaults_in_help_text_are_printed_literally():
    out = _help(("viz",))
    assert "figure [default: benchmarks/results/retrieval.json if present]" in " ".join(out.split())
