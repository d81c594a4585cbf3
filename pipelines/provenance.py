"""Where an experiment's numbers come from: the code, the library, and how to make the library again.

- `commit()`: the checkout's commit (`git rev-parse --short HEAD`), or "unknown" outside git.
- `numbers_code()`: a fingerprint of the code that decides a round's numbers, module by module.
  The modules are `NUMBERS_ROOTS` (the pipelines steps that train, evaluate, score and pick, and
  the test split's rule) and every module of the science (`umat_al`) they import, directly or
  through others, found by reading their imports; less `NOT_NUMBERS` (exception classes, metric
  names).  Each module's digest is the sha256 of its syntax tree with the docstrings dropped
  (comments never reach the tree), so a comment or a docstring changes nothing, while any change
  to code does, even one that happens to keep the numbers.  The torch version is one more entry.
- `library_hash(library)`: the sha256 over the manifest and every scan and map file it lists
  (relative path and content hash of each, sorted): the same library gives the same hash
  wherever it lies.
- `synth_settings(library)` / `make_library(library, synth)`: the settings a synthetic library
  records in its `synth.json`, and the library written again from them (`umat_al.synth`: the
  same settings give byte-identical files).
"""

from __future__ import annotations

import ast
import csv
import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

from catalog.store import sha256_file
from umat_al.errors import BadManifest

ROOT = Path(__file__).resolve().parents[1]
#: The modules whose code makes a round's numbers (with the `umat_al` modules they import).
NUMBERS_ROOTS = ("pipelines.recipe", "pipelines.jobs", "pipelines.evaluation", "pipelines.selecting",
                 "pipelines.campaigns", "pipelines.stopping", "pipelines.round_metrics", "catalog.splits")
#: Modules reached from them that hold no arithmetic: messages and names.
NOT_NUMBERS = ("umat_al", "umat_al.errors", "umat_al.metric_names")
SCIENCE = "umat_al"
SYNTH_GENERATOR = "umat-al synth"
#: What `umat_al.synth.write_library` takes from a library's recorded settings.
SYNTH_KEYS = ("n", "size", "seed", "mix", "ood_fraction")


def commit() -> str:
    """`git rev-parse --short HEAD` of the checkout, or "unknown" (no git, not a repository)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


# --- the code ------------------------------------------------------------------------------------

def _path(module: str) -> Path | None:
    """The source file of a project module (None where there is none)."""
    base = ROOT.joinpath(*module.split("."))
    for path in (base / "__init__.py", base.with_suffix(".py")):
        if path.is_file():
            return path
    return None


def _imports(tree: ast.AST) -> set[str]:
    """Every absolute import of a module, at the top or inside a function (`a.b` and `a.b.name`)."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def numbers_modules() -> list[str]:
    """NUMBERS_ROOTS and the science modules they reach, less NOT_NUMBERS, sorted."""
    found: set[str] = set()
    todo = list(NUMBERS_ROOTS)
    while todo:
        module = todo.pop()
        path = _path(module)
        if module in found or path is None:
            continue
        found.add(module)
        todo += [m for m in _imports(ast.parse(path.read_text(encoding="utf-8")))
                 if m.split(".")[0] == SCIENCE and not m.startswith(f"{SCIENCE}.cli")]
    return sorted(found - set(NOT_NUMBERS))


def _without_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body \
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return tree


def code_digest(path: Path) -> str:
    """sha256 (16 hex digits) of a module's syntax tree without its docstrings."""
    tree = _without_docstrings(ast.parse(path.read_text(encoding="utf-8")))
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()[:16]


def numbers_code() -> dict[str, str]:
    """{relative path of each numbers module: its digest, "torch": torch's version}."""
    import torch

    out = {_path(m).relative_to(ROOT).as_posix(): code_digest(_path(m)) for m in numbers_modules()}
    return {**out, "torch": str(torch.__version__)}


def code_differences(recorded: dict[str, str], now: dict[str, str]) -> list[str]:
    """The entries (module paths, "torch") whose fingerprints differ or that one side lacks."""
    return sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k))


# --- the library -----------------------------------------------------------------------------------

def library_files(library: Path) -> list[str]:
    """The manifest and every scan and map file it lists, relative to the library, sorted."""
    manifest = library / "manifest.csv"
    try:
        with open(manifest, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise BadManifest(f"{manifest}: cannot be read ({e.strerror or e})") from None
    files = {"manifest.csv"}
    for row in rows:
        files.update(v.strip() for k in ("scan", "maps") if (v := (row.get(k) or "")).strip())
    return sorted(files)


def library_hash(library: Path) -> str:
    """The library's sha256: over "relative path, sha256" of each of `library_files`."""
    lines = []
    for rel in library_files(library):
        path = library / rel
        if not path.is_file():
            raise BadManifest(f"{library / 'manifest.csv'}: lists {rel}, which is missing from {library}")
        lines.append(f"{rel}\t{sha256_file(path)}")
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def synth_settings(library: Path) -> dict[str, Any] | None:
    """The settings `umat-al synth` made the library with (its synth.json), or None (not a synth library)."""
    try:
        marker = json.loads((library / "synth.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(marker, dict) or marker.get("generator") != SYNTH_GENERATOR:
        return None
    settings = marker.get("settings")
    return dict(settings) if isinstance(settings, dict) else None


def make_library(library: Path, synth: dict[str, Any]) -> Path:
    """Write the synthetic library `synth` describes into `library` (new or empty); its manifest."""
    from umat_al.synth import write_library

    return write_library(library, **{k: synth[k] for k in SYNTH_KEYS if k in synth})
