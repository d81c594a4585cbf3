"""σ_BRDF read as an expected error: a monotone map from σ_BRDF to L_BRDF, with an interval.

A round fits it on its validation carve-out (measured pool materials the model did not fit on,
never the test split) and applies it to every scan it scores:

    log L_BRDF = a + b · σ_BRDF + ε,   b ≥ 0,   ε ~ s · t(n − 2)

σ_BRDF is already a logarithm (Eq. 2: the mean over pixels of the log of the rendered spread),
so this is a power law between the spread and the error.
- Why a fitted line and not isotonic regression: a round has 2–25 validation materials (10% of
  what it measured), too few for a step function to say anything between its points; L_BRDF is
  positive and spreads over a factor of several, which its log makes additive.
- Monotone by construction: where least squares finds b < 0 (σ_BRDF ranks the validation errors
  the wrong way round), b is set to 0 and the fit is the mean log error: every scan gets the same
  expected error, and the order of σ_BRDF — the worklist's — is never reversed.
- The expected L_BRDF is the fit's mean, exp(a + b·σ_BRDF + s²/2) (log-normal errors: the
  median exp(a + b·σ_BRDF) lies below it); the `level` interval is the
  regression's prediction interval for a new material (Student t, the leverage of its σ
  included), mapped back through exp.
- σ_BRDF is credited with at most `MAX_EXPLAINED` (90%) of the variance of the validation
  errors (log L_BRDF): the residual scale is at least √(1 − 0.9) of their own spread.  A few
  validation materials can lie on a line by chance: in the demo's 10% round the 4 validation
  materials (crepe, fleece, French terry, interlock) did, within 0.1%, and the interval came
  out ±0.5% wide while the test materials of other families scattered by ±30% about it
  (coverage 0.0).  Where σ_BRDF explains less than 90%, the floor does nothing.
- Fewer than `MIN_MATERIALS` validation materials: `fit` raises CannotCalibrate and says so;
  no interval is invented.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import stdtrit  # Student's t quantile; scipy.stats alone takes ~1.5 s to import

from umat_al.errors import UmatError

#: The fewest validation materials a calibration is fitted on (3 leave one degree of freedom).
MIN_MATERIALS = 4
#: The interval's nominal coverage.
LEVEL = 0.8
#: The largest share of the validation errors' variance σ_BRDF is credited with (module docstring).
MAX_EXPLAINED = 0.9


class CannotCalibrate(UmatError):
    """Too few (or unusable) validation materials to read σ_BRDF as an expected error."""


@dataclass(frozen=True)
class Calibration:
    """The fitted map: log L = a + b·σ_BRDF, residual scale `s` on `dof` degrees of freedom,
    `mean_x` and `sxx` (the validation σ_BRDF's mean and sum of squared deviations) for leverage."""

    a: float
    b: float
    s: float
    dof: int
    n: int
    mean_x: float
    sxx: float
    level: float = LEVEL

    def expected(self, sigma: Any) -> np.ndarray:
        """The expected (mean) L_BRDF of scans with σ_BRDF `sigma`."""
        return np.exp(self.a + self.b * np.asarray(sigma, dtype=np.float64) + self.s ** 2 / 2)

    def interval(self, sigma: Any) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the `level` prediction interval of L_BRDF at σ_BRDF `sigma`."""
        x = np.asarray(sigma, dtype=np.float64)
        leverage = 1.0 / self.n + ((x - self.mean_x) ** 2 / self.sxx if self.b > 0 and self.sxx > 0 else 0.0)
        half = stdtrit(self.dof, 0.5 + self.level / 2) * self.s * np.sqrt(1.0 + leverage)
        centre = self.a + self.b * x
        return np.exp(centre - half), np.exp(centre + half)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        return cls(**{k: data[k] for k in _FIT_KEYS})


#: A fit's numbers, as calibration.json holds them (Calibration.as_dict).
_FIT_KEYS = tuple(f.name for f in fields(Calibration))


def fit(sigma: Any, l_brdf: Any, *, level: float = LEVEL, min_materials: int = MIN_MATERIALS) -> Calibration:
    """The calibration of σ_BRDF against the L_BRDF of the same materials (validation carve-out)."""
    sigma, l_brdf = np.asarray(sigma, dtype=np.float64), np.asarray(l_brdf, dtype=np.float64)
    keep = np.isfinite(sigma) & np.isfinite(l_brdf) & (l_brdf > 0)
    n = int(keep.sum())
    if n < min_materials:
        raise CannotCalibrate(f"cannot calibrate σ_BRDF: {n} validation material{'s' * (n != 1)} with a σ_BRDF "
                              f"and an L_BRDF, at least {min_materials} needed (raise the campaign's val_min "
                              f"or val_fraction)")
    x, y = sigma[keep], np.log(l_brdf[keep])
    mean_x, sxx = float(x.mean()), float(((x - x.mean()) ** 2).sum())
    b = float(((x - mean_x) * (y - y.mean())).sum() / sxx) if sxx > 0 else 0.0
    if b <= 0:  # no (or reversed) relation: a constant, which keeps the worklist's order
        b, a, dof = 0.0, float(y.mean()), n - 1
    else:
        a, dof = float(y.mean() - b * mean_x), n - 2
    s = math.sqrt(float(((y - (a + b * x)) ** 2).sum()) / dof)
    s = max(s, math.sqrt((1 - MAX_EXPLAINED) * float(y.var(ddof=1))))
    return Calibration(a=a, b=b, s=s, dof=dof, n=n, mean_x=mean_x, sxx=sxx, level=level)


def reliability(cal: Calibration, sigma: Any, l_brdf: Any, *, bins: int = 4) -> dict[str, Any]:
    """How the calibration holds on other materials (the test split): the share of them inside
    their interval (`coverage`, against the nominal `level`), the calibration error (the mean,
    over σ-bins of about equal counts, of |mean expected − mean observed| weighted by the bin's
    share), and the bins themselves (σ range, count, mean expected, mean observed)."""
    sigma, l_brdf = np.asarray(sigma, dtype=np.float64), np.asarray(l_brdf, dtype=np.float64)
    keep = np.isfinite(sigma) & np.isfinite(l_brdf)
    sigma, l_brdf = sigma[keep], l_brdf[keep]
    if not len(sigma):
        return {"n": 0, "level": cal.level, "coverage": None, "calibration_error": None, "bins": []}
    expected = cal.expected(sigma)
    low, high = cal.interval(sigma)
    order = np.argsort(sigma, kind="stable")
    rows = []
    for part in np.array_split(order, min(bins, len(order))):
        rows.append({"sigma_low": float(sigma[part].min()), "sigma_high": float(sigma[part].max()), "n": len(part),
                     "expected": float(expected[part].mean()), "observed": float(l_brdf[part].mean())})
    error = sum(r["n"] * abs(r["expected"] - r["observed"]) for r in rows) / len(sigma)
    return {"n": int(len(sigma)), "level": cal.level,
            "coverage": float(np.mean((l_brdf >= low) & (l_brdf <= high))), "calibration_error": float(error),
            "bins": rows}


def expected_error(cal: Calibration | None, sigma: float | None) -> tuple[float | None, float | None, float | None]:
    """(expected L_BRDF, interval low, interval high) of a scan with σ_BRDF `sigma`; Nones where
    there is no calibration or no finite σ."""
    if cal is None or sigma is None or not math.isfinite(sigma):
        return None, None, None
    low, high = cal.interval(sigma)
    return float(cal.expected(sigma)), float(low), float(high)


def describe(cal: Calibration, sigma: float) -> str:
    """"expected L_BRDF 0.21 (80% interval 0.17–0.26)" for one scan."""
    low, high = cal.interval(sigma)
    return (f"expected L_BRDF {float(cal.expected(sigma)):.3g} ({cal.level:.0%} interval "
            f"{float(low):.3g}–{float(high):.3g})")


#: How `umat-al predict` and `evaluate` measure σ_BRDF where no round says how.
SIGMA_DEFAULTS: dict[str, int] = {"samples": 20, "tile": 512, "overlap": 64}
#: The least value of each: what the CLI's options accept.
_SIGMA_LEAST = {"samples": 0, "tile": 16, "overlap": 0}


def load(path: Path) -> tuple[Calibration | None, dict[str, int] | None]:
    """The calibration a round wrote beside its model (umat_al.checkpoint.CALIBRATION; what
    `pipelines.evaluation.calibrate` returns) and how that round measured σ_BRDF ("sigma_from":
    samples, tile, overlap): (None, None) where there is no file; the calibration is None where
    the round had no fit, the measure None in a file written before rounds recorded it.  A file
    that is not one (bad JSON, a fit or a measure without its numbers) raises UmatError naming it."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None, None
    except (OSError, ValueError) as e:
        raise UmatError(f"{path}: not a calibration file ({e})") from None
    if not isinstance(data, dict):
        raise UmatError(f"{path}: not a calibration file (a JSON object was expected)")
    fitted, measure = data.get("fit"), data.get("sigma_from")
    if fitted is not None and not (isinstance(fitted, dict) and all(_number(fitted.get(k)) for k in _FIT_KEYS)):
        raise UmatError(f"{path}: not a calibration file (its fit needs the numbers {', '.join(_FIT_KEYS)})")
    if measure is not None and not (isinstance(measure, dict) and all(
            isinstance(measure.get(k), int) and not isinstance(measure.get(k), bool) and measure[k] >= least
            for k, least in _SIGMA_LEAST.items())):
        raise UmatError(f"{path}: not a calibration file (sigma_from {measure!r} needs whole numbers samples >= 0, "
                        f"tile >= 16, overlap >= 0)")
    return (Calibration.from_dict(fitted) if fitted else None), measure


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def sigma_measure(recorded: dict[str, int] | None, **given: int | None) -> tuple[dict[str, int], dict[str, int]]:
    """How to measure σ_BRDF with a round's model: each setting of SIGMA_DEFAULTS as `given`
    (None: not given), else as the round `recorded` it (`load`'s second value), else the
    default.  Returns (the settings, {setting: the round's value} for those given otherwise): a
    σ_BRDF measured otherwise (fewer MC samples shift it; other tiles change the maps) is not
    what the calibration maps to an expected error."""
    recorded = recorded or {}
    how = {k: given[k] if given.get(k) is not None else recorded.get(k, default)
           for k, default in SIGMA_DEFAULTS.items()}
    return how, {k: recorded[k] for k in SIGMA_DEFAULTS if k in recorded and how[k] != recorded[k]}
