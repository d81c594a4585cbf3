"""The one atomic writer (`umat_al.io.atomic`, `atomic_dir`): every file the product writes gets
the permissions an ordinary open() gives (0666 & ~umask; folders 0777 & ~umask), a failing write
changes nothing and leaves no temp file, and fsync is there when asked for.

Issue 9: report.html, report.json and the generator's weights came out 0600 (mkstemp's and
safetensors' mode), the σ EXR of a prediction a fixed 0644 and the store a fixed 0444, whatever
the umask, so a lab manager could not read what the service user wrote.
"""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from test_rounds import cli, make_lab
from umat_al import checkpoint, io
from umat_al.errors import UnwritableImage

UMASKS = (0o022, 0o027)


@pytest.fixture(params=UMASKS, ids=lambda m: f"umask{m:03o}")
def umask(request):
    """The process's umask for the test (a service user's 022, a lab group's 027)."""
    before = os.umask(request.param)
    yield request.param
    os.umask(before)


def wrong_modes(root: Path, mask: int, *, files: int = 0o666, dirs: int = 0o777) -> dict[str, str]:
    """Everything under `root` (symlinks aside) whose permissions are not `files`/`dirs` & ~mask."""
    wrong = {}
    for p in root.rglob("*"):
        if p.is_symlink():
            continue
        want = (dirs if p.is_dir() else files) & ~mask
        if stat.S_IMODE(p.stat().st_mode) != want:
            wrong[str(p.relative_to(root))] = f"{stat.S_IMODE(p.stat().st_mode):o}, not {want:o}"
    return wrong


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --- the writer ----------------------------------------------------------------------------------

def test_the_umask_gives_the_mode_of_new_and_replaced_files(tmp_path, umask):
    new = io.atomic_bytes(tmp_path / "new.json", b"{}\n")
    old = tmp_path / "old.html"
    old.write_text("before")
    old.chmod(0o600)
    io.atomic(old, lambda tmp: Path(tmp).write_text("after"))
    image = io.write_scan(tmp_path / "scan.tif", np.full((3, 4, 4), 0.5, np.float32))
    assert old.read_text() == "after"
    assert {p.name: mode(p) for p in (new, old, image)} == dict.fromkeys(["new.json", "old.html", "scan.tif"],
                                                                        0o666 & ~umask)


def test_a_folder_gets_the_umasks_mode_whatever_it_was_filled_from(tmp_path, umask):
    source = tmp_path / "source"
    source.mkdir(mode=0o700)
    (source / "a.txt").write_text("a")
    with io.atomic_dir(tmp_path / "copy") as tmp:
        assert tmp.parent == tmp_path and not (tmp_path / "copy").exists()
        shutil.copytree(source, tmp, dirs_exist_ok=True)  # copies the source's 0700 onto tmp
    assert mode(tmp_path / "copy") == 0o777 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "source"]


def test_a_failing_write_leaves_the_target_and_no_temp_file(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")

    def half_then_fail(tmp: str) -> None:
        Path(tmp).write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        io.atomic(target, half_then_fail)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_a_failing_rename_leaves_the_target_and_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "LATEST"
    target.write_text("step-1\n")

    def refuse(src, dst):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match="I/O error"):
        io.atomic_bytes(target, b"step-2\n", fsync=True)
    assert target.read_text() == "step-1\n"
    assert [p.name for p in tmp_path.iterdir()] == ["LATEST"]


def test_a_failing_folder_leaves_the_old_one_and_no_temp_folder(tmp_path):
    (tmp_path / "step").mkdir()
    (tmp_path / "step" / "meta.json").write_text("old")
    with pytest.raises(RuntimeError, match="killed"):
        with io.atomic_dir(tmp_path / "step") as tmp:
            (tmp / "meta.json").write_text("new")
            raise RuntimeError("killed")
    assert [p.name for p in tmp_path.iterdir()] == ["step"]
    assert (tmp_path / "step" / "meta.json").read_text() == "old"


