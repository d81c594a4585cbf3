"""The learning-curve bench runs end to end on a tiny library and carries results on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # trains a model
BENCH = Path(__file__).resolve().parents[1] / "bench" / "learning_curve.py"
TINY = ["--fractions", "50", "--seeds", "0", "--steps", "2", "--set", "min_steps=1", "--set", "samples=2",
        "--set", "tile=64", "--set", "train.batch=2", "--set", "train.patch=32"]


def bench(library: Path, out: Path, *, ok: bool = True) -> str:
    done = subprocess.run([sys.executable, str(BENCH), "--library", str(library), "--out", str(out), *TINY],
                          capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert (done.returncode == 0) == ok, done.stderr
    return done.stdout if ok else done.stderr


def test_learning_curve_trains_evaluates_and_calibrates_then_carries_on(synth_library, tmp_path):
    sys.path.insert(0, str(BENCH.parent))
    from learning_curve import split

    from umat_al.data import read_library

    library = synth_library(84, 64, 5)  # 6 per family: one test material each
    said = bench(library, tmp_path)
    (result,) = tmp_path.glob("*/50-seed0.json")
    row = json.loads(result.read_text())
    _, test = split(read_library(library))
    assert row["n_measured"] == 35 and row["n_val"] == 4 and not set(row["validation"]) & {p.code for p in test}
    assert 0 < row["l_brdf"] < 1 and 0 <= row["coverage"] <= 1 and row["calibration_slope"] >= 0
    assert "50% seed 0: L_BRDF" in said and "coverage" in said
    del row["coverage"]  # a result written before the bench measured the calibration
    result.write_text(json.dumps(row))
    bench(library, tmp_path)
    again = json.loads(result.read_text())
    assert 0 <= again["coverage"] <= 1 and again["train_s"] == row["train_s"]  # not retrained
    assert again["library"] == json.loads((library / "synth.json").read_text())["settings"]
    assert again["library"]["n"] == 84 and again["library"]["size"] == 64 and again["code"]  # the commit

    # bench/train_gap.py scores the same run on its fitted, validation and test materials; on the
    # test split it agrees with the learning curve's own numbers.
    gap = subprocess.run([sys.executable, str(BENCH.parent / "train_gap.py"), "--library", str(library),
                          str(result.with_suffix("")), "--tile", "64", "--overlap", "16"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert gap.returncode == 0, gap.stderr
    lines = {line.split()[0]: line for line in gap.stdout.splitlines()[1:]}
    assert set(lines) == {"fitted", "validation", "test"}
    assert f"n={row['n_fit']} " in lines["fitted"] and f"n={row['n_val']} " in lines["validation"]
    assert f"n={len(test)} " in lines["test"]
    assert f"l_brdf {row['l_brdf']:.4f} (trivial {row['trivial_l_brdf']:.4f})" in lines["test"]
    assert f"angular_deg {row['angular_deg']:.4f} (trivial {row['trivial_angular_deg']:.4f})" in lines["test"]


def test_learning_curve_refuses_a_result_measured_on_another_library(synth_library, tmp_path):
    library = synth_library(84, 64, 5)
    settings = sorted(TINY[i + 1] for i, a in enumerate(TINY) if a == "--set")
    out = tmp_path / "-".join([library.resolve().name, *settings])  # the bench's folder for these settings
    out.mkdir()
    other = {"n": 280, "size": 256, "seed": 0, "mix": "lab"}
    (out / "50-seed0.json").write_text(json.dumps({"share": 50, "seed": 0, "library": other, "train_s": 1.0}))
    said = bench(library, tmp_path, ok=False)
    assert f"{out / '50-seed0.json'}: measured on another library" in said and "'mix': 'lab'" in said
    assert not (out / "50-seed0").exists()  # refused before training


def test_learning_curve_refuses_a_named_result_trained_with_other_settings(synth_library, tmp_path):
    library = synth_library(84, 64, 5)
    out = tmp_path / f"{library.resolve().name}-probe"  # --name probe: the settings are not in the name
    out.mkdir()
    made = json.loads((library / "synth.json").read_text())["settings"]
    (out / "50-seed0.json").write_text(json.dumps({"share": 50, "seed": 0, "library": made, "train_s": 1.0,
                                                  "preset": "tiny", "max_steps": 2, "settings": {"epochs": 9}}))
    done = subprocess.run([sys.executable, str(BENCH), "--library", str(library), "--out", str(tmp_path),
                           "--name", "probe", *TINY], capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert done.returncode != 0
    assert f"{out / '50-seed0.json'}: trained with" in done.stderr and '"epochs": 9' in done.stderr
    assert not (out / "50-seed0").exists()  # refused before training


def test_learning_curve_refuses_a_result_of_another_round_recipe(synth_library, tmp_path):
    """A row trained before the default recipe changed is not mixed into the new default's rows."""
    library = synth_library(84, 64, 5)
    out = tmp_path / f"{library.resolve().name}-probe"
    out.mkdir()
    made = json.loads((library / "synth.json").read_text())["settings"]
    settings = {"min_steps": 1, "samples": 2, "tile": 64, "train": {"batch": 2, "patch": 32}}
    (out / "50-seed0.json").write_text(json.dumps({"share": 50, "seed": 0, "library": made, "train_s": 1.0,
                                                  "preset": "tiny", "max_steps": 2, "settings": settings,
                                                  "subset": "stratified", "recipe": {"lr_g": 0.5}}))
    done = subprocess.run([sys.executable, str(BENCH), "--library", str(library), "--out", str(tmp_path),
                           "--name", "probe", *TINY], capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert done.returncode != 0
    assert f"{out / '50-seed0.json'}: trained with" in done.stderr and '"lr_g": 0.5' in done.stderr
    assert not (out / "50-seed0").exists()


def test_the_summary_gives_a_spread_only_where_seeds_give_one():
    sys.path.insert(0, str(BENCH.parent))
    from learning_curve import summary

    def row(share, seed, l_brdf, angular):
        return {"share": share, "seed": seed, "n_measured": int(share), "l_brdf": l_brdf, "angular_deg": angular,
                "train_s": 10.0}

    lines = summary([row(10, 0, 0.30, 20.0), row(100, 0, 0.24, 14.0), row(100, 1, 0.26, 16.0)])
    assert "nan" not in "\n".join(lines)
    assert "l_brdf 0.3000  angular_deg 20.0000  skill_l_brdf —" in lines[0] and "seeds=1" in lines[0]
    assert "l_brdf 0.2500 ± 0.0141  angular_deg 15.0000 ± 1.4142" in lines[1] and "train 20 s" in lines[1]
    assert lines[2:] == ["angular_deg: 100% / 10% = 0.750", "l_brdf: 100% / 10% = 0.833"]


def test_train_gap_refuses_a_folder_that_is_not_a_run_of_this_library(synth_library, tmp_path):
    library = synth_library(84, 64, 5)
    gap = [sys.executable, str(BENCH.parent / "train_gap.py"), "--library", str(library)]
    none = subprocess.run([*gap, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert none.returncode != 0 and f"{tmp_path}: not a training run" in none.stderr
    other = tmp_path / "other"
    other.mkdir()
    (other / "heldout.json").write_text(json.dumps({"train": ["velvet-9999"], "held_out": []}))
    before = sorted(p.name for p in other.iterdir())
    wrong = subprocess.run([*gap, str(other)], capture_output=True, text=True, timeout=120)
    assert wrong.returncode != 0 and "velvet-9999" in wrong.stderr and "another library?" in wrong.stderr
    assert sorted(p.name for p in other.iterdir()) == before  # reads only


def test_a_warm_learning_curve_starts_each_share_from_the_previous_ones_model(synth_library, tmp_path):
    """`--warm`: the 50% row fine-tunes the 25% model of its seed for warm_epochs passes over the
    materials it adds (the subsets nest); bench/warm_vs_scratch.py pairs it with a scratch row."""
    import math

    library = synth_library(84, 64, 5)
    args = ["--fractions", "25,50", "--seeds", "0", "--steps", "40", "--set", "epochs=2", "--set", "warm_epochs=1",
            "--set", "min_steps=1", "--set", "samples=2", "--set", "tile=64", "--set", "train.batch=2",
            "--set", "train.patch=32"]
    run = lambda *extra: subprocess.run([sys.executable, str(BENCH), "--library", str(library), "--out", str(tmp_path),
                                         *args, *extra], capture_output=True, text=True, timeout=300,
                                        env={**os.environ, "OMP_NUM_THREADS": "1"})
    done = run("--warm", "--name", "warm")
    assert done.returncode == 0, done.stderr
    folder = tmp_path / f"{library.name}-warm"
    first, second = (json.loads((folder / f"{s}-seed0.json").read_text()) for s in (25, 50))
    fitted = [set(json.loads((folder / f"{s}-seed0" / "heldout.json").read_text())["train"]) for s in (25, 50)]
    assert first["warm_from"] is None and first["steps_done"] == math.ceil(2 * len(fitted[0]) / 2)
    assert second["warm_from"] == 25 and fitted[0] <= fitted[1] | set(second["validation"])  # nested
    assert second["steps_done"] == math.ceil(1 * len(fitted[1] - fitted[0]) / 2) < math.ceil(2 * len(fitted[1]) / 2)
    started = json.loads((folder / "50-seed0" / "config.json").read_text())["data"]["init_weights"]
    assert "25-seed0" in started["checkpoint"]
    assert run("--name", "warm").returncode != 0  # a scratch 50% row is refused in the warm folder

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    (scratch / "50-seed0.json").write_text(json.dumps({**second, "warm_from": None, "angular_deg": 20.0,
                                                       "steps_done": 31, "train_s": 9.0}))
    table = subprocess.run([sys.executable, str(BENCH.parent / "warm_vs_scratch.py"), "--warm", str(folder),
                            "--scratch", str(scratch), "--shares", "50"], capture_output=True, text=True, timeout=60)
    assert table.returncode == 0, table.stderr
    assert f"| 50% | 0 | {second['angular_deg']:.2f} / 20.00 |" in table.stdout
    assert f"{second['steps_done']} ({first['steps_done'] + second['steps_done']}) / 31" in table.stdout
    assert f"| 50% | 1 | {second['angular_deg'] - 20.0:+.2f} |" in table.stdout
    (scratch / "50-seed0.json").write_text(json.dumps({**second, "library": {"n": 1}}))
    other = subprocess.run([sys.executable, str(BENCH.parent / "warm_vs_scratch.py"), "--warm", str(folder),
                            "--scratch", str(scratch), "--shares", "50"], capture_output=True, text=True, timeout=60)
    assert other.returncode != 0 and "another library" in other.stderr  # never paired across libraries
