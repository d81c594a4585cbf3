"""The Python API: what a notebook or another program reads from a catalog, and the two writes it
may make (importing, skipping), without reaching into the catalog's tables or the rounds' modules.

`open` opens a catalog as every `umat-al` command does (`--db` / `--store`: a SQLite file path
or a database URL, else $UMAT_AL_DB, else ./umat-al.db) and returns a `Lab`, a context manager
whose methods each read or write in one short transaction.  What they return:

- the objects the CLI prints with `--json`, unchanged, where a command prints them: `campaigns`
  and `campaign` (`CampaignInfo`, `umat-al campaign list --json`), `status` (a dict,
  `umat-al round status --json`), `worklist` (`WorkItem`, `umat-al next --format json`),
  `materials` (`MaterialRow`, `umat-al materials --json`), `import_scans` /
  `import_measurements` (`ImportSummary`, `umat-al import … --json`); each has `as_dict()`,
  the command's JSON object;
- frozen dataclasses of this module where no command prints the whole record: `rounds`
  (`RoundRecord`) and `material` (`MaterialInfo`); their `as_dict()` is plain JSON data too.

The numbers come from the same functions the commands call, so they are the same numbers.
Errors are the commands' own: a `umat_al.errors.UmatError` or a `catalog.errors.CatalogError`
(both re-exported here), whose message is the command's one line and whose `exit_code` its exit
code.  Writes are recorded in the catalog's event log by the actor "api".

Example, on a synthetic library (no model is trained):

>>> import tempfile
>>> from pathlib import Path
>>> from catalog.db import init_catalog
>>> from pipelines import api
>>> from umat_al.synth import write_library
>>> folder = Path(tempfile.mkdtemp())
>>> manifest = write_library(folder / "library", n=28, size=64, seed=5)   # its manifest.csv
>>> init_catalog(str(folder / "lab.db")).close()          # what `umat-al init` does
>>> with api.open(folder / "lab.db") as lab:
...     added = lab.import_scans(manifest)
...     rows = lab.materials(family="satin")
...     swatch = lab.material("satin-0004")
>>> added.as_dict()["added"], [r.code for r in rows]
(28, ['satin-0004', 'satin-0018'])
>>> swatch.family, swatch.split, swatch.labeled, len(swatch.scans), swatch.rounds
('satin', 'pool', False, 1, ())
>>> with api.open(folder / "lab.db") as lab:
...     lab.campaigns()
[]
>>> with api.open(folder / "lab.db") as lab:
...     lab.material("satin-9999")
Traceback (most recent call last):
catalog.errors.UnknownMaterial: no material with code 'satin-9999' (`umat-al materials` lists them)
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import select

from catalog import queries
from catalog.db import Catalog, open_catalog
from catalog.errors import CatalogError
from catalog.material_edits import get_material
from catalog.models import Campaign, Checkpoint, Measurement, Round, Scan, Score, Selection
from catalog.queries import MaterialRow
from catalog.splits import SplitRule, check_rule, read_rule
from pipelines import rounds as round_jobs
from pipelines.campaigns import CampaignInfo, describe, get_campaign, list_campaigns
from pipelines.importing import ImportSummary, import_measurements, import_scans
from pipelines.map_columns import measurement_hashes, score_sigmas
from pipelines.round_metrics import headline
from pipelines.rounds import WorkItem
from pipelines.workspace import run_folder
from umat_al.errors import UmatError
from umat_al.maps import MAPS

#: What `from pipelines.api import *` gives; `open` is left out, so that it does not hide the built-in
#: `open` (use it as `api.open`).
__all__ = ["ACTOR", "CampaignInfo", "CatalogError", "CheckpointInfo", "ImportSummary", "Lab", "MaterialInfo",
           "MaterialRound", "MaterialRow", "MeasurementInfo", "RoundRecord", "ScanInfo", "UmatError", "WorkItem",
           "headline"]

#: Who the event log says made the API's writes (the CLI's are "cli").
ACTOR = "api"


def _when(value: datetime | None) -> str | None:
    """A timestamp as the API gives it: ISO 8601 in UTC (as `round status --json` gives the lease's)."""
    return value.isoformat() if value is not None else None


# --- what the API returns where no command prints the whole record -----------------------------

@dataclass(frozen=True)
class CheckpointInfo:
    """A round's trained model: its run folder (absolute), the weights' sha256, the step it
    stopped at, and the model preset."""

    path: str
    sha256: str | None
    step: int
    preset: str


@dataclass(frozen=True)
class RoundRecord:
    """One round of a campaign, as recorded.

    `test` is the round's summary on the test split (`l_brdf`, `angular_deg`, the map L1s, …),
    beside the trivial predictor's (`trivial_l_brdf`, …) and the skills (`skill_l_brdf`:
    1 − metric/trivial); empty before the round is evaluated (and for a cold start, which trains
    nothing).  `headline` says its L_BRDF and angular error in words ("" before).  `timings` are the seconds
    its steps took (`train_s`, `score_s`, …).  Timestamps are ISO 8601 strings in UTC."""

    campaign: str
    index: int
    budget: float
    strategy: str
    state: str
    n_train: int | None
    n_validation: int | None
    test: dict[str, Any]
    headline: str
    timings: dict[str, Any]
    checkpoint: CheckpointInfo | None
    started_at: str | None
    finished_at: str | None
    error: str | None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ScanInfo:
    """One flatbed scan of a material: the file as imported (its bytes are in the store under
    `sha256`), its size, bit depth, colour space, PPI and capture device."""

    filename: str
    sha256: str
    width: int
    height: int
    channels: int
    bit_depth: int
    color_space: str
    ppi: float | None
    device: str | None
    imported_at: str | None


@dataclass(frozen=True)
class MeasurementInfo:
    """One measured map stack: its file, size and instrument, and each map's stored file by map
    name (`normals`, `roughness`, `specular`: one sha256 for all three where one EXR holds them)."""

    filename: str
    width: int
    height: int
    instrument: str | None
    maps: dict[str, str]
    measured_at: str | None
    imported_at: str | None


@dataclass(frozen=True)
class MaterialRound:
    """What one round of one campaign made of a material.

    `sigma_brdf` and `sigma` (each map's mean σ, by map name) where the round scored its scan,
    else None; `picked` where the round asked for it, then its `rank`, the strategy's `reason`, and
    `status`: requested, measured or skipped (`status_reason`: why, e.g. the skip's reason)."""

    campaign: str
    round: int
    sigma_brdf: float | None
    sigma: dict[str, float] | None
    picked: bool
    rank: int | None
    reason: str | None
    status: str | None
    status_reason: str | None


@dataclass(frozen=True)
class MaterialInfo:
    """A material: its family and group, split, whether it is measured (`labeled`), whether it
    is retired (and why), its scans and measurements, and per round of every campaign that scored
    or picked it a `MaterialRound` (by campaign, then round)."""

    code: str
    family: str
    group: str
    split: str
    labeled: bool
    retired: bool
    retired_reason: str | None
    scans: tuple[ScanInfo, ...]
    measurements: tuple[MeasurementInfo, ...]
    rounds: tuple[MaterialRound, ...]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


# --- the catalog, opened -------------------------------------------------------------------------

def open(url_or_path: str | os.PathLike[str] | None = None,
         store: str | os.PathLike[str] | None = None) -> Lab:
    """Open an existing catalog as `umat-al --db URL_OR_PATH --store STORE` does.

    `url_or_path`: a SQLite file path or a database URL (`postgresql://USER@HOST/DB`); None means
    $UMAT_AL_DB, else ./umat-al.db.  `store` overrides the store folder the catalog records.
    Raises NotInitialised (no catalog there: `umat-al init` makes one), UnknownRevision or
    CatalogUnavailable, as the commands do.  Close the Lab, or use it in a `with` block."""
    db = os.fspath(url_or_path) if url_or_path is not None else None
    return Lab(open_catalog(db, os.fspath(store) if store is not None else None))


class Lab:
    """An open catalog and what a notebook asks of it; `open` makes one.

    `catalog` is the underlying `catalog.db.Catalog` (its `url`, `store`, `runs`)."""

    def __init__(self, catalog: Catalog) -> None:
        self.catalog = catalog

    def __repr__(self) -> str:
        return f"Lab({self.catalog!r})"

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the catalog's database connections."""
        self.catalog.close()

    # --- campaigns and rounds ------------------------------------------------------------------

    def campaigns(self) -> list[CampaignInfo]:
        """Every campaign by name, with its state: strategy, budgets, current round and budget,
        state (`new` before its first round), labelled/pool counts, the last evaluated round's
        test metrics (`last_metrics`; `headline(info.last_metrics)` says them in words), the
        stopping rule and where it stopped.  Each `as_dict()` is an element of
        `umat-al campaign list --json`."""
        return list_campaigns(self.catalog)

    def campaign(self, name: str | None = None) -> CampaignInfo:
        """One campaign's `CampaignInfo`; without a name the only one.  UnknownCampaign for an
        unknown name (or none named among several), with the command's message."""
        with self.catalog.session() as s:
            return describe(s, get_campaign(s, name))

    def status(self, campaign: str | None = None) -> dict[str, Any]:
        """Where a campaign stands: its rounds in brief, the current one's state, requests open,
        measured and skipped, what it waits for, the lease: the dict of `umat-al round status
        --json` (pipelines.rounds.status, which the command prints)."""
        return round_jobs.status(self.catalog, campaign)

    def rounds(self, campaign: str | None = None) -> list[RoundRecord]:
        """The campaign's rounds, first to last, as recorded (`RoundRecord`): budget, strategy,
        state, the test metrics beside the trivial predictor's, timings and the checkpoint."""
        with self.catalog.session() as s:
            camp = get_campaign(s, campaign)
            rows = s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index))
            return [self._round(camp, r) for r in rows]

    def _round(self, camp: Campaign, rnd: Round) -> RoundRecord:
        metrics = rnd.metrics or {}
        test = dict(metrics.get("test") or {})
        return RoundRecord(campaign=camp.name, index=rnd.index, budget=rnd.budget, strategy=rnd.strategy,
                           state=rnd.state, n_train=metrics.get("n_train"), n_validation=metrics.get("n_validation"),
                           test=test, headline=headline(test), timings=dict(rnd.timings or {}),
                           checkpoint=self._checkpoint(rnd.checkpoint), started_at=_when(rnd.started_at),
                           finished_at=_when(rnd.finished_at), error=rnd.error)

    def _checkpoint(self, ck: Checkpoint | None) -> CheckpointInfo | None:
        if ck is None:
            return None
        folder = run_folder(self.catalog, ck.path)
        return CheckpointInfo(path=str(folder) if folder is not None else ck.path, sha256=ck.sha256,
                              step=ck.step, preset=ck.preset)

    def worklist(self, campaign: str | None = None, *, k: int | None = None) -> list[WorkItem]:
        """What to measure next: the campaign's open requests, by round then rank (the first `k`),
        each with its family, σ_BRDF, the strategy's reason, the thumbnail (scan | σ_BRDF map) and
        the expected L_BRDF with its 80% interval (None where the round has no calibration, or no
        model: a cold start).  The same rows as `umat-al next --format json` (`as_dict()`), built
        by the same function; its errors too (`--k 0`, a `k` above the unmeasured pool)."""
        return round_jobs.worklist(self.catalog, campaign, k=k)[1]

    # --- materials -----------------------------------------------------------------------------

    def materials(self, *, family: str | None = None, labeled: bool | None = None,
                  split: str | None = None) -> list[MaterialRow]:
        """Materials by code, filtered by family, measured state (`labeled`) and split (pool or
        test): the rows of `umat-al materials --json` (`as_dict()`), the retired ones marked.
        UnknownFamily for a family the catalog does not know."""
        if split not in (None, "pool", "test"):
            raise UmatError(f"split must be 'pool' or 'test', not {split!r}")
        with self.catalog.session() as s:
            return queries.materials(s, family=family, labeled=labeled, split=split)

    def material(self, code: str) -> MaterialInfo:
        """Everything the catalog records of one material (`MaterialInfo`): scans, measurements,
        split, family, retired state, and what each round did with it.  UnknownMaterial, with the
        message of the `umat-al material` commands, for an unknown code."""
        with self.catalog.session() as s:
            mat = get_material(s, code)
            return MaterialInfo(code=mat.code, family=mat.family.name, group=mat.family.group, split=mat.split,
                                labeled=bool(mat.measurements), retired=mat.retired_at is not None,
                                retired_reason=mat.retired_reason, scans=tuple(map(_scan, mat.scans)),
                                measurements=tuple(map(_measurement, mat.measurements)),
                                rounds=_material_rounds(s, mat.id))

    # --- the two writes ------------------------------------------------------------------------

    def import_scans(self, manifest: str | os.PathLike[str], *, device: str | None = None,
                     test_share: float | None = None, test_min: int | None = None) -> ImportSummary:
        """Import the scans a manifest CSV lists (`code,family,scan,maps`, paths relative to it),
        all or none, as `umat-al import scans --manifest` does: ImportRejected (every problem
        listed, nothing imported) for any bad row or file; importing them again adds nothing.
        `test_share` / `test_min` record the split rule new materials are split by (the command's
        `--test-share`, `--test-min`).  Returns the `ImportSummary` (`as_dict()`: the command's
        JSON without its `test_split`)."""
        rule = self._split_rule(test_share, test_min)
        return import_scans(self.catalog, manifest=Path(manifest), device=device, actor=ACTOR, split_rule=rule)

    def _split_rule(self, share: float | None, minimum: int | None) -> SplitRule | None:
        """The rule to record with an import: the catalog's with `share` / `minimum` where given,
        checked as the command checks them; None where neither is given."""
        if share is None and minimum is None:
            return None
        check_rule(share, minimum)
        with self.catalog.session() as s:
            return check_rule(share, minimum, read_rule(s))

    def import_measurements(self, manifest: str | os.PathLike[str], *, codes: list[str] | None = None,
                            instrument: str | None = None) -> ImportSummary:
        """Import the measured map stacks a manifest lists (only the rows of `codes`, where given),
        as `umat-al import measurements --manifest` does, all or none; the requested selections of
        the materials measured are marked measured.  Returns the `ImportSummary` (`as_dict()`: the
        command's JSON)."""
        return import_measurements(self.catalog, manifest=Path(manifest), codes=codes, instrument=instrument,
                                   actor=ACTOR)

    def skip(self, code: str, reason: str, *, campaign: str | None = None) -> str:
        """Mark a requested material as not measurable, keeping `reason`; the campaign's next round
        picks a replacement (`umat-al skip CODE --reason REASON`).  Refused, with the command's
        message, for an empty reason, an unknown code, or a material not on the worklist.
        Returns the campaign's name."""
        return round_jobs.skip(self.catalog, code, reason=reason, campaign=campaign, actor=ACTOR)


