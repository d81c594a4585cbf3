"""The README cannot drift from the CLI: every command is documented, and every command has an
`Example:` in its help."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer.main

from umat_al.cli import app

README = (Path(__file__).parent.parent / "README.md").read_text()


def commands(group, prefix: str = "umat-al"):
    for name, cmd in sorted(group.commands.items()):
        path = f"{prefix} {name}"
        if hasattr(cmd, "commands"):  # a group (typer vendors click)
            yield from commands(cmd, path)
        else:
            yield path, cmd


ALL = list(commands(typer.main.get_command(app)))


def test_there_are_commands():
    assert len(ALL) >= 10


@pytest.mark.parametrize("path,cmd", ALL, ids=[p for p, _ in ALL])
def test_command_is_in_readme(path, cmd):
    assert f"`{path}" in README or f"{path} " in README, f"{path} is not documented in README.md"


@pytest.mark.parametrize("path,cmd", ALL, ids=[p for p, _ in ALL])
def test_command_help_has_an_example(path, cmd):
    assert "Example:" in (cmd.help or ""), f"{path} has no 'Example:' in its docstring"
