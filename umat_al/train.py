"""Training G (and D): patches from full images, AdamW, seeded, checkpointed, resumable.

One step: a batch of materials drawn from a seeded torch.Generator, each cropped to a random
patch of the full image by `umat_al.augment` (with rescale, rotation, flips, photometric
jitter; plain crops when augmentation is off), one forward of G; if adversarial, a D step on the detached prediction,
then a G step on L_G (`umat_al.losses`), with D frozen.  CutMix probability ramps from 0 to
`losses.cutmix_prob` over the first `cutmix_warmup` steps (Schönfeld et al. 2020 anneal it);
the ramp does not depend on `steps`, so a run may be extended by resuming with more steps.
The crop is `patch` for every material (`PairDataset.crop_side`); one smaller than it is filled out
on its own (enlarged by the augmentation, else padded) and named in a `warning:` line
(`TrainResult.warnings`, history.json), never by shrinking every material's crop.

Every random number has a home whose state is saved with each checkpoint: torch's global RNG
(dropout), numpy, python `random`, and private generators for data, augmentation and losses.
Resuming restores them all, so k steps, a kill, and a resume to n give the weights of n steps
straight.  On CPU, deterministic algorithms are switched on for the run.

A run directory holds config.json (what would make two runs differ, the materials included),
heldout.json (the codes trained on and held out), history.json (losses and validation metrics), progress.json
(how far it is: step, latest losses, ETA; reporting only) and checkpoints/ (umat_al.checkpoint).
An existing run directory is only reused by `resume=True` with the same configuration.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umat_al import checkpoint
from umat_al.augment import Augment, AugmentConfig
from umat_al.data import Pair, PairDataset, pairs_from_paths
from umat_al.errors import RunConflict, UmatError
from umat_al.infer import predict_tiled
from umat_al.losses import LossConfig, discriminator_loss, generator_loss, l1_per_map
from umat_al.metrics import table2
from umat_al.model import build_discriminator, build_generator

#: Settings that change only how often a run reports or saves; a resume may change them.  `steps`
#: too, unless it sets the length of a cosine schedule or of the L1 warm-up (`TrainConfig.progress_only`).
PROGRESS_ONLY = ("val_every", "ckpt_every", "log_every")
SCHEDULES = ("constant", "cosine")
#: What model selection may minimise: keys of `validate` (lower is better).
SELECT_ON = ("l1", "l_brdf", "angular_deg", "rough_l1", "spec_l1")
#: Layout of the models and batches while training: channels-last convolutions are ~20% faster
#: on CPU (oneDNN) for the tiny preset (bench/bench_train_step.py prints the ratio).
MEMORY_FORMAT = torch.channels_last
BASELINE_LOSSES = LossConfig(adv=0.0, style=0.0, freq=0.0, cons=0.0, cutmix_prob=0.0)
#: Where a run says how far it is (step, steps, latest loss and validation L_BRDF, ETA): its folder's
#: progress.json, rewritten as it trains.
PROGRESS_FILE = "progress.json"
#: A progress line (and progress.json) at most every this many steps and this many seconds,
#: whichever comes later: a few lines a minute in a cron log, whatever the pace.
REPORT_EVERY_STEPS = 50
REPORT_EVERY_S = 30.0

_log = logging.getLogger("umat_al.train")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (what config.json records).

    `baseline`: the ablation's starting point, the same `preset` architecture trained with
    the per-map L1 terms only (no discriminator, style or frequency loss) and no augmentation
    beyond random crops.  `adversarial=False` drops only the discriminator.

    The schedule: the learning rates rise linearly over `warmup_steps`, then stay (`constant`)
    or fall along a half cosine to 0 at `steps` (`cosine`).  For the first `l1_warmup` share of
    the steps the generator learns the maps with the per-map L1 terms alone (no discriminator,
    style or frequency term, no D step): the paper's other losses sharpen a generator that
    already works, they do not start one.  From then on the discriminator steps (and L_adv
    counts) on every `d_every`-th step only.

    Model selection (`select_best`, needs validation pairs): after every validation whose
    `select_on` (a key of `validate`: `l1`, the per-map L1 the model is fitted on, by default;
    L_BRDF of a handful of materials swings too much to choose by) is the lowest so far, that
    generator is saved as the run's BEST checkpoint, which
    `checkpoint.load_generator` returns; validations before the `select_from` share of the steps
    do not compete (a few validation materials can make a barely trained model look best); with
    `patience` > 0 training stops once that many validations in a row brought no improvement.  Never select on the materials a model is
    then reported on.
    """

    preset: str = "small"
    steps: int = 2000
    batch: int = 8
    patch: int = 128
    lr_g: float = 2e-4
    lr_d: float = 2e-4
    betas: tuple[float, float] = (0.5, 0.999)
    weight_decay: float = 1e-4
    seed: int = 0
    val_every: int = 500
    ckpt_every: int = 500
    log_every: int = 10
    cutmix_warmup: int = 1000
    schedule: str = "constant"
    warmup_steps: int = 0
    l1_warmup: float = 0.0
    d_every: int = 1
    select_best: bool = False
    select_on: str = "l1"
    select_from: float = 0.0
    patience: int = 0
    adversarial: bool = True
    baseline: bool = False
    augment: bool = True
    losses: LossConfig = LossConfig()
    # Neither turned nor flipped upside down: a flatbed's lamp lights the swatch from one side of
    # the sensor line (+Y, a weaker reflector at -Y; umat_al.synth.flatbed), so shading says which
    # way a normal leans only in that frame.  Left-right mirrors keep the lamp where it is; quarter
    # turns, rotations and vertical flips move it and teach shading that no scan shows.
    augment_config: AugmentConfig = AugmentConfig(rot90=False, vflip=0.0)
    generator: dict[str, Any] = field(default_factory=dict)  # overrides of the preset (p_drop=…)

    def __post_init__(self):
        for name, kind in (("losses", LossConfig), ("augment_config", AugmentConfig)):  # from JSON settings
            value = getattr(self, name)
            if isinstance(value, dict):
                fields = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
                try:
                    object.__setattr__(self, name, kind(**fields))
                except TypeError as e:
                    raise UmatError(f"TrainConfig.{name}: {e}") from None
        object.__setattr__(self, "betas", tuple(self.betas))
        for name in ("steps", "batch", "patch", "val_every", "ckpt_every", "log_every", "d_every"):
            if getattr(self, name) < 1:
                raise UmatError(f"TrainConfig.{name} = {getattr(self, name)}: must be >= 1")
        if self.schedule not in SCHEDULES:
            raise UmatError(f"TrainConfig.schedule = {self.schedule!r}: expected one of {', '.join(SCHEDULES)}")
        if self.select_on not in SELECT_ON:
            raise UmatError(f"TrainConfig.select_on = {self.select_on!r}: expected one of {', '.join(SELECT_ON)}")
        if not 0.0 <= self.l1_warmup <= 1.0:
            raise UmatError(f"TrainConfig.l1_warmup = {self.l1_warmup}: a share of the steps, expected 0..1")
        if not 0.0 <= self.select_from < 1.0:
            raise UmatError(f"TrainConfig.select_from = {self.select_from}: expected a share of the steps in [0, 1)")
        if self.warmup_steps < 0 or self.patience < 0:
            raise UmatError(f"TrainConfig: warmup_steps ({self.warmup_steps}) and patience ({self.patience}) "
                            f"must be >= 0")
        if self.baseline:
            object.__setattr__(self, "adversarial", False)
            object.__setattr__(self, "augment", False)
            object.__setattr__(self, "losses", BASELINE_LOSSES)
        elif not self.adversarial and self.losses.adv > 0:
            object.__setattr__(self, "losses", dataclasses.replace(self.losses, adv=0.0))

    def as_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))

    @property
    def progress_only(self) -> tuple[str, ...]:
        """The settings a resume may change: `steps` only where no schedule depends on it."""
        fixed_length = self.schedule == "cosine" or 0.0 < self.l1_warmup < 1.0
        return PROGRESS_ONLY if fixed_length else (*PROGRESS_ONLY, "steps")

    def lr_factor(self, step: int) -> float:
        """The learning rates' multiplier for optimisation step `step` (0-based)."""
        warm = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps else 1.0
        if self.schedule == "cosine":
            return warm * 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / self.steps)))
        return warm

    def sharpening(self, step: int) -> bool:
        """Whether step `step` (0-based) trains with every loss, past the L1 warm-up."""
        return step >= round(self.l1_warmup * self.steps)


