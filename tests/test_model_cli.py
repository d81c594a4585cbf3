"""`umat-al train / predict / evaluate` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from umat_al.cli import app
from umat_al.metrics import TABLE2_KEYS

runner = CliRunner()
TRAIN = ["--preset", "tiny", "--steps", "4", "--batch", "2", "--patch", "32", "--holdout", "0.5",
         "--val-every", "4", "--ckpt-every", "2"]


def cli(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> Path:
    from umat_al.synth import write_library

    return write_library(tmp_path_factory.mktemp("lib") / "lib", n=28, size=64, seed=0).parent


@pytest.fixture(scope="module")
def run(library, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "tiny"
    r = cli("train", library, "--out", out, *TRAIN)
    assert r.exit_code == 0, r.output
    return out


def test_train_writes_a_run_with_its_held_out_codes(run):
    assert {"config.json", "heldout.json", "history.json", "checkpoints"} <= {p.name for p in run.iterdir()}
    record = json.loads((run / "heldout.json").read_text())
    held, trained = record["held_out"], record["train"]
    assert len(held) == 14 and len(trained) == 14 and not set(held) & set(trained)
    assert len({code.rsplit("-", 1)[0] for code in held}) == 14  # one per family
    history = json.loads((run / "history.json").read_text())
    assert history["step"] == 4 and history["val"][-1]["step"] == 4


def test_train_refuses_to_overwrite_and_resumes(run, library):
    r = cli("train", library, "--out", run, *TRAIN)
    assert r.exit_code != 0 and "--resume" in r.output
    r = cli("train", library, "--out", run, *TRAIN, "--seed", "5", "--resume")
    assert r.exit_code != 0 and "different run" in r.output
    r = cli("train", library, "--out", run, *TRAIN[:2], "--steps", "6", *TRAIN[4:], "--resume", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["step"] == 6


def test_train_on_a_folder_without_manifest(tmp_path):
    r = cli("train", tmp_path, "--out", tmp_path / "run", *TRAIN)
    assert r.exit_code != 0 and "manifest.csv" in r.output


def test_predict_writes_maps_sigma_renders_and_result(run, library, tmp_path):
    scans = sorted((library / "scans").glob("*.tif"))[:2]
    r = cli("predict", *scans, "--model", run, "--out", tmp_path / "pred", "--samples", "3", "--tile", "48",
            "--json")
    assert r.exit_code == 0, r.output
    results = json.loads(r.output)
    assert len(results) == 2
    for scan, result in zip(scans, results):
        folder = tmp_path / "pred" / scan.stem
        names = {p.name for p in folder.iterdir()}
        assert {"maps.exr", "normal.png", "roughness.png", "specular.png", "sigma.exr", "sigma_brdf.png",
                "sigma_normals.png", "result.json"} <= names
        assert len([n for n in names if n.startswith("render_")]) == 3
        on_disk = json.loads((folder / "result.json").read_text())
        assert on_disk["sigma_brdf"] == result["sigma_brdf"] and on_disk["model"]["step"] >= 4
        assert set(on_disk["sigma"]) == {"normals", "roughness", "specular"}
        assert on_disk["timings"]["total_s"] > 0 and on_disk["model"]["generator_sha256"]
    from umat_al import mapio

    maps = mapio.read_maps(tmp_path / "pred" / scans[0].stem / "maps.exr")
    assert maps.size == (64, 64)


def test_predict_a_bad_scan_names_it(run, tmp_path):
    bad = tmp_path / "broken.tif"
    bad.write_bytes(b"not a tiff at all")
    r = cli("predict", bad, "--model", run, "--out", tmp_path / "pred", "--samples", "0")
    assert r.exit_code != 0 and "broken.tif" in r.output and "Traceback" not in r.output
    r = cli("predict", tmp_path / "missing.tif", "--model", run, "--out", tmp_path / "pred")
    assert r.exit_code != 0 and "missing.tif" in r.output


def test_predict_with_a_missing_model(tmp_path, library):
    scan = next((library / "scans").glob("*.tif"))
    r = cli("predict", scan, "--model", tmp_path / "no-run", "--out", tmp_path / "pred")
    assert r.exit_code != 0 and "no-run" in r.output


def test_evaluate_held_out_json(run, library):
    r = cli("evaluate", library, "--model", run, "--samples", "3", "--json")
    assert r.exit_code == 0, r.output
    report = json.loads(r.output)
    assert report["n"] == 14 and set(report["metrics"]) == set(TABLE2_KEYS)
    assert 0.0 <= report["artifact_rate"] <= 1.0
    assert -1.0 <= report["pearson_sigma_lbrdf"] <= 1.0
    held = json.loads((run / "heldout.json").read_text())["held_out"]
    assert [row["code"] for row in report["per_material"]] == held
    r = cli("evaluate", library, "--model", run, "--samples", "2")
    assert r.exit_code == 0 and "Pearson" in r.output and "l_brdf" in r.output


def test_evaluate_refuses_training_codes(run, library, tmp_path):
    trained = json.loads((run / "heldout.json").read_text())["train"]
    codes = tmp_path / "codes.txt"
    codes.write_text(f"# mine\n{trained[0]}\n")
    r = cli("evaluate", library, "--model", run, "--codes-file", codes)
    assert r.exit_code != 0 and "trained on" in r.output and trained[0] in r.output
    held = json.loads((run / "heldout.json").read_text())["held_out"]
    codes.write_text(f"{held[0]}\n{held[1]}\n")
    r = cli("evaluate", library, "--model", run, "--codes-file", codes, "--samples", "2", "--json")
    assert r.exit_code == 0 and json.loads(r.output)["n"] == 2


def test_evaluate_a_corrupt_model(run, library, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    for weights in (copy / "checkpoints").rglob("generator.safetensors"):
        weights.write_bytes(weights.read_bytes()[:100])
    r = cli("evaluate", library, "--model", copy, "--json")
    assert r.exit_code != 0 and "generator.safetensors" in r.output and "corrupt" in r.output
