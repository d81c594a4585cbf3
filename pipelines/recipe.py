"""How a round trains: the settings a campaign may override, the training recipe, the budget.

`DEFAULTS` lists every campaign setting (`Campaign.settings`, `umat-al campaign create --set`);
`ROUND_TRAIN` is the trainer's recipe for rounds (`umat_al.train.TrainConfig` fields, which the
`train` setting overrides); `round_training` turns a round's measured materials into the
materials it fits, its validation carve-out and its TrainConfig.  Measured in docs/learning.md.
"""

from __future__ import annotations

import json
import math
from typing import Any

from catalog.models import Campaign
from umat_al.errors import UmatError
from umat_al.strategies import cold_start_name

#: Settings a campaign may override (Campaign.settings), with their defaults.  A round's training
#: budget: `epochs` passes over the materials it fits on (0: exactly `Campaign.steps` steps), at
#: least `min_steps` and at most `Campaign.steps`; `val_fraction` of the measured pool materials
#: (at least `val_min`, spread over families; 0: none) are carved out to pick the best model and to
#: calibrate σ_BRDF (`val_min` 4: umat_al.calibration.MIN_MATERIALS, so that a 10% round calibrates too).
#: `strategy_params`: the campaign strategy's parameters (umat_al.strategies.get_strategy; e.g.
#: {"penalty": 0.5} for sigma_brdf_diverse).  `tile`/`overlap`: the tiles σ is predicted in;
#: `maps_tile`/`maps_overlap`: the maps' (0: σ's); see AT_CREATION.
#: When to stop measuring (pipelines.stopping, where 2% is justified): the test L_BRDF improved by
#: less than `min_improvement` over the last two rounds, or every unmeasured scan's expected
#: L_BRDF is below `target_lbrdf` (0: either rule off); `stopping` false: never judged.
#: `cold_start`: round 0's pick where too few pool materials are measured, "stratified" (seeded
#: random, stratified by family) or "typiclust" (one typical scan of each of k clusters of the
#: pool's embeddings by an untrained generator; umat_al.cold_start).
#: `warm_epochs`: a warm-started round's budget (`umat-al campaign create --warm-start`), passes over
#: the materials it fits that the previous round's model did not (at least `min_steps`, at most
#: Campaign.steps; 0: the from-scratch budget).
DEFAULTS: dict[str, Any] = {"samples": 16, "score_pixels": 4096, "tile": 256, "overlap": 32, "maps_tile": 0,
                            "maps_overlap": 0, "score_batch": 8, "thumb_side": 128, "map_side": 128, "epochs": 300,
                            "min_steps": 200, "warm_epochs": 150, "val_fraction": 0.1, "val_min": 4,
                            "min_improvement": 0.02, "target_lbrdf": 0.0, "stopping": True,
                            "strategy_params": {}, "cold_start": "stratified",
                            "train": {}}
#: What a campaign records in its settings when it is created, unless given: the tiles its rounds
#: predict in.  Kept with the campaign, a later change here cannot change how a running campaign's
#: rounds are evaluated and scored, nor put its σ_BRDF out of the calibration its rounds fitted;
#: campaigns made before these were recorded have none and read DEFAULTS' (maps in σ's tiles).
#: σ_BRDF (scoring, evaluation, calibration) and the maps in one 256² tile (maps_tile 0: σ's).
#: 64² tiles, the training crop, make the maps more accurate (−0.50°, −0.0052 L_BRDF on the lab
#: mix's nine 20% models) but σ_BRDF track the error worse (Pearson 0.285 → 0.209, lower on 6 of 9;
#: bench/tile_size.py --sigma), and maps predicted in them (maps_tile=64) carry the tiles' blocks
#: in roughness and specular: the demo's artifact rate went 0.46 → 0.93 (docs/learning.md).
AT_CREATION: dict[str, Any] = {"tile": 256, "overlap": 32, "maps_tile": 0, "maps_overlap": 0}
#: How rounds train unless Campaign.settings["train"] says otherwise (umat_al.train.TrainConfig):
#: a model that learns within a round on a CPU.  The per-map L1 terms with the normals' weighted 5
#: (the plain U-Net anchor's one L1 over the five channels gives the normals 3 of 5; 5 measured
#: 0.64° better than 3 over three seeds at 20%) and the rendered L_BRDF at 0.5 (`umat_al.losses.render_loss`, what the maps are judged by, on 10 of
#: its 50 light-view pairs drawn afresh each step: all 50 double a step's cost), AdamW at 2e-3 on a
#: cosine schedule to 0, batches of 16 crops of 64², and the last step's model: choosing the
#: checkpoint on a handful of validation materials cost the normals (docs/learning.md, "Matching
#: the plain U-Net anchor"); the carve-out calibrates σ_BRDF.
#: Augmentation keeps the scanner's lamp where it is (light from +Y): crops and left-right mirrors.
#: The paper's adversarial, style and frequency terms are there to sharpen (train.l1_warmup=0.8
#: adds them over the last fifth; the D and the adversarial term on every d_every-th step: that
#: phase's steps cost 1.55x an L1 step, bench/bench_train_step.py); in a round's budget
#: they did not make the maps better (docs/learning.md), so they are off.
ROUND_TRAIN: dict[str, Any] = {"lr_g": 2e-3, "lr_d": 2e-4, "betas": (0.9, 0.999), "batch": 16, "patch": 64,
                               "schedule": "cosine", "warmup_steps": 20, "l1_warmup": 1.0, "d_every": 5,
                               "losses": {"normals": 5.0, "render": 0.5, "render_pairs": 10, "d_batch": 8},
                               "select_best": False, "select_from": 0.5, "cutmix_warmup": 100,
                               "augment_config": {"scale": (1.0, 1.0), "rot90": False, "vflip": 0.0, "hue": 0.0,
                                                  "saturation": 0.0, "value": 0.0, "noise": 0.0, "blur_prob": 0.0,
                                                  "erase_prob": 0.0}}


