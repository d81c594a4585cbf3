"""How far a round's training is, as its trainer last wrote it (`umat_al.train`: progress.json in
the round's model folder, rewritten every REPORT_EVERY_S seconds or so while it trains).

`round status` reads it for a round in state training: the step, the steps, the ETA and the best
validation L_BRDF so far.  The file is reporting only: a missing or unreadable one says nothing
(the status reads as it would without it), and nothing a round does depends on it.
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from typing import Any

from catalog.db import Catalog
from pipelines.workspace import model_dir
from umat_al.train import PROGRESS_FILE, duration_text

_FIELDS = ("step", "steps", "loss", "val_l_brdf", "best_val_l_brdf", "eta_s", "updated_at")


def training_progress(cat: Catalog, campaign: str, index: int) -> dict[str, Any] | None:
    """The progress.json of round `index` of `campaign` ({step, steps, loss, val_l_brdf,
    best_val_l_brdf, eta_s, updated_at}), or None where there is none or it cannot be read."""
    path = model_dir(cat, campaign, index) / PROGRESS_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("step"), int) \
            or not isinstance(record.get("steps"), int):
        return None
    return {k: record.get(k) for k in _FIELDS}


def progress_line(record: dict[str, Any], *, running: bool, now: datetime | None = None) -> str:
    """'training: step 120 of 2000, ETA 3 min 20 s, best validation L_BRDF 0.2511 (at 13:05:00Z)'.

    The ETA counts from when the file was written; where no run holds the campaign (`running`
    False) there is none: the next `round run` goes on from the last checkpoint."""
    text = f"training: step {record['step']} of {record['steps']}"
    at = _when(record.get("updated_at"))
    if record["step"] >= record["steps"]:
        text += " (all steps done; the model is evaluated next)"
    elif running and record.get("eta_s") is not None:
        since = ((now or datetime.now(timezone.utc)) - at).total_seconds() if at else 0.0
        text += f", ETA {duration_text(max(0.0, record['eta_s'] - since))}"
    if record.get("best_val_l_brdf") is not None:
        text += f", best validation L_BRDF {record['best_val_l_brdf']:.4g}"
    if record.get("updated_at"):
        text += f" (as of {record['updated_at']})"
    if not running and record["step"] < record["steps"]:
        text += "; no run holds the campaign: the next `round run` goes on from the last checkpoint"
    return text


def _when(stamp: Any) -> datetime | None:
    """An `updated_at` (2026-12-22T13:05:00Z) as a datetime, None where it is not one."""
    try:
        return datetime.strptime(str(stamp), "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
    except ValueError:
        return None


def lease_live(lease: dict[str, Any]) -> bool:
    """Whether a run holds the campaign now (`round status`'s lease: a holder whose lease, an ISO
    time, has not expired); a holder with an unreadable expiry counts as live."""
    if not lease.get("holder"):
        return False
    try:
        expires = datetime.fromisoformat(lease["expires"])
    except (TypeError, ValueError):
        return True
    return expires.replace(tzinfo=expires.tzinfo or timezone.utc) > datetime.now(timezone.utc)