# --- a material's records ------------------------------------------------------------------------

def _scan(scan: Scan) -> ScanInfo:
    return ScanInfo(filename=scan.filename, sha256=scan.sha256, width=scan.width, height=scan.height,
                    channels=scan.channels, bit_depth=scan.bit_depth, color_space=scan.color_space, ppi=scan.ppi,
                    device=scan.device, imported_at=_when(scan.imported_at))


def _measurement(m: Measurement) -> MeasurementInfo:
    return MeasurementInfo(filename=m.filename, width=m.width, height=m.height, instrument=m.instrument,
                           maps={kind.name: sha for kind, sha in zip(MAPS, measurement_hashes(m), strict=True)},
                           measured_at=_when(m.measured_at), imported_at=_when(m.imported_at))


def _material_rounds(session, material_id: int) -> tuple[MaterialRound, ...]:
    """Per (campaign, round) that scored or picked the material: its σ and what became of the pick."""
    scores = {(name, index): score for name, index, score in session.execute(
        select(Campaign.name, Round.index, Score).join(Round, Score.round_id == Round.id)
        .join(Campaign, Round.campaign_id == Campaign.id).join(Scan, Score.scan_id == Scan.id)
        .where(Scan.material_id == material_id))}
    picks = {(name, index): sel for name, index, sel in session.execute(
        select(Campaign.name, Round.index, Selection).join(Round, Selection.round_id == Round.id)
        .join(Campaign, Round.campaign_id == Campaign.id).where(Selection.material_id == material_id))}
    out = []
    for key in sorted(scores.keys() | picks.keys()):
        score, sel = scores.get(key), picks.get(key)
        out.append(MaterialRound(campaign=key[0], round=key[1],
                                 sigma_brdf=score.sigma_brdf if score is not None else None,
                                 sigma=score_sigmas(score) if score is not None else None, picked=sel is not None,
                                 rank=sel.rank if sel else None, reason=sel.reason if sel else None,
                                 status=sel.status if sel else None, status_reason=sel.status_reason if sel else None))
    return tuple(out)
