"""The README cannot drift from the CLI: every command is documented, and every command has an
`Example:` in its help. The docs speak of the product as it is: no numbered work periods, issue
numbers or paths of one machine."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer.main

from umat_al.cli import app

ROOT = Path(__file__).parent.parent
README = (ROOT / "README.md").read_text()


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


#: What a reader of the docs cannot use: the numbered work periods they were written in ("session
#: 8", "sessions 10–11", "session 11's slow spell"), numbers of issues in a tracker outside the
#: repository ("issue 8"), and absolute paths of the machine they were written on ("/work/exp").
NOTEBOOK = re.compile(r"\bsessions?[ -]\d+|\bissues? #?\d+|slow spell|(?<![\w.~-])/(?:work|tmp|home|root|Users)/",
                      re.IGNORECASE)

#: Files that may still hold such references because someone is rewriting them right now. Each is an
#: expected failure, strict: once the file is clean its test fails, and it comes off this list.
BEING_REWRITTEN: dict[str, str] = {}

PROSE = sorted(p.relative_to(ROOT).as_posix() for p in [*(ROOT / "docs").glob("*.md"), ROOT / "README.md",
                                                         ROOT / "CHANGELOG.md"] if p.exists())


def notebook_lines(name: str) -> list[str]:
    """`name:LINE: text` for each line of a file that speaks of work periods, issues or machine paths."""
    text = (ROOT / name).read_text()
    return [f"{name}:{i}: {line.strip()}" for i, line in enumerate(text.splitlines(), 1) if NOTEBOOK.search(line)]


def test_the_docs_are_all_checked():
    assert "README.md" in PROSE and "docs/learning.md" in PROSE and len(PROSE) >= 8
    assert set(BEING_REWRITTEN) <= set(PROSE), "BEING_REWRITTEN names a file that is not there"


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=BEING_REWRITTEN[n])) if n in BEING_REWRITTEN else n
    for n in PROSE])
def test_docs_speak_of_the_product_as_it_is(name):
    found = notebook_lines(name)
    assert not found, "work periods, issue numbers or machine paths:\n" + "\n".join(found)


@pytest.mark.parametrize("line,bad", [
    ("when session 11 stopped", True), ("Sessions 10–11", True), ("the session-4 demo", True),
    ("what was tried for issue 8's targets", True), ("Issue #12", True), ("in session 11's slow spell", True),
    ("`/work/exp/run60.sh`", True), ("under /tmp/x", True), ("(/home/me/lib)", True),
    ("a read-only PostgreSQL session", False), ("the issue's goal", False), ("bench/results/tmp/x", False),
    ("`/srv/umat-al/lab.db`", False), ("~/work/lib", False), ("`OUT/quality.json`", False),
])
def test_what_counts_as_a_notebook_reference(line, bad):
    assert bool(NOTEBOOK.search(line)) is bad
