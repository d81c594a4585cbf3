"""What a round's stored metrics say, in the words the reports, `round run` and the scheduler use.

Reading Round.metrics (written by `pipelines.evaluation`): whether the model beats the trivial
predictor, a one-line headline, the warnings, σ_BRDF's calibration and the training curve.  No
torch here: the reports and `round status` read rounds without loading a model.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from umat_al.calibration import Calibration
from umat_al.metric_names import SKILL_LABELS


def store_value(x: float | None) -> float:
    """Scores are NOT NULL: a non-finite σ is stored as −inf (ranked last by every strategy)."""
    return float(x) if x is not None and np.isfinite(x) else float("-inf")


def round_calibration(metrics: dict[str, Any] | None):
    """The umat_al.calibration.Calibration in a round's metrics (`calibrate`), or None (too few
    validation materials, or a round evaluated before rounds calibrated)."""
    fitted = ((metrics or {}).get("calibration") or {}).get("fit")
    return Calibration.from_dict(fitted) if fitted else None


def behind_trivial(test: dict[str, Any]) -> dict[str, float]:
    """The skills of a round's test summary that are <= 0 (name as people say it -> skill): where
    the model does not beat the trivial predictor.  Missing skills judge nothing."""
    return {label: test[f"skill_{k}"] for k, label in SKILL_LABELS.items()
            if isinstance(test.get(f"skill_{k}"), (int, float)) and test[f"skill_{k}"] <= 0}


def headline(test: dict[str, Any]) -> str:
    """The test summary in a few words, "L_BRDF 0.2907, skill 0.0707; angular error 23.5°, skill
    0.0147" (what is missing is left out)."""
    parts = []
    for key, (label, unit) in {"l_brdf": ("L_BRDF", ""), "angular_deg": ("angular error", "°")}.items():
        value, gain = test.get(key), test.get(f"skill_{key}")
        if isinstance(value, (int, float)):
            gain_text = f", skill {gain:.3g}" if isinstance(gain, (int, float)) else ""
            parts.append(f"{label} {value:.4g}{unit}{gain_text}")
    return "; ".join(parts)


def trivial_warning(test: dict[str, Any], *, who: str = "the model") -> str | None:
    """A one-line `warning: …` when the model does not beat the trivial predictor, else None."""
    behind = behind_trivial(test)
    if not behind:
        return None
    skills = " and ".join(f"{label} (skill {value:.3g})" for label, value in behind.items())
    return (f"warning: {who} does not beat the trivial predictor (flat normals, the pool's mean roughness "
            f"and specular) on {skills}; its σ_BRDF and picks rest on a model that has not learned")


#: A family's first test material comes at this many materials by the default split rule (catalog.splits:
#: round(10% of n), half to even; a lab may choose another, `umat-al split rule`).
FIRST_TEST_AT = 6


def untested_warning(n_test: int, *, who: str = "the round") -> str | None:
    """A one-line `warning: …` when an evaluation had no test material to measure, else None."""
    if n_test:
        return None
    return (f"warning: {who} was evaluated on 0 test materials: no measured material is in the test split "
            f"(by the default split rule a family gets its first at {FIRST_TEST_AT} materials, `umat-al split "
            f"show`; import the test materials' measurements), "
            f"so no metric says how good its model is")


def train_curve(run: Path) -> list[dict[str, float]]:
    """The training losses the trainer logged (history.json), one row per log interval."""
    try:
        return list(json.loads((run / "history.json").read_text()).get("train", []))
    except (OSError, ValueError):
        return []
