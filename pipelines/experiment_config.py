"""What an experiment is run with (`ExperimentConfig`), checked once, and the settings each of its
campaigns has (`wanted`), in the form a re-run compares with a campaign in the catalog (`have`)
or in the records (`pipelines.experiment_checks`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from catalog.errors import BadName
from catalog.names import check_campaign_name
from pipelines.campaigns import DEFAULT_BUDGETS, DEFAULT_PRESET, check_budgets
from pipelines.comparison import Unit
from pipelines.experiment_records import default_root
from pipelines.recipe import AT_CREATION
from umat_al.errors import BadManifest, UmatError
from umat_al.strategies import PAPER_STRATEGIES, check_campaign_strategy

#: The key of Campaign.settings that says which experiment (name, seeds) a campaign belongs to.
EXPERIMENT_KEY = "experiment"
#: What an experiment's campaigns have unless its settings say otherwise: run every budget (the
#: comparison says where the stopping rule would have stopped them).
CAMPAIGN_SETTINGS = {"stopping": False}


class ExperimentMismatch(UmatError):
    """An experiment of that name exists with other settings (or the catalog holds other materials)."""


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2], checked by `check_seeds`."""
    items = [v.strip() for v in text.split(",")]
    if not any(items):
        raise UmatError(f"--seeds {text!r}: give at least one seed, comma-separated (--seeds 0,1,2)")
    try:
        seeds = [int(v) for v in items if v]
    except ValueError:
        raise UmatError(f"--seeds {text!r}: expected comma-separated whole numbers like 0,1,2") from None
    return check_seeds(seeds)


def check_seeds(seeds: list[int]) -> list[int]:
    """The seeds of an experiment: at least one, none negative, none twice."""
    shown = ",".join(str(s) for s in seeds)
    if not seeds:
        raise UmatError("--seeds: the list is empty; give at least one seed (--seeds 0,1,2)")
    negative = [s for s in seeds if s < 0]
    if negative:
        raise UmatError(f"--seeds {shown}: {negative[0]} is negative; seeds are whole numbers >= 0")
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise UmatError(f"--seeds {shown}: seed {twice[0]} is given twice; each seed runs every strategy "
                        f"once, so give each seed once")
    return list(seeds)


def seeds_text(seeds: list[int]) -> str:
    """Seeds as the command line gives them: `--seed 3` or `--seeds 0,1,2`."""
    return f"--seed {seeds[0]}" if len(seeds) == 1 else f"--seeds {','.join(str(s) for s in seeds)}"


@dataclass
class ExperimentConfig:
    """Everything an experiment is run with (what `umat-al experiment` parses)."""

    library: Path
    strategies: list[str] = field(default_factory=lambda: list(PAPER_STRATEGIES))
    budgets: list[float] = field(default_factory=lambda: list(DEFAULT_BUDGETS))
    preset: str = DEFAULT_PRESET
    steps: int | None = None
    warm_start: bool = False       # rounds after a campaign's first start from its previous model
    seed: int = 0
    seeds: list[int] | None = None  # every strategy with each of these seeds (checked); None: [seed]
    name: str | None = None
    db: str | None = None          # default: ./experiment-<name>.db
    settings: dict[str, Any] = field(default_factory=dict)  # Campaign.settings (samples, train.batch, …)
    units: list[tuple[str, int]] | None = None  # the (strategy, seed) campaigns this process drives; None: all
    records: str | None = None     # the records folder; default: ./experiments/<name>
    turns: int | None = None       # stop after this many turns (a round of every campaign each); None: all

    @property
    def experiment(self) -> str:
        """The experiment's name: --name, else the library folder's."""
        return self.name or Path(self.library).resolve().name

    @property
    def records_root(self) -> Path:
        """The records folder: --records, else experiments/NAME under the working folder."""
        return Path(self.records) if self.records else default_root(self.experiment)

    @property
    def seed_list(self) -> list[int]:
        """The experiment's seeds, in increasing order (the order given does not matter)."""
        return sorted(self.seeds) if self.seeds is not None else [self.seed]

    def campaign(self, strategy: str, seed: int | None = None) -> str:
        """The campaign of `strategy` with `seed`: `<name>-<strategy>`, and `-s<seed>` with several seeds."""
        seeds = self.seed_list
        seed = seeds[0] if seed is None else seed
        return f"{self.experiment}-{strategy}" if len(seeds) == 1 else f"{self.experiment}-{strategy}-s{seed}"

    def all_units(self) -> list[Unit]:
        """Every (strategy, seed) campaign, seed by seed: the order rounds are taken in."""
        return [Unit(strategy, seed, self.campaign(strategy, seed))
                for seed in self.seed_list for strategy in self.strategies]

    def driven(self) -> list[Unit]:
        """The campaigns this process drives: all, or a worker's share."""
        if self.units is None:
            return self.all_units()
        mine = {(str(st), int(seed)) for st, seed in self.units}
        return [u for u in self.all_units() if (u.strategy, u.seed) in mine]