@dataclass
class TrainResult:
    step: int
    run_dir: Path
    history: list[dict[str, float]]
    val_history: list[dict[str, float]]
    model: torch.nn.Module
    seconds: float
    steps: int                            # the run's length (config.steps)
    best: dict[str, float] | None = None  # {"step", select_on: value} of the BEST checkpoint
    stopped: bool = False                 # ended early: `patience` validations without improvement
    warnings: list[str] = field(default_factory=list)  # `warning: …` lines (materials smaller than the crop)

    @property
    def finished(self) -> bool:
        """Whether the run is complete: all its steps done, or stopped early."""
        return self.stopped or self.step >= self.steps


def _mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """Each logged loss averaged over the steps that computed it (the D loss is not on every step)."""
    keys = dict.fromkeys(k for r in rows for k in r)
    return {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}


def _as_pairs(items: Sequence) -> list[Pair]:
    items = list(items)
    if all(isinstance(p, Pair) for p in items):
        return items
    return pairs_from_paths(items)


def _describe(pairs: Sequence[Pair]) -> list[dict[str, str]]:
    return [{"code": p.code, "family": p.family, "scan": str(Path(p.scan).resolve()),
             "maps": str(Path(p.maps).resolve())} for p in pairs]


def _prepare_run(out: Path, config: TrainConfig, data: dict, *, resume: bool) -> checkpoint.Checkpoint | None:
    """Create or check the run directory; return the checkpoint to resume from (or None)."""
    cfg_file = out / "config.json"
    record = {"train": config.as_dict(), "data": data}
    if not cfg_file.exists():
        if out.exists() and any(out.iterdir()):
            raise RunConflict(f"{out}: exists and is not a training run (no config.json); choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        checkpoint.write_json_atomic(cfg_file, record)
        return None
    try:
        old = json.loads(cfg_file.read_text())
    except (OSError, ValueError) as e:
        raise RunConflict(f"{cfg_file}: unreadable ({e}); choose another --out") from None

    free = config.progress_only
    defaults = TrainConfig().as_dict()  # a run recorded before a setting existed had its default

    def fixed(rec: dict) -> dict:
        return {**rec, "train": {k: v for k, v in {**defaults, **rec.get("train", {})}.items() if k not in free}}

    was, now = fixed(old), fixed(record)
    if was != now:
        changed = sorted(k for k in set(was["train"]) | set(now["train"]) if was["train"].get(k) != now["train"].get(k))
        what = f"settings {changed}" if changed else "training data"
        raise RunConflict(f"{out}: holds a different run (its {what} differ); choose another --out")
    ckpt = checkpoint.find(out)
    if not resume:
        if ckpt is not None:
            raise RunConflict(f"{out}: already has a checkpoint at step {ckpt.step}; pass --resume to continue "
                              f"it, or choose another --out")
        if (out / "history.json").exists():
            raise RunConflict(f"{out}: holds a run's history; pass --resume or choose another --out")
    checkpoint.write_json_atomic(cfg_file, record)  # a resume may have changed steps/val_every/…
    return ckpt


def _rng_state(gens: dict[str, torch.Generator]) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            **{k: g.get_state() for k, g in gens.items()}}


