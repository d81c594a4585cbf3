"""`umat-al train / predict / evaluate` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from umat_al.cli import app
from umat_al.metric_names import TABLE2_KEYS

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out

runner = CliRunner()
TRAIN = ["--preset", "tiny", "--steps", "4", "--batch", "2", "--patch", "32", "--holdout", "0.5",
         "--val-every", "4", "--ckpt-every", "2"]


def cli(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def library(synth_library) -> Path:
    return synth_library(28, 64, 0)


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


def test_predict_reads_sigma_through_the_calibration_beside_the_model(run, library, tmp_path):
    """A round's model folder holds calibration.json (pipelines.evaluation.calibrate): predict
    gives the expected L_BRDF and its interval with it, and nothing without it."""
    import shutil

    from umat_al.calibration import Calibration, fit

    scan = sorted((library / "scans").glob("*.tif"))[0]
    bare = cli("predict", scan, "--model", run, "--out", tmp_path / "bare", "--samples", "3", "--tile", "48", "--json")
    assert bare.exit_code == 0 and "expected_l_brdf" not in json.loads(bare.output)[0]
    model = tmp_path / "model"
    shutil.copytree(run, model)
    cal = fit([-4.0, -3.5, -3.0, -2.5, -2.0], [0.20, 0.22, 0.26, 0.27, 0.33])
    (model / "calibration.json").write_text(json.dumps({"fit": cal.as_dict(), "why_not": None}))
    r = cli("predict", scan, "--model", model, "--out", tmp_path / "pred", "--samples", "3", "--tile", "48")
    assert r.exit_code == 0, r.output
    result = json.loads((tmp_path / "pred" / scan.stem / "result.json").read_text())
    assert result["expected_l_brdf"] == pytest.approx(float(Calibration.from_dict(cal.as_dict())
                                                            .expected(result["sigma_brdf"])))
    assert result["expected_low"] < result["expected_l_brdf"] < result["expected_high"]
    assert "expected L_BRDF" in r.output and "80% interval" in r.output


def test_predict_and_evaluate_measure_sigma_as_the_round_did(run, library, tmp_path):
    """calibration.json says how the round measured the σ_BRDF it calibrated (samples, tiles):
    predict and evaluate use that unless told otherwise, and predict gives no expected L_BRDF
    for a σ_BRDF measured another way."""
    import shutil

    from umat_al.calibration import fit

    scan = sorted((library / "scans").glob("*.tif"))[0]
    model = tmp_path / "model"
    shutil.copytree(run, model)
    how = {"samples": 3, "tile": 48, "overlap": 8}
    cal = fit([-4.0, -3.5, -3.0, -2.5, -2.0], [0.20, 0.22, 0.26, 0.27, 0.33])
    (model / "calibration.json").write_text(json.dumps({"fit": cal.as_dict(), "why_not": None, "sigma_from": how}))
    (same,) = json.loads(cli("predict", scan, "--model", model, "--out", tmp_path / "a", "--json").output)
    assert {k: same[k] for k in how} == how and same["expected_l_brdf"] is not None
    other = cli("predict", scan, "--model", model, "--out", tmp_path / "b", "--samples", "4")
    assert other.exit_code == 0, other.output
    assert ("no expected L_BRDF: the round calibrated σ_BRDF measured with --samples 3 (not 4)"
            in " ".join(other.output.split()))
    result = json.loads((tmp_path / "b" / scan.stem / "result.json").read_text())
    assert result["samples"] == 4 and result["tile"] == 48 and "expected_l_brdf" not in result
    report = json.loads(cli("evaluate", library, "--model", model, "--json").output)
    assert (report["samples"], report["tile"], report["overlap"]) == (3, 48, 8)
    (model / "calibration.json").write_text(json.dumps({"fit": None, "sigma_from": {**how, "samples": 1}}))
    few = cli("evaluate", library, "--model", model)
    assert few.exit_code == 2 and "measured σ_BRDF with 1 MC samples; give --samples 2" in " ".join(few.output.split())
    (model / "calibration.json").write_text(json.dumps({"fit": cal.as_dict(), "why_not": None}))  # before sigma_from
    old = cli("predict", scan, "--model", model, "--out", tmp_path / "d")
    assert old.exit_code == 0 and "does not say how its round measured σ_BRDF" in " ".join(old.output.split())
    assert json.loads((tmp_path / "d" / scan.stem / "result.json").read_text())["expected_l_brdf"] is not None
    for broken in ("[1, 2]", json.dumps({"fit": None, "sigma_from": {"samples": "many"}}),
                   json.dumps({"fit": None, "sigma_from": {**how, "tile": -5}}),
                   json.dumps({"fit": None, "sigma_from": {**how, "samples": True}}),
                   json.dumps({"fit": {"a": 1}, "sigma_from": how}), json.dumps({"fit": "x"})):
        (model / "calibration.json").write_text(broken)
        bad = cli("predict", scan, "--model", model, "--out", tmp_path / "c")
        said = " ".join(bad.output.split())
        assert bad.exit_code == 2 and "calibration.json: not a calibration file" in said, bad.output
        assert not (tmp_path / "c").exists()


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
    test = report["test"]
    assert report["n"] == 14 and set(TABLE2_KEYS) <= set(test)
    assert 0.0 <= test["artifact_rate"] <= 1.0
    assert -1.0 <= test["pearson_sigma_lbrdf"] <= 1.0
    held = json.loads((run / "heldout.json").read_text())["held_out"]
    assert [row["code"] for row in report["per_material"]] == held
    r = cli("evaluate", library, "--model", run, "--samples", "2")
    assert r.exit_code == 0 and "Pearson" in r.output and "l_brdf" in r.output
    for words in ("trivial predictor", "skill", "Spearman", "AUSE of a random ranking", "top-4 capture"):
        assert words in r.output, words
    behind = [k for k in ("l_brdf", "angular_deg") if test[f"skill_{k}"] <= 0]
    assert ("does not beat the trivial predictor" in r.output) == bool(behind)


def test_evaluate_measures_the_trivial_predictor_and_sigma_against_error(run, library):
    """The trivial predictor's numbers, recomputed here from the library's maps of the run's
    training codes; the uncertainty summary from the per-material rows."""
    import numpy as np
    import torch

    from umat_al import mapio
    from umat_al.data import read_library
    from umat_al.metrics import QUALITY_KEYS, table2

    report = json.loads(cli("evaluate", library, "--model", run, "--samples", "3", "--json").output)
    by_code = {p.code: p for p in read_library(library)}
    record = json.loads((run / "heldout.json").read_text())
    stacks = [mapio.read_maps(by_code[c].maps).to_array() for c in record["train"]]
    rough, spec = (float(np.mean([m[ch].mean() for m in stacks])) for ch in (3, 4))
    assert (report["trivial_levels"]["roughness"], report["trivial_levels"]["specular"]) == (pytest.approx(rough),
                                                                                               pytest.approx(spec))
    flat = []
    for row in report["per_material"]:
        gt = mapio.read_maps(by_code[row["code"]].maps).to_array()
        constant = np.zeros_like(gt)
        constant[2], constant[3], constant[4] = 1.0, rough, spec
        flat.append(table2(torch.from_numpy(gt), torch.from_numpy(constant)))
        assert row["trivial_l_brdf"] == pytest.approx(flat[-1]["l_brdf"], rel=1e-4)
        assert row["trivial_angular_deg"] == pytest.approx(flat[-1]["angular_deg"], rel=1e-4)
    test = report["test"]
    assert test["trivial_l_brdf"] == pytest.approx(np.mean([f["l_brdf"] for f in flat]), rel=1e-4)
    assert test["trivial_rough_l1"] == pytest.approx(np.mean([f["rough_l1"] for f in flat]), rel=1e-4)
    assert "trivial_rough_rho" not in test  # a constant map has no correlation to report
    for key in ("l_brdf", "angular_deg"):
        assert test[f"skill_{key}"] == pytest.approx(1 - test[key] / test[f"trivial_{key}"])
    assert set(QUALITY_KEYS) <= set(test) and test["topk_k"] == 4  # round(14 / 4)
    assert -1 <= test["spearman_sigma_lbrdf"] <= 1 and 0 <= test["topk_capture"] <= 1
    assert test["ause_random"] >= 0
    curves = report["sparsification"]
    assert len(curves["fraction"]) == len(curves["sigma"]) == len(curves["oracle"]) == 20
    errors = [row["l_brdf"] for row in report["per_material"]]
    assert curves["oracle"][0] == pytest.approx(np.mean(errors))
    assert curves["oracle"][-1] == pytest.approx(min(errors))  # one material left: the best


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


def test_evaluate_on_a_library_without_the_training_materials(run, library, tmp_path):
    """Another library holding only held-out materials: no trivial predictor (its constants are the
    training materials' means), said so; the rest is measured as usual."""
    import csv

    held = json.loads((run / "heldout.json").read_text())["held_out"][:2]
    with open(library / "manifest.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["code"] in held]
    with open(tmp_path / "manifest.csv", "w", newline="") as fh:
        out = csv.DictWriter(fh, fieldnames=["code", "family", "scan", "maps"])
        out.writeheader()
        out.writerows({**r, "scan": str(library / r["scan"]), "maps": str(library / r["maps"])} for r in rows)
    codes = tmp_path / "codes.txt"
    codes.write_text("\n".join(held) + "\n")
    r = cli("evaluate", tmp_path, "--model", run, "--codes-file", codes, "--samples", "2")
    assert r.exit_code == 0, r.output
    assert "trivial predictor: n/a" in r.output and "does not beat" not in r.output
    report = json.loads(cli("evaluate", tmp_path, "--model", run, "--codes-file", codes, "--samples", "2",
                            "--json").output)
    assert report["n"] == 2 and report["trivial_levels"]["roughness"] is None
    assert report["test"]["skill_l_brdf"] is None and report["test"]["skill_angular_deg"] is None
    assert all(row["trivial_l_brdf"] is None for row in report["per_material"])
    assert report["test"]["topk_k"] == 1 and abs(report["test"]["spearman_sigma_lbrdf"]) == pytest.approx(1.0)  # two materials
