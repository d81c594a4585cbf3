"""Before anything trains: whether this run may carry on the experiment its records describe.

Refused by name, with the records file and what to do (RecordsMismatch, one line each):

- settings: seeds other than the recorded ones, or a campaign whose recorded settings (budgets,
  preset, steps, seed, every `--set`) differ from this run's; budgets added after the last
  recorded one carry the experiment further, and a strategy not recorded yet is a new campaign;
- code: a round recorded by code whose numbers fingerprint (`pipelines.provenance.numbers_code`:
  the modules that train, evaluate, score and pick, and torch's version) differs from this
  checkout's, naming the modules that differ and the commit that made the round;
- library: a library whose files' hash is not the recorded one.  A library that is missing is
  written again first where the records hold its synth settings (and then must hash the same);
  where they do not (not a synthetic library), that is refused too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pipelines.experiment_config import (ExperimentConfig, ExperimentMismatch, differences, extends, have,
                                         manifest_of, seeds_text, wanted)
from pipelines.experiment_records import ROUND, Incomplete, Records
from pipelines.provenance import code_differences, library_hash, make_library, synth_settings


class RecordsMismatch(ExperimentMismatch):
    """An experiment's records are of another library, other settings or other code than this run's."""


def _redo(records: Records) -> str:
    return f"or start another experiment (--name, or --records other than {records.root})"


def check_settings(records: Records, exp: dict[str, Any], config: ExperimentConfig, steps: int) -> None:
    """Refuse seeds or campaign settings that differ from experiment.json's."""
    where = records.experiment_file
    if exp.get("seeds") != config.seed_list:
        recorded = exp.get("seeds") or []
        raise RecordsMismatch(f"{where}: experiment {config.experiment} is recorded with {seeds_text(recorded)} "
                              f"(asked: {seeds_text(config.seed_list)}); run again with {seeds_text(recorded)} to "
                              f"carry it on, {_redo(records)}")
    for unit in config.all_units():
        entry = (exp.get("campaigns") or {}).get(unit.campaign)
        if entry is None:
            continue  # a strategy the experiment did not have yet: a new campaign
        want = wanted(config, steps, unit.seed)
        old = have(SimpleNamespace(**entry), want)
        if entry.get("strategy") != unit.strategy or (old != want and not extends(old, want)):
            said = differences(old, want) or f"strategy {entry.get('strategy')} (asked: {unit.strategy})"
            raise RecordsMismatch(f"{where}: campaign {unit.campaign} is recorded with other settings: {said}; run "
                                  f"with the recorded settings to carry it on, {_redo(records)}")


def check_code(records: Records, config: ExperimentConfig, commit: str, code: dict[str, str]) -> None:
    """Refuse to carry on rounds recorded by code that computes a round's numbers otherwise."""
    for unit in config.all_units():
        for rec in records.rounds(unit.campaign):
            if isinstance(rec, Incomplete):
                continue
            differ = code_differences(rec.data.get("code") or {}, code)
            if differ:
                made = rec.data.get("commit") or "unknown"
                listed = ", ".join(differ[:4]) + (f" and {len(differ) - 4} more" if len(differ) > 4 else "")
                how = (f"check out {made} to carry it on (git worktree add ../umat-al-{made} {made})"
                       if made != "unknown" else "carry it on with the code that made it")
                raise RecordsMismatch(f"{rec.folder / ROUND}: made by code {made} whose {listed} differ from this "
                                      f"checkout's ({commit}), so a round trained now would not be comparable; "
                                      f"{how}, {_redo(records)}")


def _recorded_hashes(records: Records, exp: dict[str, Any] | None, config: ExperimentConfig) -> list[tuple[Path, str]]:
    """(record file, library sha256 it records) of experiment.json and every complete round record."""
    out = [(records.experiment_file, exp["library"]["sha256"])] if exp else []
    for unit in config.all_units():
        out += [(rec.folder / ROUND, (rec.data.get("library") or {}).get("sha256"))
                for rec in records.rounds(unit.campaign) if not isinstance(rec, Incomplete)]
    return out


def check_library(records: Records, exp: dict[str, Any] | None, config: ExperimentConfig, *,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """The library's {"synth", "sha256"}, written again first if missing and recorded; refused where its
    hash is not the one the records hold."""
    library = Path(config.library)
    synth = ((exp or {}).get("library") or {}).get("synth")
    if exp is not None and not (library / "manifest.csv").is_file():
        if not synth:
            raise RecordsMismatch(f"{library}: no library there (no manifest.csv), and {records.experiment_file} "
                                  f"cannot make it again (not a synthetic library); put the library the records "
                                  f"were made with at {library}")
        shown = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in synth.items() if k != "version")
        log(f"library {library}: missing; writing it again from {records.experiment_file} (umat-al synth {shown})")
        make_library(library, synth)
    manifest_of(library)  # BadManifest, saying how to make one, where there is none
    sha = library_hash(library)
    for where, recorded in _recorded_hashes(records, exp, config):
        if recorded != sha:
            what = f"synth {synth}" if synth else "not a synthetic library"
            raise RecordsMismatch(f"{library}: its files hash to {sha[:12]}…, {where} records "
                                  f"{str(recorded)[:12]}… ({what}): the records are of another library; give "
                                  f"--library the one they were made with, {_redo(records)}")
    return {"synth": synth_settings(library), "sha256": sha}
