"""Training G (and D): patches from full images, AdamW, seeded, checkpointed, resumable.

One step: a batch of materials drawn from a seeded torch.Generator, each cropped to a random
patch of the full image by `umat_al.augment` (with rescale, rotation, flips, photometric
jitter; plain crops when augmentation is off), one forward of G; if adversarial, a D step on the detached prediction,
then a G step on L_G (`umat_al.losses`), with D frozen.  CutMix probability ramps from 0 to
`losses.cutmix_prob` over the first `cutmix_warmup` steps (Schönfeld et al. 2020 anneal it);
the ramp does not depend on `steps`, so a run may be extended by resuming with more steps.

Every random number has a home whose state is saved with each checkpoint: torch's global RNG
(dropout), numpy, python `random`, and private generators for data, augmentation and losses.
Resuming restores them all, so k steps, a kill, and a resume to n give the weights of n steps
straight.  On CPU, deterministic algorithms are switched on for the run.

A run directory holds config.json (what would make two runs differ, the materials included),
heldout.json (the codes trained on and held out), history.json (losses and validation metrics) and checkpoints/ (umat_al.checkpoint).
An existing run directory is only reused by `resume=True` with the same configuration.
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umat_al import checkpoint
from umat_al.augment import Augment, AugmentConfig
from umat_al.data import Pair, PairDataset, pairs_from_paths
from umat_al.errors import RunConflict, UmatError
from umat_al.losses import LossConfig, discriminator_loss, generator_loss

#: Settings that change only how long a run goes or how often it reports; a resume may change them.
PROGRESS_ONLY = ("steps", "val_every", "ckpt_every", "log_every")
HELDOUT = "heldout.json"
#: Layout of the models and batches while training: channels-last convolutions are ~20% faster
#: on CPU (oneDNN) for the tiny preset (bench/bench_train_step.py prints the ratio).
MEMORY_FORMAT = torch.channels_last
BASELINE_LOSSES = LossConfig(adv=0.0, style=0.0, freq=0.0, cons=0.0, cutmix_prob=0.0)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (what config.json records).

    `baseline`: the ablation's starting point, the same `preset` architecture trained with
    the per-map L1 terms only (no discriminator, style or frequency loss) and no augmentation
    beyond random crops.  `adversarial=False` drops only the discriminator.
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
    adversarial: bool = True
    baseline: bool = False
    augment: bool = True
    losses: LossConfig = LossConfig()
    augment_config: AugmentConfig = AugmentConfig(max_angle=10.0)
    generator: dict[str, Any] = field(default_factory=dict)  # overrides of the preset (p_drop=…)

    def __post_init__(self):
        for name in ("steps", "batch", "patch", "val_every", "ckpt_every", "log_every"):
            if getattr(self, name) < 1:
                raise UmatError(f"TrainConfig.{name} = {getattr(self, name)}: must be >= 1")
        if self.baseline:
            object.__setattr__(self, "adversarial", False)
            object.__setattr__(self, "augment", False)
            object.__setattr__(self, "losses", BASELINE_LOSSES)
        elif not self.adversarial and self.losses.adv > 0:
            object.__setattr__(self, "losses", dataclasses.replace(self.losses, adv=0.0))

    def as_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))


@dataclass
class TrainResult:
    step: int
    run_dir: Path
    history: list[dict[str, float]]
    val_history: list[dict[str, float]]
    model: torch.nn.Module
    seconds: float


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

    def fixed(rec: dict) -> dict:
        return {**rec, "train": {k: v for k, v in rec.get("train", {}).items() if k not in PROGRESS_ONLY}}

    if fixed(old) != fixed(record):
        changed = sorted(k for k in set(old.get("train", {})) | set(record["train"])
                         if k not in PROGRESS_ONLY and old.get("train", {}).get(k) != record["train"].get(k))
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
    """Table-2 metrics of `model` on whole images, averaged over the pairs of `dataset`."""
    from umat_al.infer import predict_tiled
    from umat_al.metrics import table2

    rows = []
    for i in range(len(dataset)):
        scan, maps = dataset[i]
        pred = predict_tiled(model, scan, tile=tile, overlap=min(64, tile // 4)).maps
        rows.append(table2(torch.from_numpy(maps), torch.from_numpy(pred)))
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
          val_pairs: Sequence | None = None, resume: bool = False, progress: bool = True,
          split: dict[str, Any] | None = None, init_from: str | Path | None = None) -> TrainResult:
    """Train on `pairs` (Pair or (scan_path, maps_path)); checkpoints and logs go to `out_dir`.

    `val_pairs` are the held-out materials: validated on every `val_every` steps and listed,
    with the training codes and `split` (how they were chosen), in out_dir/heldout.json.

    `init_from` (another run directory, or one of its checkpoints) warm-starts a new run: it
    begins where that checkpoint ends, with its weights, optimiser and RNG states and its step,
    so `config.steps` counts from there (from step 100 with steps=150, it trains 50 steps).
    The source run is only read; its checkpoint is copied into `out_dir` and recorded in
    config.json, so resuming the new run needs the same `init_from`.
    """
    from umat_al.model import build_discriminator, build_generator

    t_start = time.perf_counter()
    out = Path(out_dir)
    pairs, val = _as_pairs(pairs), _as_pairs(val_pairs or [])
    data: dict[str, Any] = {"train": _describe(pairs), "val": _describe(val)}
    init = checkpoint.require(init_from) if init_from is not None else None
    if init is not None:
        data["init_from"] = {"checkpoint": str(init.path.resolve()), "step": init.step}
    ckpt = _prepare_run(out, config, data, resume=resume)
    if ckpt is None and init is not None:
        ckpt = checkpoint.adopt(out, init)
    checkpoint.write_json_atomic(out / HELDOUT, {"held_out": [p.code for p in val],
                                                 "train": [p.code for p in pairs], "split": split})
    dataset = PairDataset(pairs)
    val_set = PairDataset(val) if val else None
    patch = min(config.patch, dataset.min_side())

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
    D = build_discriminator(config.preset).to(memory_format=MEMORY_FORMAT) if config.adversarial else None
    opt_g = torch.optim.AdamW(G.parameters(), lr=config.lr_g, betas=config.betas, weight_decay=config.weight_decay)
    opt_d = torch.optim.AdamW(D.parameters(), lr=config.lr_d, betas=config.betas,
                              weight_decay=config.weight_decay) if D is not None else None
    augment = Augment(dataclasses.replace(config.augment_config, crop=patch)) if config.augment else None
    history: list[dict[str, float]] = []
    val_history: list[dict[str, float]] = []
    window: list[dict[str, float]] = []
    step = 0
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
        step = ckpt.step

    meta = {"preset": config.preset, "generator": G.config, "discriminator": D.config if D is not None else None,
            "train": config.as_dict()}

    def save_all() -> None:
        state = {"opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict() if opt_d is not None else None,
                 "rng": _rng_state(gens), "history": history, "val_history": val_history, "window": window}
        checkpoint.save(out, step=step, generator=G, discriminator=D, state=state, meta=meta)
        checkpoint.write_json_atomic(out / "history.json", {
            "step": step, "steps": config.steps, "patch": patch, "train": flushed(), "val": val_history,
            "seconds": time.perf_counter() - t_start})

    def flushed() -> list[dict[str, float]]:
        """The history plus the mean of the unfinished log window (kept apart so a resume matches)."""
        if not window:
            return history
        return history + [{"step": step, **{k: float(np.mean([r[k] for r in window])) for k in window[0]}}]

    bar = _Progress(enabled=progress, total=config.steps, done=step)
    try:
        G.train()
        while step < config.steps:
            if augment is None:
                x, y = dataset.sample(config.batch, patch, generator=gens["data"])
            else:
                views = [augment(s, m, generator=gens["augment"])
                         for s, m in dataset.draw(config.batch, generator=gens["data"])]
                x, y = torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views])
            losses = dataclasses.replace(config.losses, cutmix_prob=config.losses.cutmix_prob
                                         * min(1.0, step / config.cutmix_warmup))
            row = train_step(G, D, opt_g, opt_d, x.contiguous(memory_format=MEMORY_FORMAT),
                             y.contiguous(memory_format=MEMORY_FORMAT), losses=losses, generator=gens["loss"])
            step += 1
            window.append(row)
            if step % config.log_every == 0:
                history.append({"step": step, **{k: float(np.mean([r[k] for r in window])) for k in window[0]}})
                window = []
            if val_set is not None and (step % config.val_every == 0 or step == config.steps):
                val_history.append({"step": step, **validate(G, val_set)})
                G.train()
            if step % config.ckpt_every == 0 or step == config.steps:
                save_all()
            bar.update(step, row, val_history[-1] if val_history else None)
        if ckpt is not None and ckpt.step >= config.steps and not (out / "history.json").exists():
            save_all()
    finally:
        bar.close()
        torch.use_deterministic_algorithms(deterministic)
        torch.utils.deterministic.fill_uninitialized_memory = fill
    G.eval()
    return TrainResult(step=step, run_dir=out, history=flushed(), val_history=val_history, model=G,
                       seconds=time.perf_counter() - t_start)


class _Progress:
    """A rich progress bar showing the latest losses and validation L_BRDF (or nothing)."""

    def __init__(self, *, enabled: bool, total: int, done: int):
        self.bar = None
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                            TextColumn("{task.fields[info]}"), transient=False)
        self.task = self.bar.add_task("train", total=total, completed=done, info="")
        self.bar.start()

    def update(self, step: int, row: dict[str, float], val: dict[str, float] | None) -> None:
        if self.bar is None:
            return
        info = "  ".join(f"{k} {row[k]:.4f}" for k in ("loss_g", "loss_d") if k in row)
        if val and "l_brdf" in val:
            info += f"  val L_BRDF {val['l_brdf']:.4f}"
        self.bar.update(self.task, completed=step, info=info)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
