"""Training: data and split, loss falling, resume == straight run, checkpoints that fail loudly."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from umat_al import checkpoint
from umat_al.data import PairDataset, holdout_split, pairs_from_paths, read_library
from umat_al.errors import BadCheckpoint, BadManifest, RunConflict, UmatError
from umat_al.train import TrainConfig, train

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out
FAST = dict(preset="tiny", batch=2, patch=32, log_every=2, ckpt_every=4, val_every=100)


@pytest.fixture(scope="session")
def library(synth_library) -> Path:
    return synth_library(n=14, size=64, seed=0)


@pytest.fixture(scope="session")
def pairs(library):
    return read_library(library)


def weights(run: Path, name: str = checkpoint.GENERATOR_FILE) -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint.require(run).path / name))


def test_read_library_lists_every_material(library, pairs):
    assert len(pairs) == 14 and len({p.family for p in pairs}) == 14
    assert all(p.scan.is_file() and p.maps.is_file() for p in pairs)


def test_bad_manifest_is_named(tmp_path):
    (tmp_path / "manifest.csv").write_text("code,scan\nx,a.tif\n")
    with pytest.raises(BadManifest, match="manifest.csv.*lacks"):
        read_library(tmp_path)
    with pytest.raises(BadManifest, match="no such file"):
        read_library(tmp_path / "nowhere")


def test_holdout_is_per_family_and_by_code_not_order(pairs):
    train_a, held_a = holdout_split(pairs, fraction=0.5, seed=3)
    _, held_b = holdout_split(list(reversed(pairs)), fraction=0.5, seed=3)
    assert {p.code for p in held_a} == {p.code for p in held_b}
    assert not {p.code for p in held_a} & {p.code for p in train_a}
    # one material per family: a family is never emptied by the split
    assert held_a == [] and len(train_a) == 14
    doubled = pairs + [type(p)(p.code + "-b", p.family, p.scan, p.maps) for p in pairs]
    train_d, held_d = holdout_split(doubled, fraction=0.5, seed=3)
    assert len(held_d) == 14 and len({p.family for p in held_d}) == 14
    other = {p.code for p in holdout_split(doubled, fraction=0.5, seed=4)[1]}
    assert other != {p.code for p in held_d}


def test_patches_are_crops_of_the_pair(pairs):
    data = PairDataset(pairs[:2])
    x, y = data.sample(3, 16, generator=torch.Generator().manual_seed(0))
    assert x.shape == (3, 3, 16, 16) and y.shape == (3, 5, 16, 16)
    assert torch.allclose(y[:, :3].norm(dim=1), torch.ones(()), atol=1e-4)
    again = data.sample(3, 16, generator=torch.Generator().manual_seed(0))
    assert torch.equal(x, again[0]) and torch.equal(y, again[1])


def test_explicit_path_pairs_train(tmp_path, pairs):
    result = train([(p.scan, p.maps) for p in pairs[:3]], tmp_path / "run",
                   TrainConfig(steps=2, adversarial=False, **FAST), progress=False)
    assert result.step == 2 and checkpoint.require(tmp_path / "run").step == 2


def test_loss_falls(tmp_path, pairs):
    cfg = TrainConfig(steps=20, lr_g=2e-3, **{**FAST, "batch": 4, "log_every": 5, "ckpt_every": 20})
    result = train(pairs, tmp_path / "run", cfg, progress=False)
    l1 = [h["l1_normals"] + h["l1_roughness"] + h["l1_specular"] for h in result.history]
    assert len(l1) == 4 and l1[-1] < 0.9 * l1[0]
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert history["step"] == 20 and [h["step"] for h in history["train"]] == [5, 10, 15, 20]
    assert {"loss_g", "loss_d", "adv", "style", "freq"} <= set(history["train"][0])


def test_resume_reproduces_the_straight_run(tmp_path, pairs):
    straight = train(pairs, tmp_path / "a", TrainConfig(steps=8, **FAST), progress=False)
    train(pairs, tmp_path / "b", TrainConfig(steps=4, **FAST), progress=False)
    resumed = train(pairs, tmp_path / "b", TrainConfig(steps=8, **FAST), resume=True, progress=False)
    assert resumed.step == 8
    for name in (checkpoint.GENERATOR_FILE, checkpoint.DISCRIMINATOR_FILE):
        a, b = weights(tmp_path / "a", name), weights(tmp_path / "b", name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert straight.history == resumed.history


def test_init_from_continues_another_run_on_new_data(tmp_path, pairs):
    first = train(pairs[:10], tmp_path / "first", TrainConfig(steps=4, **FAST), progress=False)
    before = weights(tmp_path / "first")
    warm = train(pairs, tmp_path / "warm", TrainConfig(steps=8, **FAST), progress=False,
                 init_from=tmp_path / "first")
    cold = train(pairs, tmp_path / "cold", TrainConfig(steps=8, **FAST), progress=False)
    assert warm.step == 8 and warm.history[:2] == first.history  # its log starts with the first run's
    assert warm.history != cold.history
    assert all(torch.equal(before[k], weights(tmp_path / "first")[k]) for k in before)  # only read
    again = train(pairs, tmp_path / "warm", TrainConfig(steps=10, **FAST), resume=True, progress=False,
                  init_from=tmp_path / "first")
    assert again.step == 10
    with pytest.raises(RunConflict, match="training data"):  # resuming it needs the same starting point
        train(pairs, tmp_path / "warm", TrainConfig(steps=12, **FAST), resume=True, progress=False)


def test_seed_changes_the_weights(tmp_path, pairs):
    cfg = dict(steps=2, adversarial=False, **FAST)
    train(pairs, tmp_path / "s0", TrainConfig(seed=0, **cfg), progress=False)
    train(pairs, tmp_path / "s1", TrainConfig(seed=1, **cfg), progress=False)
    a, b = weights(tmp_path / "s0"), weights(tmp_path / "s1")
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_baseline_trains_without_discriminator(tmp_path, pairs):
    result = train(pairs, tmp_path / "base", TrainConfig(steps=2, baseline=True, **FAST), progress=False)
    ckpt = checkpoint.require(tmp_path / "base")
    assert not (ckpt.path / checkpoint.DISCRIMINATOR_FILE).exists()
    assert set(result.history[-1]) == {"step", "loss_g", "l1_normals", "l1_roughness", "l1_specular"}


def test_validation_metrics_and_heldout_record(tmp_path, pairs):
    cfg = TrainConfig(steps=2, adversarial=False, **{**FAST, "val_every": 2})
    result = train(pairs[:10], tmp_path / "run", cfg, val_pairs=pairs[10:], progress=False)
    assert [v["step"] for v in result.val_history] == [2]
    assert {"l_brdf", "angular_deg", "rough_rho"} <= set(result.val_history[0])
    record = json.loads((tmp_path / "run" / "heldout.json").read_text())
    assert record["held_out"] == [p.code for p in pairs[10:]] and len(record["train"]) == 10


def test_a_different_run_is_never_overwritten(tmp_path, pairs):
    run = tmp_path / "run"
    cfg = TrainConfig(steps=2, adversarial=False, **FAST)
    train(pairs, run, cfg, progress=False)
    before = weights(run)
    with pytest.raises(RunConflict, match="lr_g"):
        train(pairs, run, TrainConfig(steps=2, adversarial=False, **{**FAST}, lr_g=1e-3), progress=False)
    with pytest.raises(RunConflict, match="training data"):
        train(pairs[:5], run, cfg, resume=True, progress=False)
    with pytest.raises(RunConflict, match="--resume"):
        train(pairs, run, cfg, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(RunConflict, match="not a training run"):
        train(pairs, tmp_path / "other", cfg, progress=False)
    assert all(torch.equal(before[k], weights(run)[k]) for k in before)


def test_damaged_checkpoints_raise_bad_checkpoint(tmp_path, pairs):
    run = tmp_path / "run"
    train(pairs, run, TrainConfig(steps=2, adversarial=False, **FAST), progress=False)
    assert checkpoint.load_generator(run).checkpoint["step"] == 2
    ckpt = checkpoint.require(run)
    with pytest.raises(BadCheckpoint, match="no such run"):
        checkpoint.load_generator(tmp_path / "nowhere")
    gen = ckpt.path / checkpoint.GENERATOR_FILE
    data = gen.read_bytes()
    gen.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadCheckpoint, match=f"{gen}.*corrupt"):
        checkpoint.load_generator(run)
    gen.write_bytes(data)
    meta = json.loads((ckpt.path / checkpoint.META_FILE).read_text())
    meta["generator"]["head_hidden"] = 7
    (ckpt.path / checkpoint.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(BadCheckpoint, match="does not match"):
        checkpoint.load_generator(run)
    (ckpt.path / checkpoint.META_FILE).write_text("{not json")
    with pytest.raises(BadCheckpoint, match="meta.json"):
        checkpoint.load_generator(run)
    (run / checkpoint.CHECKPOINTS / checkpoint.LATEST).write_text("step-9999999\n")
    with pytest.raises(BadCheckpoint, match="step-9999999"):
        checkpoint.load_generator(run)


def test_a_failed_save_leaves_the_previous_checkpoint(tmp_path, pairs, monkeypatch):
    run = tmp_path / "run"
    train(pairs, run, TrainConfig(steps=4, adversarial=False, **FAST), progress=False)

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.train_state, "write", broken)
    with pytest.raises(OSError, match="disk full"):
        train(pairs, run, TrainConfig(steps=8, adversarial=False, **FAST), resume=True, progress=False)
    root = run / checkpoint.CHECKPOINTS
    assert checkpoint.require(run).step == 4
    assert sorted(p.name for p in root.iterdir()) == [checkpoint.LATEST, "step-0000004"]
    assert checkpoint.load_generator(run).checkpoint["step"] == 4


KILLED_RUN = """
import sys, torch
from umat_al.data import read_library
from umat_al.train import TrainConfig, train
torch.set_num_threads(1)
train(read_library(sys.argv[1]), sys.argv[2],
      TrainConfig(preset="tiny", steps=10_000, batch=2, patch=32, ckpt_every=1, log_every=1, adversarial=False),
      progress=False)
