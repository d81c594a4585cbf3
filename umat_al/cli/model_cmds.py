"""`umat-al train`, `umat-al predict`, `umat-al evaluate`: the model's three commands."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from umat_al.cli import app
from umat_al.cli._common import PRESET_HELP, JsonOption, console, err_console, user_errors, writes_into
from umat_al.metric_names import SKILL_LABELS, TABLE2_KEYS

ModelOption = Annotated[Path, typer.Option("--model", help="Training run directory (umat-al train --out).")]


@app.command()
@user_errors
def train(data_dir: Annotated[Path, typer.Argument(help="Library folder with manifest.csv.")],
          out: Annotated[Path, typer.Option("--out", help="Run directory to create (or continue with --resume).")],
          preset: Annotated[str, typer.Option(help=PRESET_HELP)] = "small",
          steps: Annotated[int, typer.Option(min=1, help="Training steps (batches).")] = 2000,
          batch: Annotated[int, typer.Option(min=1, help="Patches per step.")] = 8,
          patch: Annotated[int, typer.Option(min=8, help="Side of the square training patches, px.")] = 128,
          seed: Annotated[int, typer.Option(help="Seeds weights, data order, augmentation and the split.")] = 0,
          resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last "
                                                                "checkpoint.")] = False,
          baseline: Annotated[bool, typer.Option("--baseline", help="L1 loss only: no discriminator, style, "
                                                                    "frequency loss or augmentation.")] = False,
          holdout: Annotated[float, typer.Option(min=0.0, max=0.9, help="Share of each family held out "
                                                                        "for validation/evaluation.")] = 0.1,
          val_every: Annotated[int, typer.Option(min=1, help="Validate every N steps.")] = 500,
          ckpt_every: Annotated[int, typer.Option(min=1, help="Checkpoint every N steps.")] = 500,
          json_out: JsonOption = False) -> None:
    """Train a generator on a library's pool, holding out ~10% of each family (by code hash).

    Example: umat-al train library --out runs/small --preset small --steps 2000
    """
    from umat_al.data import holdout_split, read_library
    from umat_al.train import TrainConfig
    from umat_al.train import train as run_training

    pairs = read_library(data_dir)
    train_pairs, held = holdout_split(pairs, fraction=holdout, seed=seed)
    config = TrainConfig(preset=preset, steps=steps, batch=batch, patch=patch, seed=seed, baseline=baseline,
                         val_every=val_every, ckpt_every=ckpt_every)
    split = {"library": str(Path(data_dir).resolve()), "fraction": holdout, "seed": seed,
             "rule": "per family, the round(fraction*n) codes with the smallest sha256(f'{seed}:{code}')"}
    with writes_into(out):
        result = run_training(train_pairs, out, config, val_pairs=held, resume=resume, progress=not json_out,
                              split=split)
    summary = {"run": str(out), "step": result.step, "train_materials": len(train_pairs),
               "held_out": len(held), "seconds": round(result.seconds, 2),
               "last": result.history[-1] if result.history else {},
               "val": result.val_history[-1] if result.val_history else {}, "warnings": result.warnings}
    if json_out:
        console.print_json(json.dumps(summary))
        return
    console.print(f"trained {out} to step {result.step} on {len(train_pairs)} materials "
                  f"({len(held)} held out) in {result.seconds:.1f} s")
    for line in result.warnings:  # materials smaller than the crop
        console.print(line, markup=False, highlight=False)
    if summary["val"]:
        console.print("validation: " + ", ".join(f"{k} {v:.4g}" for k, v in summary["val"].items() if k != "step"))


@app.command()
@user_errors
def predict(scans: Annotated[list[Path], typer.Argument(help="Scan files (TIFF, PNG, JPEG, EXR).")],
            model: ModelOption,
            out: Annotated[Path, typer.Option("--out", help="Folder for the results, one sub-folder per scan.")],
            samples: Annotated[Optional[int], typer.Option(
                min=0, help="MC-Dropout samples for σ (0: maps only) [default: the round's, else 20].")] = None,
            tile: Annotated[Optional[int], typer.Option(
                min=16, help="Tile side, px (memory grows with it) [default: the round's, else 512].")] = None,
            overlap: Annotated[Optional[int], typer.Option(
                min=0, help="Tile overlap, px [default: the round's, else 64].")] = None,
            json_out: JsonOption = False) -> None:
    """Predict maps, σ maps, σ_BRDF and three re-renders for each scan; with a round's model (its
    run folder holds the calibration of σ_BRDF), the expected L_BRDF and its 80% interval too,
    σ measured with the round's MC samples and tiles (the calibration says which).

    Example: umat-al predict scans/*.tif --model runs/small --out predictions --samples 20
    """
    from catalog.names import safe_child
    from umat_al import calibration
    from umat_al.checkpoint import CALIBRATION, load_generator
    from umat_al.errors import UmatError
    from umat_al.prediction_files import save_prediction

    stems = [p.stem for p in scans]
    repeated = sorted({s for s in stems if stems.count(s) > 1})
    if repeated:
        raise UmatError(f"scans with the same file name would share an output folder: {repeated}")
    missing = [str(p) for p in scans if not p.is_file()]
    if missing:
        raise UmatError(f"no such scan file: {', '.join(missing)}")
    folders = {path: safe_child(out, path.stem) for path in scans}  # "...png" would write into out/..
    generator = load_generator(model)
    cal, recorded = calibration.load(model / CALIBRATION)
    how, differ = calibration.sigma_measure(recorded, samples=samples, tile=tile, overlap=overlap)
    if cal is not None and how["samples"] > 0 and differ:
        err_console.print("no expected L_BRDF: the round calibrated σ_BRDF measured with "
                          + ", ".join(f"--{k} {v} (not {how[k]})" for k, v in differ.items())
                          + "; leave those options out to get it", highlight=False)
        cal = None
    elif cal is not None and how["samples"] > 0 and recorded is None:
        err_console.print(f"warning: {model / CALIBRATION} does not say how its round measured σ_BRDF (written "
                          f"before rounds recorded it): the expected L_BRDF assumes σ as measured here (--samples "
                          f"{how['samples']} --tile {how['tile']} --overlap {how['overlap']})", highlight=False)
    results = []
    for path in scans:
        with writes_into(out):
            result = save_prediction(generator, path, folders[path], **how, calibration=cal)
        results.append(result)
        if not json_out:
            sigma = f", σ_BRDF {result['sigma_brdf']:.4f}" if result.get("sigma_brdf") is not None else ""
            if "expected_l_brdf" in result:
                sigma += ", " + calibration.describe(cal, result["sigma_brdf"])
            err_console.print(f"{path.name}: {folders[path]}{sigma} ({result['timings']['total_s']:.1f} s)")
    if json_out:
        console.print_json(json.dumps(results))


@app.command()
@user_errors
def evaluate(data_dir: Annotated[Path, typer.Argument(help="Library folder with manifest.csv.")],
             model: ModelOption,
             codes_file: Annotated[Optional[Path], typer.Option(
                 "--codes-file", help="Evaluate these codes (one per line) instead of the run's held-out "
                                      "codes; none may have been trained on.")] = None,
             samples: Annotated[Optional[int], typer.Option(
                 min=2, help="MC-Dropout samples for σ_BRDF [default: the round's, else 20].")] = None,
             tile: Annotated[Optional[int], typer.Option(
                 min=16, help="Tile side, px [default: the round's, else 512].")] = None,
             json_out: JsonOption = False) -> None:
    """Table-2 metrics and artifact rate on held-out materials, beside the trivial predictor's (flat
    normals, the training materials' mean roughness and specular) with the skill 1 − metric/trivial;
    and how well σ_BRDF tracks L_BRDF: Pearson, Spearman, AUSE against a random ranking's, top-k capture.
    With a round's model, σ_BRDF is measured with the round's MC samples and tiles (its seed and
    pixel grid are not the round's, so its values differ from the report's by the sampling noise).

    Example: umat-al evaluate library --model runs/small --json
    """
    from umat_al.calibration import load, sigma_measure
    from umat_al.checkpoint import CALIBRATION, load_generator
    from umat_al.data import read_library
    from umat_al.errors import UmatError
    from umat_al.evaluation import evaluate_pairs, held_out_pairs, trivial_levels

    generator = load_generator(model)
    library = read_library(data_dir)
    pairs = held_out_pairs(library, model, codes_file=codes_file)
    trivial = trivial_levels(library, model)

    def show(done: int, total: int, row: dict) -> None:
        flat = "" if row["trivial_l_brdf"] is None else f" (trivial {row['trivial_l_brdf']:.4f})"
        err_console.print(f"[{done}/{total}] {row['code']}: L_BRDF {row['l_brdf']:.4f}{flat}, "
                          f"σ_BRDF {row['sigma_brdf']:.3f}", highlight=False)

    how, _ = sigma_measure(load(model / CALIBRATION)[1], samples=samples, tile=tile)
    if how["samples"] < 2:
        raise UmatError(f"{model / CALIBRATION}: its round measured σ_BRDF with {how['samples']} MC samples; "
                        f"give --samples 2 or more")
    report = evaluate_pairs(generator, pairs, **how, trivial=trivial,
                            progress=None if json_out else show)
    report["model"] = generator.checkpoint
    if json_out:
        console.print_json(json.dumps(report))
        return
    _print_report(report)


def _num(value, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _print_report(report: dict) -> None:
    from rich.table import Table

    test, levels = report["test"], report["trivial_levels"]
    table = Table(title=f"{report['n']} held-out materials, model step {report['model']['step']}")
    for header in ("metric", "model", "trivial predictor", "skill"):
        table.add_column(header, justify="left" if header == "metric" else "right")
    for key in TABLE2_KEYS:
        table.add_row(key, _num(test[key]), _num(test.get(f"trivial_{key}")),
                      _num(test[f"skill_{key}"], 3) if key in SKILL_LABELS else "")
    table.add_row("artifact rate", _num(test["artifact_rate"], 3), "", "")
    console.print(table)
    if levels["roughness"] is None:
        console.print("trivial predictor: n/a (none of the run's training materials is in this library, so their "
                      "mean roughness and specular are unknown)", highlight=False, soft_wrap=True)
    else:
        console.print(f"trivial predictor: flat normals, roughness {levels['roughness']:.3f} and specular "
                      f"{levels['specular']:.3f} everywhere (the training materials' means); "
                      f"skill = 1 − model/trivial (≤ 0: no better than the trivial predictor)",
                      highlight=False, soft_wrap=True)
    sigma = Table(title="σ_BRDF against L_BRDF")
    sigma.add_column("measure")
    sigma.add_column("value", justify="right")
    sigma.add_row("Pearson(σ_BRDF, L_BRDF)", _num(test["pearson_sigma_lbrdf"], 3))
    sigma.add_row("Spearman(σ_BRDF, L_BRDF)", _num(test["spearman_sigma_lbrdf"], 3))
    sigma.add_row("AUSE (0: σ_BRDF orders the errors perfectly)", _num(test["ause"]))
    sigma.add_row("AUSE of a random ranking", _num(test["ause_random"]))
    k = test["topk_k"]
    sigma.add_row(f"top-{k} capture (share of the {k} worst among the {k} highest σ_BRDF)"
                  if k else "top-k capture", _num(test["topk_capture"], 3))
    console.print(sigma)
    behind = [f"{key} (skill {test[f'skill_{key}']:.3g})" for key in SKILL_LABELS
              if test[f"skill_{key}"] is not None and test[f"skill_{key}"] <= 0]
    if behind:
        err_console.print(f"warning: the model does not beat the trivial predictor on {' and '.join(behind)}",
                          style="yellow", markup=False, highlight=False, soft_wrap=True)
