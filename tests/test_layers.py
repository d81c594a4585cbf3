"""The direction of imports (DESIGN.md): no circles, even behind imports inside functions."""

import ast
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("umat_al", "catalog", "pipelines")


def imports(path: Path) -> set[str]:
    """Every project module `path` imports, at the top or inside a function."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return {n for n in names if n.split(".")[0] in PACKAGES}


def module_graph() -> dict[str, set[str]]:
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
               for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if "migrations" not in p.parts}
    return {name: {m for m in imports(path) if m in modules and m != name} for name, path in modules.items()}


def circle(graph: dict[str, set[str]]) -> list[str]:
    """One circle of imports in `graph` (a list of modules, the first repeated last), or []."""
    # A package importing its own submodules (the CLI registering its commands) is not a circle.
    deps = {a: {b for b in bs if not b.startswith(a + ".")} for a, bs in graph.items()}
    try:
        graphlib.TopologicalSorter(deps).prepare()
    except graphlib.CycleError as e:
        return list(e.args[1])
    return []


def test_no_module_imports_one_that_imports_it_back():
    assert circle(module_graph()) == []


def test_a_circle_of_three_modules_is_found():
    found = circle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "cli": {"cli.sub"}, "cli.sub": {"cli"}})
    assert set(found) == {"a", "b", "c"} and found[0] == found[-1]


@pytest.mark.parametrize("low, high", [("catalog", "pipelines"), ("catalog", "umat_al"), ("umat_al", "catalog"),
                                       ("umat_al", "pipelines")])
def test_lower_layers_do_not_import_higher_ones(low, high):
    graph = {k: v for k, v in module_graph().items() if not k.startswith("umat_al.cli")}  # the CLI drives them all
    if low == "catalog" and high == "umat_al":
        graph = {k: {m for m in v if m != "umat_al.errors"} for k, v in graph.items()}
    wrong = sorted(f"{a} -> {b}" for a, deps in graph.items() if a.startswith(low) for b in deps
                   if b.startswith(high))
    assert wrong == []


def test_reading_rounds_and_the_catalog_needs_no_torch():
    """What the reports, `round status` and `campaign create` import loads no torch (the reason the
    few imports of torch inside their functions are there)."""
    import subprocess
    import sys

    code = ("import sys, catalog.db, pipelines.campaigns, pipelines.report, pipelines.round_metrics; "
            "print(sorted(m for m in ('torch', 'umat_al.model') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
