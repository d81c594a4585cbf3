"""Importing scans and measurements into the catalog: one batch, one transaction.

A batch is validated whole before anything is written: every file is read and checked by
`umat_al.io`, every manifest row and family is checked against the catalog.  If anything is
rejected, nothing is written and `ImportRejected` carries the full list (file or row, reason),
so a curator fixes everything in one go.  Codes and family names must follow `catalog.names`
(they become file names).  Otherwise all rows and files go in through one
`Catalog.transaction`, and re-running the same import adds nothing.

Beyond what the readers check: a scan has at least `MIN_SCAN_SIDE` pixels a side, per-map
measurement files keep 16 bits a sample (`mapio.check_sixteen_bit`), a manifest names each column
once, and a scan's code is its file's whole stem (only per-map files lose their `_roughness` tag).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from catalog.db import Catalog, Transaction
from catalog.errors import StoreWriteFailed
from catalog.models import Campaign, Family, Material, Measurement, Selection
from catalog.models import Scan as ScanRow
from catalog.names import name_problem
from catalog.splits import SplitRule, assign_splits, record_rule
from catalog.store import sha256_file
from pipelines.map_columns import measurement_columns, measurement_hashes
from umat_al import io
from umat_al import mapio
from umat_al.errors import BadManifest, UmatError
from umat_al.manifest import check_columns

SCAN_SUFFIXES = {".tif", ".tiff", ".png", ".jpg", ".jpeg", ".exr"}
MAP_SUFFIXES = {".exr", ".png", ".tif", ".tiff"}
PER_MAP_TAGS = ("_normal", "_roughness", "_specular")
#: The fewest pixels a scan may have on a side: a model learns from crops of it, and a strip a few
#: pixels wide holds no texture (a 1000-PPI scan of 16 pixels is 0.4 mm of cloth).
MIN_SCAN_SIDE = 16

Progress = Callable[[int], None]


class ImportRejected(UmatError):
    """Some files or rows of a batch are bad; nothing was imported."""

    exit_code = 4

    def __init__(self, kind: str, rejected: list[tuple[str, str]]):
        self.rejected = rejected
        # io errors already start with the file's name; do not say it twice
        lines = "\n".join(_printable(f"  {why}" if why.startswith(where) else f"  {where}: {why}")
                          for where, why in rejected)
        super().__init__(f"{len(rejected)} of the {kind} rejected; nothing was imported "
                         f"(the catalog and store are unchanged):\n{lines}")


def _printable(line: str) -> str:
    """`line` with control characters escaped (`\\n`, `\\t`, `\\x1b`): one problem, one line,
    whatever a file's name holds."""
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in line)


@dataclass
class ImportSummary:
    kind: str
    added: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    marked_measured: list[str] = field(default_factory=list)
    not_requested: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "added": len(self.added), "already_present": len(self.present),
                "rejected": 0, "codes_added": self.added,
                "selections_marked_measured": self.marked_measured,
                "measured_without_request": self.not_requested}


@dataclass(frozen=True)
class _Item:
    code: str
    path: Path
    where: str  # how the user names it in an error: the file, or "manifest.csv:7 (file)"
    family: str | None = None
    root: Path | None = None  # the manifest's folder or the import directory: every file it leads to is inside


# --- collecting items ------------------------------------------------------------------------

def _inside(path: Path, root: Path) -> bool:
    return path.resolve().is_relative_to(root.resolve())


def _expand(paths: Sequence[Path], suffixes: set[str], rejected: list) -> list[tuple[Path, Path | None]]:
    """Files given, and files found under directories given (symlinks must stay inside), each with
    the directory it was found in (None for a file given by name)."""
    out: list[tuple[Path, Path | None]] = []
    for p in paths:
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and f.suffix.lower() in suffixes:
                    if _inside(f, p):
                        out.append((f, p))
                    else:
                        rejected.append((str(f), f"links outside the import directory {p}"))
        else:
            out.append((p, None))  # missing/bad files are reported by the reader
    return out