"""


def test_sigkill_mid_run_then_resume(tmp_path, library):
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(KILLED_RUN), str(library), str(run)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    latest = run / checkpoint.CHECKPOINTS / checkpoint.LATEST
    deadline = time.monotonic() + 120
    try:
        while not (latest.exists() and checkpoint.require(run).step >= 2):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint written in time"
            time.sleep(0.05)
        time.sleep(0.3)  # somewhere inside a later step or checkpoint write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    ckpt = checkpoint.require(run)
    assert checkpoint.load_generator(run).checkpoint["step"] == ckpt.step >= 2
    result = train(read_library(library), run, TrainConfig(preset="tiny", steps=ckpt.step + 2, batch=2, patch=32,
                                                           ckpt_every=1, log_every=1, adversarial=False),
                   resume=True, progress=False)
    assert result.step == ckpt.step + 2
    assert [h["step"] for h in result.history] == list(range(1, ckpt.step + 3))
    assert not list((run / checkpoint.CHECKPOINTS).glob(".*tmp"))


def test_pairs_from_paths_needs_unique_stems(tmp_path):
    with pytest.raises(Exception, match="unique"):
        pairs_from_paths([(tmp_path / "a" / "x.tif", "m1.exr"), (tmp_path / "b" / "x.tif", "m2.exr")])


# --- the round recipe: schedule, L1 warm-up, model selection, stopping, weights-only warm start ---

def test_cosine_schedule_warms_up_then_decays_to_zero():
    c = TrainConfig(steps=100, schedule="cosine", warmup_steps=10, **FAST)
    factors = [c.lr_factor(s) for s in range(100)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.09)))
    assert all(a >= b for a, b in zip(factors[10:], factors[11:])) and factors[-1] < 1e-3
    assert TrainConfig(steps=100, **FAST).lr_factor(50) == 1.0  # constant: the old behaviour


def test_the_l1_warm_up_steps_no_discriminator(tmp_path, pairs):
    config = TrainConfig(steps=8, l1_warmup=0.5, d_every=2, log_every=1,
                         **{k: v for k, v in FAST.items() if k != "log_every"})
    rows = train(pairs[:4], tmp_path / "run", config, progress=False).history
    assert [("loss_d" in r, "style" in r) for r in rows] == \
        [(False, False)] * 4 + [(True, True), (False, True), (True, True), (False, True)]
    config = dataclasses.replace(config, log_every=3)  # a log window over steps with and without D
    rows = train(pairs[:4], tmp_path / "windows", config, progress=False).history
    assert [r["step"] for r in rows] == [3, 6, 8] and "loss_d" in rows[1] and "loss_d" not in rows[0]


def test_best_checkpoint_is_kept_and_loaded(tmp_path, pairs):
    fit, val = pairs[:10], pairs[10:12]
    config = TrainConfig(steps=8, select_best=True, baseline=True, **{**FAST, "val_every": 2})
    result = train(fit, tmp_path / "run", config, val_pairs=val, progress=False)
    scores = {v["step"]: v["l1"] for v in result.val_history}
    best_step = min(scores, key=scores.get)
    assert result.best == {"step": best_step, "l1": scores[best_step]}
    model = checkpoint.load_generator(tmp_path / "run")
    assert model.checkpoint["step"] == best_step and model.checkpoint["checkpoint"] == f"best-{best_step:07d}"
    assert len(list((tmp_path / "run" / "checkpoints").glob("best-*"))) == 1
    assert checkpoint.require(tmp_path / "run").step == 8  # LATEST still resumes the run


def test_select_best_needs_validation_materials(tmp_path, pairs):
    with pytest.raises(UmatError, match="select_best needs validation"):
        train(pairs[:4], tmp_path / "run", TrainConfig(steps=2, select_best=True, **FAST), progress=False)


def test_patience_stops_early_and_a_resume_stays_stopped(tmp_path, pairs, monkeypatch):
    from umat_al import train as trainer

    scores = iter([0.5, 0.4, 0.6, 0.7, 0.8, 0.9])  # better once, then worse twice: stop at step 6
    monkeypatch.setattr(trainer, "validate", lambda model, data: {"l_brdf": next(scores)})
    config = TrainConfig(steps=12, select_best=True, select_on="l_brdf", patience=2, baseline=True,
                         **{**FAST, "val_every": 2})
    result = train(pairs[:4], tmp_path / "run", config, val_pairs=pairs[4:5], progress=False)
    assert (result.step, result.stopped, result.finished, result.best) == (8, True, True, {"step": 4, "l_brdf": 0.4})
    again = train(pairs[:4], tmp_path / "run", config, val_pairs=pairs[4:5], resume=True, progress=False)
    assert (again.step, again.stopped) == (8, True)


def test_select_from_ignores_the_early_validations(tmp_path, pairs, monkeypatch):
    from umat_al import train as trainer

    scores = iter([0.1, 0.3, 0.4, 0.6, 0.45, 0.7])  # validations at steps 2, 4, ..., 12
    monkeypatch.setattr(trainer, "validate", lambda model, data: {"l_brdf": next(scores)})
    config = TrainConfig(steps=12, select_best=True, select_on="l_brdf", select_from=0.5, baseline=True,
                         **{**FAST, "val_every": 2})
    result = train(pairs[:4], tmp_path / "run", config, val_pairs=pairs[4:5], progress=False)
    assert result.best == {"step": 6, "l_brdf": 0.4}  # not step 2's 0.1 (before half of the steps) nor 4's
    with pytest.raises(UmatError, match="select_from"):
        TrainConfig(select_from=1.0)


def test_until_pauses_a_run_that_resumes_to_the_straight_weights(tmp_path, pairs):
    config = TrainConfig(steps=8, schedule="cosine", warmup_steps=2, l1_warmup=0.5, **FAST)
    train(pairs[:4], tmp_path / "straight", config, progress=False)
    part = train(pairs[:4], tmp_path / "split", config, until=3, progress=False)
    assert (part.step, part.finished) == (3, False)
    done = train(pairs[:4], tmp_path / "split", config, resume=True, progress=False)
    assert done.finished
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "split")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_cosine_run_cannot_be_resumed_to_another_length(tmp_path, pairs):
    config = TrainConfig(steps=4, schedule="cosine", **FAST)
    train(pairs[:4], tmp_path / "run", config, progress=False)
    with pytest.raises(RunConflict, match="steps"):
        train(pairs[:4], tmp_path / "run", TrainConfig(steps=6, schedule="cosine", **FAST), resume=True,
              progress=False)


def test_init_weights_starts_a_new_schedule_from_another_models_weights(tmp_path, pairs):
    first = train(pairs[:4], tmp_path / "first", TrainConfig(steps=4, **FAST), progress=False)
    warm = train(pairs[4:8], tmp_path / "warm", TrainConfig(steps=4, **FAST), progress=False,
                 init_weights=tmp_path / "first")
    train(pairs[4:8], tmp_path / "cold", TrainConfig(steps=4, **FAST), progress=False)
    assert warm.step == 4 and warm.history[0] != first.history[0]
    assert not torch.equal(weights(tmp_path / "warm")["encoder.stem.weight"],
                           weights(tmp_path / "cold")["encoder.stem.weight"])
    recorded = json.loads((tmp_path / "warm" / "config.json").read_text())["data"]["init_weights"]
    assert recorded["step"] == 4 and recorded["generator_sha256"] == \
        checkpoint.require(tmp_path / "first").meta["sha256"][checkpoint.GENERATOR_FILE]


def test_settings_from_json_become_configs():
    c = TrainConfig(losses={"adv": 0.1}, augment_config={"crop": 32, "scale": [1.0, 1.5]}, betas=[0.9, 0.99])
    assert c.losses.adv == 0.1 and c.augment_config.scale == (1.0, 1.5) and c.betas == (0.9, 0.99)
    with pytest.raises(UmatError, match="augment_config"):
        TrainConfig(augment_config={"nonsense": 1})
    with pytest.raises(UmatError, match="schedule"):
        TrainConfig(schedule="linear")
    with pytest.raises(UmatError, match="l1_warmup"):
        TrainConfig(l1_warmup=1.5)


def test_validation_split_spreads_over_families_and_keeps_one_each(pairs):
    from umat_al.data import Pair, validation_split

    lib = [Pair(f"{f}-{i}", f, Path("s"), Path("m")) for f, n in (("a", 5), ("b", 3), ("c", 1)) for i in range(n)]
    fit, val = validation_split(lib, 3, seed=0)
    assert sorted(p.family for p in val) == ["a", "a", "b"] and len(fit) == 6
    assert {p.family for p in fit} == {"a", "b", "c"}
    assert {p.code for p in validation_split(list(reversed(lib)), 3, seed=0)[1]} == {p.code for p in val}
    fit, val = validation_split(lib, 7, seed=0)  # 6 spare members, then the last of the largest family
    assert len(val) == 7 and sorted(p.family for p in fit) == ["b", "c"]
    with pytest.raises(UmatError, match="carve-out of 9 materials does not fit 9"):
        validation_split(lib, 9, seed=0)
