"""The files a round left on disk that its report shows, found again whenever the report is
(re)written: each pick's thumbnail and Mitsuba preview, and the trainer's validation curve.

A report written by `umat-al report` long after its round ran looks where the round wrote them:
`pipelines.workspace.thumb_path` / `preview_path` of the catalog's runs folder now, and, where the
runs folder resolves elsewhere today (UMAT_AL_RUNS set for the cron job, not in the shell; a
catalog moved), the round folder its Checkpoint row recorded, where that row is absolute (rows
from before checkpoints were recorded relative to the runs folder: `<round>/model`).  Read-only.
"""

from __future__ import annotations

import json
from pathlib import Path

from catalog.db import Catalog
from catalog.names import safe_child
from pipelines.formatting import is_number
from pipelines.workspace import MODEL, PREVIEWS, THUMBS, preview_path, round_dir, thumb_path

_PATHS = {THUMBS: thumb_path, PREVIEWS: preview_path}


def round_folders(cat: Catalog, campaign: str, index: int, checkpoint_path: str | None) -> list[Path]:
    """Where the round's files may be: its folder under the runs folder now, then the one its
    checkpoint was trained in (where that differs)."""
    here = round_dir(cat, campaign, index)
    folders = [here]
    if checkpoint_path:
        run = Path(checkpoint_path)
        trained_in = run.parent if run.name == MODEL else None
        if trained_in is not None and trained_in.is_absolute() and trained_in.resolve() != here.resolve():
            folders.append(trained_in)
    return folders


def find_image(cat: Catalog, campaign: str, index: int, checkpoint_path: str | None, kind: str,
               code: str) -> Path | None:
    """The pick's `kind` image (THUMBS, PREVIEWS) of the round, wherever it is (`round_folders`)."""
    first = _PATHS[kind](cat, campaign, index, code)
    if first.is_file():
        return first
    for folder in round_folders(cat, campaign, index, checkpoint_path)[1:]:
        path = safe_child(folder / kind, f"{code}.png")
        if path.is_file():
            return path
    return None


def shown_path(path: Path | None, folder: Path) -> str | None:
    """How report.json names an image: relative to the report's folder where it is in it."""
    if path is None:
        return None
    try:
        return path.relative_to(folder).as_posix()
    except ValueError:
        return str(path)


def validation_curve(checkpoint_path: str | Path | None, stored: list | None = None) -> list[dict]:
    """The validation rows of the round's training ({"step", "l1", "l_brdf", …} every val_every
    steps): as the round's metrics hold them, else from the trainer's history.json in its run folder."""
    rows = stored
    if not rows and checkpoint_path:
        try:
            rows = json.loads((Path(checkpoint_path) / "history.json").read_text()).get("val") or []
        except (OSError, ValueError, AttributeError):
            rows = []
    return [dict(r) for r in rows or [] if isinstance(r, dict) and is_number(r.get("step"))]