def _code_of(path: Path, column: str) -> str:
    """A file's material code: a scan's stem as it is (`tagged_roughness.tif` is `tagged_roughness`),
    a per-map file's stem without its map tag (`M1_roughness.png` is `M1`)."""
    return _stem_code(path) if column == "maps" else path.stem


def _stem_code(path: Path) -> str:
    stem = path.stem
    for tag in PER_MAP_TAGS:
        if stem.endswith(tag):
            return stem[: -len(tag)]
    return stem


def read_manifest(manifest: Path, *, column: str, rejected: list) -> list[_Item]:
    """Rows of a manifest CSV (code, family, scan, maps); paths relative to its folder."""
    try:
        with open(manifest, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            check_columns(manifest, reader.fieldnames)
            rows = list(reader)
            header = set(rows[0].keys()) if rows else set()
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise BadManifest(f"{manifest}: cannot read the manifest ({e})") from None
    need = {"code", column} | ({"family"} if column == "scan" else set())
    if not rows or not need <= header:
        raise BadManifest(f"{manifest}: expected a header with columns {sorted(need)}, found "
                          f"{sorted(header) or 'no rows'}")
    root = manifest.parent
    items: list[_Item] = []
    for line, row in enumerate(rows, start=2):
        where = f"{manifest.name}:{line}"
        code, rel = (row.get("code") or "").strip(), (row.get(column) or "").strip()
        if not code or not rel:
            rejected.append((where, f"empty 'code' or '{column}'"))
            continue
        if "\x00" in rel:  # no file name holds one (the OS refuses it)
            rejected.append((where, f"the '{column}' path holds a NUL byte"))
            continue
        path = root / rel
        if not _inside(path, root):
            rejected.append((where, f"path {rel!r} escapes the manifest's folder {root}"))
            continue
        family = (row.get("family") or "").strip() or None
        items.append(_Item(code, path, f"{where} ({rel})", family, root))
    return items


def _collect(paths: Sequence[Path], manifest: Path | None, column: str, suffixes: set[str],
             rejected: list, codes: Collection[str] | None = None) -> list[_Item]:
    """The manifest's rows (only those whose file is among `paths`, if any, and whose code is among
    `codes`, if given), or the files given; an item whose code breaks the naming rule
    (catalog.names) is rejected."""
    files = _expand([Path(p) for p in paths], suffixes, rejected)
    if manifest is None:
        items = [_Item(_code_of(f, column), f, str(f), root=root) for f, root in files]
    else:
        items = read_manifest(Path(manifest), column=column, rejected=rejected)
        if paths:
            wanted = {f.resolve() for f, _ in files}
            items = [it for it in items if it.path.resolve() in wanted]
        if codes is not None:  # two rows may share a file: the file alone does not say which row
            items = [it for it in items if it.code in codes]
    named = []
    for it in items:
        problem = name_problem(it.code, "code")
        if problem:
            rejected.append((it.where, problem))
        else:
            named.append(it)
    return named


def _check_duplicates(items: list[_Item], rejected: list) -> list[_Item]:
    """One item per code; the same code with two different files is an error."""
    seen: dict[str, _Item] = {}
    for it in items:
        prev = seen.get(it.code)
        if prev is None:
            seen[it.code] = it
        elif prev.path.resolve() != it.path.resolve():
            rejected.append((it.where, f"code {it.code!r} also given for {prev.where}"))
    return list(seen.values())


# --- scans -----------------------------------------------------------------------------------

def import_scans(cat: Catalog, paths: Sequence[Path] = (), *, family: str | None = None,
                 manifest: Path | None = None, device: str | None = None, actor: str = "cli",
                 progress: Progress | None = None, split_rule: SplitRule | None = None) -> ImportSummary:
    """Import scans; with `family` the code is each file's stem, with `manifest` its rows.

    `split_rule` (catalog.splits) is recorded as the catalog's in the same transaction, and the
    new materials are split by it; without one, by the rule recorded before."""
    if (family is None) == (manifest is None):
        raise UmatError("give either --family F (codes are the file names) or --manifest CSV")
    rejected: list[tuple[str, str]] = []
    items = _collect(paths, manifest, "scan", SCAN_SUFFIXES, rejected)
    if manifest is None:
        items = [_Item(it.code, it.path, it.where, family, it.root) for it in items]
    if not items and not rejected:
        raise UmatError("no scan files found in " + ", ".join(map(str, paths or [manifest])))
    items = _check_duplicates(items, rejected)

    with cat.session() as s:
        families = set(s.scalars(select(Family.name)))
        existing = {code: (mid, fam) for code, mid, fam in
                    s.execute(select(Material.code, Material.id, Family.name).join(Family))}
        known = {(r.material_id, r.sha256) for r in s.execute(select(ScanRow.material_id, ScanRow.sha256))}
        scanned = {mid for mid, _ in known}

    checked: list[tuple[_Item, io.Scan, str]] = []
    for it in items:
        if it.family not in families:
            rejected.append((it.where, name_problem(it.family or "", "family", slug=True) or
                             f"unknown family {it.family!r} (known: {', '.join(sorted(families))}; "
                             f"add one with `umat-al family add`)"))
            continue
        mid, fam = existing.get(it.code, (None, None))
        if fam is not None and fam != it.family:
            rejected.append((it.where, f"material {it.code!r} is already in family {fam!r}"))
            continue
        try:
            scan = io.read_scan(it.path)
            _check_scan_size(scan)
        except UmatError as e:
            rejected.append((it.where, str(e)))
            continue
        finally:
            if progress:
                progress(1)
        sha = sha256_file(it.path)
        if mid in scanned and (mid, sha) not in known:
            rejected.append((it.where, f"material {it.code!r} already has a different scan; "
                                       f"a new scan of it needs a new code"))
            continue
        checked.append((it, scan, sha))
    if rejected:
        raise ImportRejected("scans", rejected)
    try:
        return _store_scans(cat, checked, device=device, actor=actor, split_rule=split_rule)
    except IntegrityError:
        # Another import added some of these between our check and our commit (on PostgreSQL its
        # rows were not committed yet when we read; on SQLite the transaction waits for it):
        # nothing was stored; check again, and they are "already present" now.
        return _store_scans(cat, checked, device=device, actor=actor, split_rule=split_rule)


def _check_scan_size(scan: io.Scan) -> None:
    """UmatError unless the scan has at least MIN_SCAN_SIDE pixels on each side."""
    h, w = scan.size
    if min(h, w) < MIN_SCAN_SIDE:
        raise UmatError(f"{scan.path}: {w}x{h} pixels; a scan must be at least {MIN_SCAN_SIDE} pixels on each "
                        f"side (rescan the swatch, or crop less)")


def _store_scans(cat: Catalog, checked: list[tuple[_Item, io.Scan, str]], *, device: str | None,
                 actor: str, split_rule: SplitRule | None = None) -> ImportSummary:
    """Add the checked scans in one transaction, checked again against the catalog as it is now:
    scans another import added meanwhile are "already present", conflicting ones rejected."""
    summary = ImportSummary("scans")
    with _all_or_nothing(cat, actor) as tx:
        _stage(tx, [(it.path, {sha}) for it, _, sha in checked], "scans")
        s = tx.session
        fams = {f.name: f for f in s.scalars(select(Family))}
        family_of = {f.id: f.name for f in fams.values()}
        mats = {m.code: m for m in s.scalars(select(Material))}
        known: dict[int, set[str]] = {}
        for mid, sha in s.execute(select(ScanRow.material_id, ScanRow.sha256)):
            known.setdefault(mid, set()).add(sha)
        new_materials, conflicts = [], []
        for it, scan, sha in checked:
            mat = mats.get(it.code)
            if mat is not None and sha in known.get(mat.id, ()):
                summary.present.append(it.code)
                continue
            if mat is not None and (family_of[mat.family_id] != it.family or known.get(mat.id)):
                why = f"is in family {family_of[mat.family_id]!r}" if family_of[mat.family_id] != it.family \
                    else "has a different scan"
                conflicts.append((it.where, f"material {it.code!r} was imported meanwhile and {why}"))
                continue
            if mat is None:
                mat = Material(code=it.code, family=fams[it.family])
                s.add(mat)
                mats[it.code] = mat
                new_materials.append(mat)
            h, w = scan.size
            s.add(ScanRow(material=mat, sha256=sha, filename=it.path.name, width=w, height=h,
                          channels=scan.channels, bit_depth=scan.bit_depth,
                          color_space=scan.color_space, ppi=scan.ppi, device=device))
            tx.event("import.scan", it.code, sha256=sha, file=str(it.path), device=device)
            summary.added.append(it.code)
        if conflicts:
            raise ImportRejected("scans", conflicts)
        s.flush()
        if split_rule is not None:
            record_rule(s, split_rule)
            tx.event("split.rule", "catalog", share=split_rule.share, minimum=split_rule.minimum)
        if new_materials:
            assign_splits(s, new_materials)
    return summary


# --- measurements ----------------------------------------------------------------------------

def import_measurements(cat: Catalog, paths: Sequence[Path] = (), *, manifest: Path | None = None,
                        codes: Collection[str] | None = None, instrument: str | None = None,
                        measured_at: datetime | None = None, actor: str = "cli",
                        progress: Progress | None = None) -> ImportSummary:
    """Import measured map stacks (EXR, or per-map 16-bit PNG/TIFF), matched to materials by code;
    with `manifest` and `codes`, only the rows of those codes.

    Requested selections of a measured material are marked measured in the same transaction.
    """
    rejected: list[tuple[str, str]] = []
    items = _collect(paths, manifest, "maps", MAP_SUFFIXES, rejected, codes)
    if manifest is None:  # per-map files come in threes: keep one entry per stack
        by_stack: dict[tuple[Path, str], _Item] = {}
        for it in items:
            by_stack.setdefault((it.path.parent.resolve(), it.code + it.path.suffix.lower()), it)
        items = list(by_stack.values())
    if not items and not rejected:
        raise UmatError("no measurement files found in " + ", ".join(map(str, paths or [manifest])))
    items = _check_duplicates(items, rejected)
    try:
        return _store_measurements(cat, items, rejected, instrument=instrument, measured_at=measured_at, actor=actor,
                                   progress=progress)
    except IntegrityError:
        # Another process imported one of these stacks between our check and our commit (two
        # strategies of an experiment measuring the same material): nothing was stored; check
        # again, and it is "already there" now.
        return _store_measurements(cat, items, [], instrument=instrument, measured_at=measured_at, actor=actor,
                                   progress=None)


def _store_measurements(cat: Catalog, items: list, rejected: list[tuple[str, str]], *, instrument: str | None,
                        measured_at: datetime | None, actor: str, progress: Progress | None) -> ImportSummary:
    """Check `items` against the catalog, then add them in one transaction (the import's second half)."""
    with cat.session() as s:
        mats = {m.code: (m.id, m.split) for m in s.scalars(select(Material))}
        sizes = {mid: (w, h) for mid, w, h in s.execute(select(ScanRow.material_id, ScanRow.width, ScanRow.height))}
        known = {(m.material_id, *measurement_hashes(m)): m.material_id for m in s.scalars(select(Measurement))}
        measured = set(known.values())
        campaigns = s.scalar(select(func.count(Campaign.id)))

    checked = []
    for it in items:
        if it.code not in mats:
            rejected.append((it.where, f"no material with code {it.code!r}; import its scan first"))
            continue
        mid = mats[it.code][0]
        try:
            files = mapio.map_files(it.path, within=it.root)  # a sibling's link may lead out too: none is read then
            mapio.check_sixteen_bit(files)  # the README promises 16-bit per-map files
            stack = mapio.read_maps(it.path, within=it.root)
        except UmatError as e:
            rejected.append((it.where, str(e)))
            continue
        finally:
            if progress:
                progress(1)
        h, w = stack.size
        if mid in sizes and sizes[mid] != (w, h):
            sw, sh = sizes[mid]
            rejected.append((it.where, f"maps are {w}x{h} but the scan of {it.code!r} is {sw}x{sh}"))
            continue
        hashes = _map_hashes(files)
        key = (mid, *hashes)
        if mid in measured and key not in known:
            rejected.append((it.where, f"material {it.code!r} already has a different measurement"))
            continue
        checked.append((it, stack, files, hashes, key in known))
    if rejected:
        raise ImportRejected("measurements", rejected)

    summary = ImportSummary("measurements")
    when = measured_at or datetime.now(timezone.utc)
    with _all_or_nothing(cat, actor) as tx:
        _stage(tx, [(f, set(hashes)) for _, _, files, hashes, present in checked if not present for f in files],
               "measurements")
        s = tx.session
        for it, stack, files, hashes, present in checked:
            mid = mats[it.code][0]
            if present:
                summary.present.append(it.code)
            else:
                h, w = stack.size
                s.add(Measurement(material_id=mid, **measurement_columns(hashes), filename=it.path.name, width=w,
                                  height=h, instrument=instrument, measured_at=when))
                tx.event("import.measurement", it.code, sha256=list(hashes), file=str(it.path),
                         instrument=instrument)
                summary.added.append(it.code)
            # a request is fulfilled by the measurement, new or already in the catalog
            requested = s.scalars(select(Selection).where(Selection.material_id == mid,
                                                          Selection.status == "requested")).all()
            for sel in requested:
                sel.status = "measured"
                sel.updated_at = when
                tx.event("selection.measured", it.code, round_id=sel.round_id)
            if requested:
                summary.marked_measured.append(it.code)
            elif campaigns and not present and mats[it.code][1] == "pool":
                summary.not_requested.append(it.code)
    return summary


@contextmanager
def _all_or_nothing(cat: Catalog, actor: str) -> Iterator[Transaction]:
    """`cat.transaction`; a store that cannot be written (disk full) also says that nothing was imported."""
    try:
        with cat.transaction(actor=actor) as tx:
            yield tx
    except StoreWriteFailed as e:
        raise StoreWriteFailed(f"{e}; nothing was imported (the catalog and store are unchanged)") from None


def _stage(tx: Transaction, files: Iterable[tuple[Path, set[str]]], kind: str) -> None:
    """Copy each file that the store lacks into its staging area, checking it still has the bytes
    that were checked.  Before the transaction's first statement, so the database's write lock
    (SQLite: BEGIN IMMEDIATE) is not held while bytes are copied."""
    for path, hashes in files:
        if not all(tx.store.has(sha) for sha in hashes):
            _check_unchanged(path, kind, tx.put_file(path), hashes)


def _check_unchanged(path: Path, kind: str, stored: str, checked: set[str]) -> None:
    """ImportRejected (the transaction then stores nothing) if the bytes stored from `path` are not
    the bytes that were checked: another program wrote to the file during the import."""
    if stored not in checked:
        raise ImportRejected(kind, [(str(path), f"the file changed while it was being imported (sha256 "
                                                f"{stored[:12]}… is not what was checked); import it again "
                                                f"once nothing is writing to it")])


def _map_hashes(files: Iterable[Path]) -> tuple[str, str, str]:
    """(normals, roughness, specular) file hashes: one EXR holds all three."""
    files = list(files)
    if len(files) == 1:
        sha = sha256_file(files[0])
        return sha, sha, sha
    by_tag = {tag: f for f in files for tag in PER_MAP_TAGS if f.stem.endswith(tag)}
    return tuple(sha256_file(by_tag[t]) for t in PER_MAP_TAGS)  # type: ignore[return-value]