def parse_settings(items: list[str], *, given: str = "--set ") -> dict[str, Any]:
    """`--set KEY=VALUE` items (JSON values where they parse) as Campaign.settings; train.KEY nests.
    `given`: how messages say the items were given."""
    out: dict[str, Any] = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq:
            raise UmatError(f"{given}{item!r}: expected KEY=VALUE")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        if key.startswith("train."):
            out.setdefault("train", {})[key.removeprefix("train.")] = value
        elif key in DEFAULTS and key != "train":
            out[key] = value
        else:
            raise UmatError(f"{given}{key}: unknown setting; known: "
                            + ", ".join(k for k in DEFAULTS if k != "train") + ", train.KEY")
    return out


def setting(camp: Campaign, key: str) -> Any:
    """A campaign's setting `key`, or its default."""
    return (camp.settings or {}).get(key, DEFAULTS[key])


def maps_tiles(camp: Campaign) -> tuple[int, int]:
    """(tile, overlap) a campaign's rounds predict the maps in (evaluation, export): `maps_tile`,
    `maps_overlap`, where 0 (campaigns made before they were recorded) means σ's `tile`, `overlap`."""
    return maps_tiles_of(camp.settings or {})


def maps_tiles_of(settings: dict[str, Any]) -> tuple[int, int]:
    """`maps_tiles` of a campaign whose settings are `settings`."""
    merged = {**DEFAULTS, **settings}
    return merged["maps_tile"] or merged["tile"], merged["maps_overlap"] or merged["overlap"]


def round_steps(camp: Campaign, n_fit: int, batch: int, *, n_added: int | None = None) -> int:
    """A round's training steps: `epochs` passes over its `n_fit` materials, within
    [`min_steps`, Campaign.steps]; exactly Campaign.steps where `epochs` is 0.  A round that starts
    from the previous round's model (`n_added`: the materials it fits that that model did not)
    trains `warm_epochs` passes over those, within the same bounds (`warm_epochs` 0: as from scratch)."""
    epochs = setting(camp, "epochs")
    if not epochs:
        return camp.steps
    if n_added is not None and setting(camp, "warm_epochs"):
        epochs, n_fit = setting(camp, "warm_epochs"), n_added
    return max(1, min(camp.steps, max(setting(camp, "min_steps"), math.ceil(epochs * n_fit / batch))))


