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


def options(path: str) -> dict[str, object]:
    """The click parameters of one command, by name."""
    return {p.name: p for p in dict(ALL)[path].params}


@pytest.mark.parametrize("path", ["umat-al campaign create", "umat-al experiment"])
def test_choices_and_defaults_come_from_the_registries(path):
    from pipelines.campaigns import DEFAULT_BUDGETS, DEFAULT_PRESET, DEFAULT_STRATEGY
    from umat_al.model import PRESETS
    from umat_al.strategies import PAPER_STRATEGIES, STRATEGIES

    params = options(path)
    strategy = params.get("strategy") or params["strategies"]
    assert all(name in strategy.help for name in STRATEGIES)
    assert all(name in params["preset"].help for name in PRESETS)
    assert params["preset"].default == DEFAULT_PRESET
    assert [float(b) for b in params["budgets"].default.split(",")] == list(DEFAULT_BUDGETS)
    expected = DEFAULT_STRATEGY if path.endswith("create") else ",".join(PAPER_STRATEGIES)
    assert strategy.default == expected


def test_the_cli_lists_presets_without_importing_torch():
    import subprocess
    import sys

    code = "import sys, umat_al.cli; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() \
        == "False"