def _set_rng_state(state: dict[str, Any], gens: dict[str, torch.Generator]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    for k, g in gens.items():
        g.set_state(state[k])


def validate(model: torch.nn.Module, dataset: PairDataset, *, tile: int = 512) -> dict[str, float]:
    """Table-2 metrics of `model` on whole images, and `l1` (the sum of the per-map L1 terms, the
    objective's own measure), averaged over the pairs of `dataset`."""
    rows = []
    for i in range(len(dataset)):
        scan, maps = dataset[i]
        pred = torch.from_numpy(predict_tiled(model, scan, tile=tile, overlap=min(64, tile // 4)).maps)
        truth = torch.from_numpy(maps)
        l1 = sum(float(v) for v in l1_per_map(pred[None], truth[None]).values())
        rows.append({**table2(truth, pred), "l1": l1})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def train_step(G: torch.nn.Module, D: torch.nn.Module | None, opt_g: torch.optim.Optimizer,
               opt_d: torch.optim.Optimizer | None, x: torch.Tensor, y: torch.Tensor, *, losses: LossConfig,
               generator: torch.Generator | None = None) -> dict[str, float]:
    """One optimisation step on scans `x` and measured maps `y`: if `D`, a D step on the detached
    prediction (real, fake and maybe CutMix in one batch), then a G step on L_G with D frozen.
    Returns the logged losses (loss_g, loss_d and L_G's terms)."""
    fake = G(x)
    row: dict[str, float] = {}
    if D is not None:
        d_total, d_terms = discriminator_loss(D, x, y, fake, config=losses, generator=generator)
        opt_d.zero_grad(set_to_none=True)
        d_total.backward()
        opt_d.step()
        row["loss_d"] = float(d_terms["total"])
        D.requires_grad_(False)
    try:
        g_total, g_terms = generator_loss(fake, y, scan=x, discriminator=D, config=losses, generator=generator)
        opt_g.zero_grad(set_to_none=True)
        g_total.backward()
        opt_g.step()
    finally:
        if D is not None:
            D.requires_grad_(True)
    row.update({"loss_g": float(g_terms["total"]), **{k: float(v) for k, v in g_terms.items() if k != "total"}})
    return row


def train(pairs: Sequence, out_dir: str | Path, config: TrainConfig = TrainConfig(), *,
          val_pairs: Sequence | None = None, resume: bool = False,
          progress: bool | Callable[[dict[str, Any]], None] = True,
          split: dict[str, Any] | None = None, init_from: str | Path | None = None,
          init_weights: str | Path | None = None, until: int | None = None) -> TrainResult:
    """Train on `pairs` (Pair or (scan_path, maps_path)); checkpoints and logs go to `out_dir`.

    `val_pairs` are the held-out materials: validated on every `val_every` steps and listed,
    with the training codes and `split` (how they were chosen), in out_dir/heldout.json.
    `until` stops this call at that step (checkpointed; resume to go on) without changing the
    schedule, which always spans `config.steps`.

    `progress`: a rich bar on a terminal, else lines on logger `umat_al.train` (a callable also
    gets each line's record); out_dir/progress.json says how far the run is either way (`_Progress`).

    `init_weights` (a run directory or checkpoint) starts the generator from that model's weights
    (its BEST where it has one): a new run with its own optimiser and schedule from step 0.

    `init_from` (another run directory, or one of its checkpoints) warm-starts a new run: it
    begins where that checkpoint ends, with its weights, optimiser and RNG states and its step,
    so `config.steps` counts from there (from step 100 with steps=150, it trains 50 steps).
    The source run is only read; its checkpoint is copied into `out_dir` and recorded in
    config.json, so resuming the new run needs the same `init_from`.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    pairs, val = _as_pairs(pairs), _as_pairs(val_pairs or [])
    data: dict[str, Any] = {"train": _describe(pairs), "val": _describe(val)}
    if config.select_best and not val:
        raise UmatError("select_best needs validation materials (val_pairs): none were given")
    init = checkpoint.require(init_from) if init_from is not None else None
    if init is not None:
        data["init_from"] = {"checkpoint": str(init.path.resolve()), "step": init.step}
    start = None
    if init_weights is not None:
        start = checkpoint.find_best(init_weights) or checkpoint.require(init_weights)
        data["init_weights"] = {"checkpoint": str(start.path.resolve()), "step": start.step,
                                "generator_sha256": start.meta.get("sha256", {}).get(checkpoint.GENERATOR_FILE)}
    ckpt = _prepare_run(out, config, data, resume=resume)
    if ckpt is None and init is not None:
        ckpt = checkpoint.adopt(out, init)
    checkpoint.write_json_atomic(out / checkpoint.HELDOUT, {"held_out": [p.code for p in val],
                                                 "train": [p.code for p in pairs], "split": split})
    dataset = PairDataset(pairs)
    val_set = PairDataset(val) if val else None
    patch = dataset.crop_side(config.patch)
    notes = _small_materials(dataset, patch, enlarged=config.augment)

    deterministic = torch.are_deterministic_algorithms_enabled()
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True, warn_only=True)
    # Deterministic mode also NaN-fills every new empty tensor (a debugging aid, ~5% of a CPU
    # step); the results are the same without it.
    torch.utils.deterministic.fill_uninitialized_memory = False
    random.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)
    gens = {name: torch.Generator().manual_seed(config.seed * 1000 + k)
            for k, name in enumerate(("data", "augment", "loss"))}

    G = build_generator(config.preset, **config.generator).to(memory_format=MEMORY_FORMAT)
    sharpens = config.adversarial and config.l1_warmup < 1.0  # an L1-only run needs no discriminator
    D = build_discriminator(config.preset).to(memory_format=MEMORY_FORMAT) if sharpens else None
    opt_g = torch.optim.AdamW(G.parameters(), lr=config.lr_g, betas=config.betas, weight_decay=config.weight_decay)
    opt_d = torch.optim.AdamW(D.parameters(), lr=config.lr_d, betas=config.betas,
                              weight_decay=config.weight_decay) if D is not None else None
    augment = Augment(dataclasses.replace(config.augment_config, crop=patch)) if config.augment else None
    history: list[dict[str, float]] = []
    val_history: list[dict[str, float]] = []
    window: list[dict[str, float]] = []
    best: dict[str, float] | None = None
    stale, stopped = 0, False
    step = 0
    if ckpt is None and start is not None:
        checkpoint.load_weights(G, start, checkpoint.GENERATOR_FILE)
    if ckpt is not None:
        checkpoint.load_weights(G, ckpt, checkpoint.GENERATOR_FILE)
        if D is not None:
            checkpoint.load_weights(D, ckpt, checkpoint.DISCRIMINATOR_FILE)
        state = checkpoint.load_state(ckpt)
        opt_g.load_state_dict(state["opt_g"])
        if opt_d is not None:
            opt_d.load_state_dict(state["opt_d"])
        _set_rng_state(state["rng"], gens)
        history, val_history, window = state["history"], state["val_history"], state["window"]
        best, stale, stopped = state.get("best"), state.get("stale", 0), state.get("stopped", False)
        step = ckpt.step

    meta = {"preset": config.preset, "generator": G.config, "discriminator": D.config if D is not None else None,
            "train": config.as_dict()}

    def save_all() -> None:
        state = {"opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict() if opt_d is not None else None,
                 "rng": _rng_state(gens), "history": history, "val_history": val_history, "window": window,
                 "best": best, "stale": stale, "stopped": stopped}
        checkpoint.save(out, step=step, generator=G, discriminator=D, state=state, meta=meta)
        checkpoint.write_json_atomic(out / "history.json", {
            "step": step, "steps": config.steps, "patch": patch, **({"warnings": notes} if notes else {}),
            "train": flushed(), "val": val_history,
            "best": best, "stopped": stopped, "seconds": time.perf_counter() - t_start})

    def validate_and_select() -> None:
        nonlocal best, stale, stopped
        val_history.append({"step": step, **validate(G, val_set)})
        G.train()
        if not config.select_best or step < config.select_from * config.steps:
            return
        score = val_history[-1][config.select_on]
        if best is None or score < best[config.select_on]:
            best, stale = {"step": step, config.select_on: score}, 0
            checkpoint.save(out, step=step, generator=G, discriminator=None, state={}, meta=meta, best=True)
        else:
            stale += 1
            stopped = bool(config.patience) and stale >= config.patience

    def flushed() -> list[dict[str, float]]:
        """The history plus the mean of the unfinished log window (kept apart so a resume matches)."""
        if not window:
            return history
        return history + [{"step": step, **_mean_rows(window)}]

    end = config.steps if until is None else max(0, min(config.steps, until))
    l1_only = dataclasses.replace(config.losses, adv=0.0, style=0.0, freq=0.0)
    bar = _Progress(progress, out, total=config.steps, done=step)
    if bar.lines:
        _log.debug("training steps %d to %d of %d: %d materials, %d validation, batch %d, %dpx crops, preset %s",
                   step, end, config.steps, len(pairs), len(val), config.batch, patch, config.preset)
    try:
        G.train()
        while step < end and not stopped:
            if augment is None:
                x, y = dataset.sample(config.batch, patch, generator=gens["data"])
            else:
                views = [augment(s, m, generator=gens["augment"])
                         for s, m in dataset.draw(config.batch, generator=gens["data"])]
                x, y = torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views])
            factor = config.lr_factor(step)
            for opt, lr in ((opt_g, config.lr_g), (opt_d, config.lr_d)):
                for group in opt.param_groups if opt is not None else ():
                    group["lr"] = lr * factor
            sharp = config.sharpening(step)
            d_now = D if sharp and D is not None and step % config.d_every == 0 else None
            losses = config.losses if sharp else l1_only
            losses = dataclasses.replace(losses, adv=losses.adv if d_now is not None else 0.0,
                                         cutmix_prob=losses.cutmix_prob * min(1.0, step / config.cutmix_warmup))
            row = train_step(G, d_now, opt_g, opt_d, x.contiguous(memory_format=MEMORY_FORMAT),
                             y.contiguous(memory_format=MEMORY_FORMAT), losses=losses, generator=gens["loss"])
            step += 1
            window.append(row)
            if step % config.log_every == 0:
                history.append({"step": step, **_mean_rows(window)})
                window = []
                bar.debug(history[-1])
            if val_set is not None and (step % config.val_every == 0 or step == config.steps):
                validate_and_select()
            if step % config.ckpt_every == 0 or step in (config.steps, end) or stopped:
                save_all()
            bar.update(step, row, val_history)
        if ckpt is not None and ckpt.step >= config.steps and not (out / "history.json").exists():
            save_all()
        bar.finish(step, final=step >= config.steps or stopped)
    finally:
        bar.close()
        torch.use_deterministic_algorithms(deterministic)
        torch.utils.deterministic.fill_uninitialized_memory = fill
    G.eval()
    return TrainResult(step=step, run_dir=out, history=flushed(), val_history=val_history, model=G,
                       seconds=time.perf_counter() - t_start, best=best, stopped=stopped, steps=config.steps,
                       warnings=notes)


def _small_materials(dataset: PairDataset, patch: int, *, enlarged: bool) -> list[str]:
    """A `warning:` line naming the materials smaller than the crop (each filled out on its own;
    the others keep their crops), or none."""
    small = dataset.smaller_than(patch)
    if not small:
        return []
    how = "enlarged to it" if enlarged else "padded to it by repeating"
    return [f"warning: {len(small)} of {len(dataset)} training materials are smaller than the {patch}px "
            f"training crop, each {how} (the others keep their crops): {', '.join(small)}"]


class _Progress:
    """How a run reports while it trains; nothing of it touches what is trained.

    `progress` True: on a terminal (stderr) a rich bar with the latest losses and validation
    L_BRDF; elsewhere (cron, a pipe) a line on logger `umat_al.train` at most every
    REPORT_EVERY_STEPS steps and REPORT_EVERY_S seconds, whichever comes later, and one at the
    run's last step.  A callable: those lines, and the callable called with each line's record.
    False: neither.  Whatever `progress` is, the record goes to the run's progress.json at the same
    cadence and where this call stops (`umat-al round status` reads it)."""

    def __init__(self, progress: bool | Callable[[dict[str, Any]], None], out: Path, *, total: int, done: int):
        self.out, self.total = out, total
        self.first, self.t0 = done, time.perf_counter()
        self.written, self.said, self.at = done, None, self.t0
        self.latest: tuple[int, dict[str, float], list[dict[str, float]]] | None = None
        self.callback = progress if callable(progress) else None
        self.lines = bool(progress) and (self.callback is not None or not sys.stderr.isatty())
        self.bar = None
        if not progress or self.lines:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                            TextColumn("{task.fields[info]}"), console=Console(stderr=True), transient=False)
        self.task = self.bar.add_task("train", total=total, completed=done, info="")
        self.bar.start()

    def update(self, step: int, row: dict[str, float], val_history: list[dict[str, float]]) -> None:
        """After step `step`: its logged losses `row`, and the validations so far."""
        self.latest = (step, row, val_history)
        if self.bar is not None:
            val = val_history[-1] if val_history else None
            info = "  ".join(f"{k} {row[k]:.4f}" for k in ("loss_g", "loss_d") if k in row)
            if val and "l_brdf" in val:
                info += f"  val L_BRDF {val['l_brdf']:.4f}"
            self.bar.update(self.task, completed=step, info=info)
        if step - self.written >= REPORT_EVERY_STEPS and time.perf_counter() - self.at >= REPORT_EVERY_S:
            self._report(line=True)

    def debug(self, logged: dict[str, float]) -> None:
        """A DEBUG line with the mean losses of one log interval (`log_every` steps), where lines are on."""
        if self.lines and _log.isEnabledFor(logging.DEBUG):
            _log.debug("step %d: %s", logged["step"],
                       ", ".join(f"{k} {v:.4f}" for k, v in logged.items() if k != "step"))

    def finish(self, step: int, *, final: bool) -> None:
        """Where this call stops (the run's end when `final`): the record written, and a line at the end."""
        if self.latest is None:
            return
        if final and self.said != step:
            self._report(line=True)
        elif self.written != step:
            self._report(line=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()

    def _report(self, *, line: bool) -> None:
        record = self._record()
        checkpoint.write_json_atomic(self.out / PROGRESS_FILE, record)
        self.written, self.at = record["step"], time.perf_counter()
        if not (line and self.lines):
            return
        _log.info("%s", progress_text(record))
        self.said = record["step"]
        if self.callback is not None:
            self.callback(record)

    def _record(self) -> dict[str, Any]:
        """What progress.json holds: step, steps, the latest loss (L_G) and validation L_BRDF, the
        best validation L_BRDF so far, the seconds left at this call's pace, and when."""
        step, row, val_history = self.latest
        seen = [v["l_brdf"] for v in val_history if "l_brdf" in v]
        pace = (time.perf_counter() - self.t0) / max(1, step - self.first)
        return {"step": step, "steps": self.total, "loss": row.get("loss_g"),
                "val_l_brdf": seen[-1] if seen else None, "best_val_l_brdf": min(seen) if seen else None,
                "eta_s": round(pace * max(0, self.total - step), 1),
                "updated_at": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}


def progress_text(record: dict[str, Any]) -> str:
    """'training: step 120 of 2000, loss 0.4123, validation L_BRDF 0.2561 (best 0.2511), ETA 3 min 20 s'."""
    text = f"training: step {record['step']} of {record['steps']}"
    if record.get("loss") is not None:
        text += f", loss {record['loss']:.4f}"
    if record.get("val_l_brdf") is not None:
        text += f", validation L_BRDF {record['val_l_brdf']:.4f} (best {record['best_val_l_brdf']:.4f})"
    if record["step"] < record["steps"] and record.get("eta_s") is not None:
        text += f", ETA {duration_text(record['eta_s'])}"
    return text


def duration_text(seconds: float) -> str:
    """45 -> '45 s', 200 -> '3 min 20 s', 4000 -> '1 h 07 min'."""
    seconds = max(0, round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
