"""A measurement manifest cannot reach outside its folder through a sibling map file (issue 23,
security 2): every file a row leads to — the per-map files beside the one it names, not only that
one — lies inside the manifest's folder once links are followed, as an imported directory's do.
Refused: one line naming the row and the file, exit 4, nothing read from outside, nothing changed."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from umat_al import mapio
from umat_al.cli import app
from test_import_bad_input import lab, library, snapshot, write_manifest  # noqa: F401 (fixtures)

runner = CliRunner()
pytestmark = pytest.mark.both_backends


def per_map_row(lib: Path, rows: list[dict], index: int, folder: str = "incoming") -> tuple[dict, list[Path]]:
    """Row `index` of the library with its maps as three PNGs in lib/`folder`, named by its normals."""
    (lib / folder).mkdir(exist_ok=True)
    code = rows[index]["code"]
    written = mapio.write_maps(lib / folder / f"{code}.png", mapio.read_maps(lib / rows[index]["maps"]))
    return dict(rows[index], maps=f"{folder}/{written[0].name}"), written


def move_outside(lib: Path, sibling: Path) -> Path:
    """Move `sibling` to a folder beside the library and leave a link to it in its place."""
    outside = lib.parent / "outside"
    outside.mkdir(exist_ok=True)
    target = outside / sibling.name
    sibling.rename(target)
    sibling.symlink_to(Path("..") / ".." / "outside" / sibling.name)  # relative, as in the issue
    assert sibling.resolve() == target.resolve()
    return target


@pytest.fixture
def reads(monkeypatch) -> list[Path]:
    """Every image file mapio opens, links followed."""
    opened, real = [], mapio.opened

    def spy(path, limit):
        opened.append(Path(path).resolve())
        return real(path, limit)

    monkeypatch.setattr(mapio, "opened", spy)
    return opened


def test_a_sibling_linking_outside_the_manifests_folder_is_refused(lab, reads):
    db, lib, rows = lab
    row, written = per_map_row(lib, rows, 3)
    rough = next(p for p in written if p.stem.endswith("_roughness"))
    target = move_outside(lib, rough)
    manifest = write_manifest(lib / "measured.csv", [row])
    before = snapshot(db)
    r = runner.invoke(app, ["import", "measurements", "--manifest", str(manifest), "--db", str(db)])
    assert r.exit_code == 4, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert f"measured.csv:2 ({row['maps']})" in r.output and f"{rough}: links outside the folder {lib}" in r.output
    assert target.resolve() not in reads  # not read, let alone stored
    assert snapshot(db) == before


def test_a_sibling_linking_outside_an_imported_directory_is_refused(lab):
    db, lib, rows = lab
    _, written = per_map_row(lib, rows, 4, folder="dropbox")
    spec = next(p for p in written if p.stem.endswith("_specular"))
    move_outside(lib, spec)
    before = snapshot(db)
    r = runner.invoke(app, ["import", "measurements", str(lib / "dropbox"), "--db", str(db)])
    assert r.exit_code == 4, r.output
    assert "links outside the import directory" in r.output and spec.name in r.output
    assert snapshot(db) == before


def test_map_files_within_a_folder(tmp_path):
    """The check itself: a sibling may link elsewhere inside the folder, not out of it."""
    from umat_al.errors import BadMaps

    inside = tmp_path / "in"
    inside.mkdir()
    for tag in ("normal", "roughness", "specular"):
        (inside / f"real_{tag}.png").write_bytes(b"x")
        (inside / f"alias_{tag}.png").symlink_to(inside / f"real_{tag}.png")
    assert len(mapio.map_files(inside / "alias_normal.png", within=inside)) == 3
    (inside / "alias_specular.png").unlink()
    (inside / "alias_specular.png").symlink_to(tmp_path / "elsewhere.png")
    (tmp_path / "elsewhere.png").write_bytes(b"x")
    with pytest.raises(BadMaps, match="alias_specular.png: links outside the folder"):
        mapio.map_files(inside / "alias_normal.png", within=inside)
    with pytest.raises(BadMaps, match="links outside"):
        mapio.read_maps(inside / "alias_normal.png", within=inside)
    assert len(mapio.map_files(inside / "alias_normal.png")) == 3  # no folder given: no such rule
