"""An experiment's records: the folder in the repository a fresh clone carries the experiment on from.

    experiments/NAME/                      (`--records DIR`; default ./experiments/NAME)
        experiment.json                    the experiment: its campaigns' settings, seeds, the library
                                           (synth settings, hash, test split), the code it began with
        CAMPAIGN/round-K/
            round.json                     the round as trained and evaluated: budget, strategy, the
                                           campaign's settings, the commit and the code fingerprint,
                                           the library's synth settings and hash, the codes it trained
                                           on, its metrics and timings, its model's checkpoint metadata
            model.safetensors              the round's generator weights (where at most WEIGHTS_MAX)
            complete.json                  the completeness marker: the sha256 of the two above
            picks.json                     what the round picked, once it has (codes in rank order)
            done.json                      a round done without picking (final, or stopped), once it is

Every file is written to a temp file and renamed into place (`umat_al.io.atomic`, fsync'ed).
round.json and model.safetensors only count once complete.json, written after them, lists them
with their sha256: a round record killed mid-write (or damaged since) has no valid marker, is
read as *incomplete*, never as finished, and is moved aside to `round-K.incomplete-<UTC time>`
(nothing is deleted) when the round is recorded again.  picks.json and done.json are single
files, whole or absent; one that does not parse is moved aside the same way.  A record is only
ever added to: files are written once (experiment.json alone grows, keeping what it held).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from catalog.names import safe_child
from catalog.store import sha256_file
from pipelines.formatting import dump_json
from umat_al.errors import UmatError
from umat_al.io import atomic, atomic_bytes

FORMAT = 1
EXPERIMENT = "experiment.json"
ROUND = "round.json"
MODEL = "model.safetensors"
MARKER = "complete.json"
PICKS = "picks.json"
DONE = "done.json"
#: The largest round weights recorded (a tiny round's are ~0.5 MB; a small preset's ~21 MB are not).
WEIGHTS_MAX = 4 * 1024 * 1024
#: What git should not see in a records folder: the temp files of writes in progress.
GITIGNORE = ".*.tmp\n"


class BadRecords(UmatError):
    """A records folder that cannot be read (experiment.json unreadable, of an unknown format)."""


def default_root(name: str) -> Path:
    """Where an experiment's records go unless --records says: experiments/NAME under the working folder."""
    return Path("experiments") / name