def test_an_image_into_a_folder_it_cannot_write_is_unwritable_image(tmp_path, monkeypatch):
    def refuse(**kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(io.tempfile, "mkstemp", refuse)
    with pytest.raises(UnwritableImage, match=r"p\.png: cannot write a file in .*Permission denied"):
        io.write_preview(tmp_path / "p.png", np.zeros((1, 4, 4), np.float32))
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def fsyncs(monkeypatch) -> list[tuple[str, bool]]:
    """(what, was it a folder) of every os.fsync call."""
    calls = []
    real = os.fsync

    def spy(fd: int) -> None:
        calls.append(("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file", os.readlink(f"/proc/self/fd/{fd}")))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return calls


def test_fsync_is_off_unless_asked(tmp_path, fsyncs):
    io.atomic_bytes(tmp_path / "a", b"a")
    with io.atomic_dir(tmp_path / "d") as tmp:
        (tmp / "f").write_text("f")
    assert fsyncs == []


def test_fsync_syncs_the_file_before_the_rename_and_the_folder_after(tmp_path, fsyncs):
    io.atomic_bytes(tmp_path / "a.json", b"{}", fsync=True)
    (kind1, first), (kind2, second) = fsyncs
    assert kind1 == "file" and Path(first).name.startswith(".a.json.") and Path(first).parent == tmp_path
    assert (kind2, Path(second)) == ("dir", tmp_path)


def test_fsync_of_a_folder_syncs_what_it_holds_then_it_then_its_parent(tmp_path, fsyncs):
    with io.atomic_dir(tmp_path / "step", fsync=True) as tmp:
        (tmp / "weights").write_bytes(b"w")
    kinds = [k for k, _ in fsyncs]
    assert kinds == ["file", "dir", "dir"]
    assert Path(fsyncs[0][1]).name == "weights" and Path(fsyncs[1][1]).name.startswith(".step.")
    assert Path(fsyncs[2][1]) == tmp_path


def test_checkpoint_json_is_fsynced_and_unchanged_in_content(tmp_path, fsyncs):
    checkpoint.write_json_atomic(tmp_path / "history.json", {"b": [1.5], "a": Path("x")})
    assert (tmp_path / "history.json").read_text() == '{\n "a": "x",\n "b": [\n  1.5\n ]\n}'
    assert [k for k, _ in fsyncs] == ["file", "dir"]


# --- everything the product writes ---------------------------------------------------------------

def test_a_synthetic_library_follows_the_umask(tmp_path, umask):
    from umat_al.synth import write_library

    write_library(tmp_path / "lib", n=2, size=16, seed=0)
    assert {"manifest.csv", "synth.json", "contact_sheet.png"} <= {p.name for p in (tmp_path / "lib").iterdir()}
    assert wrong_modes(tmp_path / "lib", umask) == {}


@pytest.mark.slow
def test_every_file_a_round_writes_follows_the_umask(tmp_path, library, umask):
    """A cold start, the lab's measurements, round 1 (train, score, pick, report), then a
    prediction with its model: every file and folder in the runs folder, the prediction's and
    the store's (read-only: 0444 & ~umask) have the umask's permissions."""
    from umat_al.checkpoint import load_generator
    from umat_al.prediction_files import save_prediction

    cat = make_lab(tmp_path, library)
    assert cli(cat, "round", "run").exit_code == 0
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")
    assert r.exit_code == 0 and "waiting for 6" in r.output, r.output

    runs = tmp_path / "lab.runs"
    written = {p.relative_to(runs).as_posix() for p in runs.rglob("*") if not p.is_symlink()}
    round1 = "lab/round-1"
    assert {f"{round1}/report.html", f"{round1}/report.json"} <= written
    ckpts = sorted(p for p in written if "/checkpoints/" in p)
    assert any(p.endswith("/LATEST") for p in ckpts) and any(p.endswith("generator.safetensors") for p in ckpts)
    assert any(p.startswith(f"{round1}/thumbs/") for p in written)
    assert wrong_modes(runs, umask) == {}
    assert wrong_modes(tmp_path / "lab.store", umask, files=0o444) == {}

    run = next(p.parent for p in runs.rglob("checkpoints") if p.is_dir())
    scan = sorted((library / "scans").iterdir())[0]
    out = tmp_path / "prediction"
    result = save_prediction(load_generator(run), scan, out, samples=2, tile=64, overlap=8)
    assert {"maps.exr", "sigma.exr", "scan.png"} <= set(result["files"])
    assert wrong_modes(out, umask) == {}
    cat.close()