def manifest_of(library: Path) -> Path:
    """The library's manifest.csv (BadManifest, with how to make one, where there is none)."""
    manifest = library / "manifest.csv" if library.is_dir() else library
    if not manifest.is_file():
        raise BadManifest(f"{manifest}: no such manifest; --library is a folder with manifest.csv "
                          f"(make one with `umat-al synth --out DIR`)")
    return manifest


def check_config(config: ExperimentConfig) -> None:
    """Refuse settings that cannot work, before anything is written."""
    if not config.strategies:
        raise UmatError("give at least one strategy (--strategies sigma_brdf,random)")
    if len(set(config.strategies)) != len(config.strategies):
        raise UmatError(f"--strategies {','.join(config.strategies)}: a strategy is named twice")
    for name in config.strategies:
        check_campaign_strategy(name)  # UnknownStrategy lists the known ones
    check_budgets(config.budgets)
    check_seeds(list(config.seeds) if config.seeds is not None else [config.seed])
    if config.turns is not None and config.turns < 1:
        raise UmatError(f"--turns {config.turns}: expected 1 or more (every campaign does a round per turn)")
    try:  # the name makes its campaigns' names and folders, and the default ./experiment-NAME.db
        check_campaign_name(config.experiment, "experiment name")
        for unit in config.all_units():
            check_campaign_name(unit.campaign)
    except BadName as e:
        raise BadName(f"{e}" + ("" if config.name else "; the name is the library folder's: pass --name NAME")) \
            from None


# --- a campaign's settings, as a re-run compares them ------------------------------------------------

def wanted(config: ExperimentConfig, steps: int, seed: int) -> dict[str, Any]:
    """The settings a campaign of this experiment with `seed` has (what a re-run compares)."""
    record = {"name": config.experiment, "seeds": config.seed_list}
    return {"budgets": [float(b) for b in config.budgets], "preset": config.preset, "steps": steps, "seed": seed,
            "warm_start": config.warm_start, "settings": {"labels": "campaign", **CAMPAIGN_SETTINGS, **config.settings, EXPERIMENT_KEY: record}}


def have(camp: Any, want: dict[str, Any]) -> dict[str, Any]:
    """An existing campaign's settings (a Campaign, or anything with its attributes), in `wanted`'s form."""
    settings = dict(camp.settings or {})
    if EXPERIMENT_KEY not in settings and len(want["settings"][EXPERIMENT_KEY]["seeds"]) == 1:
        settings[EXPERIMENT_KEY] = want["settings"][EXPERIMENT_KEY]  # made before seeds were recorded
    for key, value in CAMPAIGN_SETTINGS.items():  # made before the stopping rule: never judged by it
        settings.setdefault(key, value)
    for key in AT_CREATION.keys() - want["settings"].keys():  # what its creation recorded unasked: not
        settings.pop(key, None)                              # the experiment's choice (DEFAULTS before)
    return {"budgets": [float(b) for b in camp.budgets], "preset": camp.preset, "steps": camp.steps,
            "seed": camp.seed, "warm_start": bool(getattr(camp, "warm_start", False)), "settings": settings}


def extends(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether `new` is `old` with budgets added after its last: the experiment carried further."""
    a, b = old["budgets"], new["budgets"]
    return len(b) > len(a) and b[:len(a)] == a and {**old, "budgets": b} == new


def differences(old: dict[str, Any], new: dict[str, Any]) -> str:
    """What differs between two `wanted`-form settings: `steps 10 (asked: 99)`, `setting samples 4 (asked: 8)`."""
    out = []
    for key in new:
        if key == "settings":
            a, b = old.get(key) or {}, new[key]
            out += [f"setting {k} {a.get(k)!r} (asked: {b.get(k)!r})" for k in sorted(set(a) | set(b))
                    if a.get(k) != b.get(k)]
        elif old.get(key) != new[key]:
            out.append(f"{key} {old.get(key)} (asked: {new[key]})")
    return ", ".join(out)