def training_config(camp: Campaign, *, n_fit: int, seed: int | None = None, n_added: int | None = None):
    """The TrainConfig of a round fitting `n_fit` materials (another `seed` retrains one for the
    noise check; `n_added`: see `round_steps`)."""
    from umat_al.train import TrainConfig

    options = {**ROUND_TRAIN, **setting(camp, "train")}
    if not setting(camp, "val_fraction"):
        options["select_best"] = False
    try:
        steps = round_steps(camp, n_fit, int(options.get("batch", TrainConfig.batch)), n_added=n_added)
        return TrainConfig(**{"preset": camp.preset, "steps": steps, "seed": camp.seed if seed is None else seed,
                              "ckpt_every": min(500, steps), "val_every": max(1, steps // 10), **options})
    except TypeError as e:
        raise UmatError(f"campaign {camp.name}: bad training setting ({e})") from None


def validation_split(camp: Campaign, pairs: list) -> tuple[list, list]:
    """(fit, val) of a round's measured materials: the campaign's validation carve-out."""
    from umat_al.data import validation_split as carve

    fraction = setting(camp, "val_fraction")
    if not fraction:
        return pairs, []
    count = max(int(setting(camp, "val_min")), round(fraction * len(pairs)))
    try:
        return carve(pairs, count, seed=camp.seed)
    except UmatError as e:
        raise UmatError(f"campaign {camp.name}: {e}") from None


#: The settings that count something: (the least value that works, what it is).  σ needs two MC
#: samples to have a spread; umat_al.infer.predict_tiled needs tiles of 8 px or more.
COUNTS: dict[str, tuple[int, str]] = {
    "samples": (2, "MC-Dropout samples per σ (σ is their spread)"),
    "score_pixels": (1, "pixels per scan that σ_BRDF is measured at"),
    "tile": (8, "the side of the tiles σ is predicted in, px"),
    "overlap": (0, "the overlap of σ's tiles, px"),
    "maps_tile": (0, "the side of the tiles the maps are predicted in, px (0: σ's)"),
    "maps_overlap": (0, "the overlap of the maps' tiles, px (0: σ's)"),
    "score_batch": (1, "the scans scored per committed batch"),
    "thumb_side": (1, "the side of the worklist's thumbnails, px"),
    "map_side": (1, "the side of the σ_BRDF maps kept with the scores, px")}


def _check_counts(merged: dict[str, Any]) -> None:
    """UmatError for a COUNTS setting that is not a whole number at least its least value
    (`maps_tile`: 0, or a tile of at least `tile`'s least value)."""
    for key, (low, what) in COUNTS.items():
        value = merged[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < low \
                or (key == "maps_tile" and 0 < value < COUNTS["tile"][0]):
            span = f"0 or >= {COUNTS['tile'][0]}" if key == "maps_tile" else f">= {low}"
            raise UmatError(f"setting {key}={value!r}: {what}, expected a whole number {span}")


def check_settings(settings: dict[str, Any], *, preset: str) -> None:
    """Refuse campaign settings that cannot work, before anything is trained (UmatError); the
    generator's (`train.generator`) are checked by building the `preset`'s generator with them
    on the meta device (shapes only: nothing allocated or initialised)."""
    import torch

    from umat_al.model.presets import build_generator
    from umat_al.train import TrainConfig

    merged = {**DEFAULTS, **settings}
    rules = {"epochs": (merged["epochs"], 0, None, "passes over a round's materials (0: Campaign.steps)"),
             "min_steps": (merged["min_steps"], 1, None, "the fewest steps a round trains"),
             "warm_epochs": (merged["warm_epochs"], 0, None, "passes over the materials a warm-started round "
                             "adds (0: the from-scratch budget)"),
             "val_fraction": (merged["val_fraction"], 0, 0.5, "the share of the measured pool held out"),
             "val_min": (merged["val_min"], 0, None, "the fewest validation materials"),
             "min_improvement": (merged["min_improvement"], 0, 1, "the share the test L_BRDF must improve by "
                                 "over two rounds for the campaign to go on (0: that rule off)"),
             "target_lbrdf": (merged["target_lbrdf"], 0, None, "the expected L_BRDF below which every unmeasured "
                              "scan must be for the campaign to stop (0: no target)")}
    for key, (value, low, high, what) in rules.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) \
                or value < low or (high is not None and value > high):
            span = f"{low}..{high}" if high is not None else f">= {low}"
            raise UmatError(f"setting {key}={value!r}: {what}, expected a number {span}")
    _check_counts(merged)
    if not isinstance(merged["strategy_params"], dict):
        raise UmatError(f"setting strategy_params={merged['strategy_params']!r}: the strategy's parameters, expected "
                        f"a JSON object such as {{\"penalty\": 0.5}}")
    cold_start_name(merged["cold_start"])
    if not isinstance(merged["stopping"], bool):
        raise UmatError(f"setting stopping={merged['stopping']!r}: whether the campaign stops by its rule, "
                        f"expected true or false")
    try:
        config = TrainConfig(**{**ROUND_TRAIN, **merged["train"]})
    except TypeError as e:
        raise UmatError(f"setting train: {e}") from None
    if not isinstance(config.generator, dict):
        raise UmatError(f"setting train.generator={config.generator!r}: the generator's options, expected a JSON "
                        f"object such as {{\"p_drop\": 0.2}}")
    try:
        with torch.device("meta"):
            build_generator(preset, **config.generator)
    except (TypeError, ValueError) as e:
        raise UmatError(f"setting train.generator: {e}") from None


def round_training(camp: Campaign, pairs: list, *, seed: int | None = None, warm_from: set[str] | None = None):
    """(fit, val, TrainConfig) of a round measuring `pairs` (umat_al.data.Pair): what `train` runs,
    and what a bench retrains the same way.  `warm_from`: the codes the model the round starts
    from was fitted on (its budget counts the fitted materials not among them)."""
    fit, val = validation_split(camp, pairs)
    added = None if warm_from is None else sum(p.code not in warm_from for p in fit)
    return fit, val, training_config(camp, n_fit=len(fit), seed=seed, n_added=added)