def _read_json(path: Path) -> Any:
    """A record file's JSON; None where it is absent; ValueError where it does not parse."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ValueError(f"unreadable ({e.strerror or e})") from None
    return json.loads(text)


def _stamp() -> str:
    return f"{datetime.now(timezone.utc):%Y%m%dT%H%M%S%fZ}"


@dataclass(frozen=True)
class RoundRecord:
    """One complete round record: round.json's data, its weights file (if recorded), and what the
    round did after: picks.json's and done.json's data (None until written)."""

    folder: Path
    data: dict[str, Any]
    picks: dict[str, Any] | None
    done: dict[str, Any] | None

    @property
    def index(self) -> int:
        return int(self.data["round"])

    @property
    def weights(self) -> Path | None:
        model = self.data.get("model") or {}
        return self.folder / MODEL if model.get("file") == MODEL else None

    @property
    def picked(self) -> list[str]:
        return [p["code"] for p in (self.picks or {}).get("picks", [])]


@dataclass(frozen=True)
class Incomplete:
    """A round folder that is not a complete record, and why."""

    folder: Path
    why: str


class Records:
    """The records folder of one experiment."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Records({str(self.root)!r})"

    @property
    def experiment_file(self) -> Path:
        return self.root / EXPERIMENT

    def round_folder(self, campaign: str, index: int) -> Path:
        return safe_child(self.root, campaign) / f"round-{index}"

    def exists(self) -> bool:
        """Whether the folder holds any record (experiment.json or a campaign's round)."""
        return self.experiment_file.is_file() or any(self.root.glob("*/round-*"))

    # --- experiment.json ------------------------------------------------------------------------

    def experiment(self) -> dict[str, Any] | None:
        """experiment.json's data (None where there is none); BadRecords where it cannot be read."""
        try:
            data = _read_json(self.experiment_file)
        except ValueError as e:
            raise BadRecords(f"{self.experiment_file}: not a readable record ({e}); restore it from git "
                             f"(git checkout -- {self.experiment_file}) or give another --records") from None
        if data is not None and (not isinstance(data, dict) or data.get("format") != FORMAT):
            raise BadRecords(f"{self.experiment_file}: not an experiment record of format {FORMAT} "
                             f"(format {data.get('format') if isinstance(data, dict) else None!r})")
        return data

    def write_experiment(self, data: dict[str, Any]) -> Path:
        """experiment.json (created, or replaced by one that keeps what it held: the caller's rule)."""
        self.root.mkdir(parents=True, exist_ok=True)
        ignore = self.root / ".gitignore"
        if not ignore.exists():
            atomic_bytes(ignore, GITIGNORE.encode(), fsync=True)
        return atomic_bytes(self.experiment_file, dump_json({"format": FORMAT, **data}), fsync=True)

    # --- round records ----------------------------------------------------------------------------

    def read_round(self, campaign: str, index: int) -> RoundRecord | Incomplete | None:
        """Round `index` of `campaign`: complete, incomplete (and why), or None (never written)."""
        folder = self.round_folder(campaign, index)
        if not folder.exists():
            return None
        try:
            marker = _read_json(folder / MARKER)
        except ValueError as e:
            return Incomplete(folder, f"{MARKER} does not parse ({e})")
        if not isinstance(marker, dict) or not isinstance(marker.get("files"), dict) or ROUND not in marker["files"]:
            return Incomplete(folder, f"no {MARKER}: the record was not finished")
        for name, digest in marker["files"].items():
            path = folder / name
            if not path.is_file():
                return Incomplete(folder, f"{name} is missing")
            if sha256_file(path) != digest:
                return Incomplete(folder, f"{name} differs from its sha256 in {MARKER}")
        data = json.loads((folder / ROUND).read_text(encoding="utf-8"))
        return RoundRecord(folder, data, self._part(folder, PICKS), self._part(folder, DONE))

    @staticmethod
    def _part(folder: Path, name: str) -> dict[str, Any] | None:
        """picks.json or done.json: its data, or None (absent, or not a whole record)."""
        try:
            data = _read_json(folder / name)
        except ValueError:
            return None
        return data if isinstance(data, dict) else None

    def rounds(self, campaign: str) -> list[RoundRecord | Incomplete]:
        """The campaign's round records from round 0 up to the first one never written."""
        out: list[RoundRecord | Incomplete] = []
        while (rec := self.read_round(campaign, len(out))) is not None:
            out.append(rec)
        return out

    def move_aside(self, rec: Incomplete) -> Path:
        """Rename an incomplete round folder to `round-K.incomplete-<UTC time>`; nothing is deleted."""
        dest = rec.folder.with_name(f"{rec.folder.name}.incomplete-{_stamp()}")
        os.replace(rec.folder, dest)
        return dest

    def write_round(self, campaign: str, index: int, data: dict[str, Any], weights: Path | None) -> RoundRecord:
        """A new round record: round.json, the weights (copied), then the marker listing both.

        The folder must not hold a record yet (an incomplete one is moved aside first)."""
        folder = self.round_folder(campaign, index)
        found = self.read_round(campaign, index)
        if isinstance(found, Incomplete):
            self.move_aside(found)
        elif found is not None:
            raise UmatError(f"{folder}: a complete record is there already; it is never rewritten")
        folder.mkdir(parents=True, exist_ok=True)
        files = {ROUND: dump_json({"format": FORMAT, **data})}
        atomic_bytes(folder / ROUND, files[ROUND], fsync=True)
        digests = {ROUND: hashlib.sha256(files[ROUND]).hexdigest()}
        if weights is not None:
            atomic(folder / MODEL, lambda tmp: shutil.copyfile(weights, tmp), fsync=True)
            digests[MODEL] = sha256_file(folder / MODEL)
        atomic_bytes(folder / MARKER, dump_json({"files": digests}), fsync=True)
        return RoundRecord(folder, json.loads(files[ROUND]), None, None)

    def write_part(self, rec: RoundRecord, name: str, data: dict[str, Any]) -> RoundRecord:
        """Add picks.json or done.json to a complete round record (written once)."""
        path = rec.folder / name
        if path.exists() and self._part(rec.folder, name) is not None:
            raise UmatError(f"{path}: is there already; a record is never rewritten")
        if path.exists():  # not a whole record: kept beside, under another name
            os.replace(path, path.with_name(f"{name}.incomplete-{_stamp()}"))
        atomic_bytes(path, dump_json(data), fsync=True)
        return RoundRecord(rec.folder, rec.data, data if name == PICKS else rec.picks,
                           data if name == DONE else rec.done)

    def campaigns(self) -> list[str]:
        """The campaigns that have round records here, by name."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "round-0").exists())
