"""How the reports print and store numbers: one place, so the HTML, the JSON, the terminal and
the tests agree.

- `fmt`, `fmt_pct_change`, `fmt_when`: a number, a relative change, a timestamp as people read them.
- `is_number`: whether a value is a real, finite number (what the tables and plots can show).
- `json_safe` / `dump_json`: NaN and Inf become null, numpy scalars Python numbers (JSON has no
  NaN), and the reports' strict, indented UTF-8 JSON.
- `render_template`: a page from `pipelines/templates/` (jinja2), with the filters above
  (`num`, `change`, `when`).  Not to be confused with `umat_al.render`, the BRDF.
"""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from jinja2 import Environment, FileSystemLoader, StrictUndefined

TEMPLATES = Path(__file__).parent / "templates"


def is_number(v: Any) -> bool:
    """Whether `v` is a real, finite number (not None, not a bool, not NaN/Inf)."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and math.isfinite(float(v))


def fmt(value: Any, digits: int = 4) -> str:
    """A number as the reports print it: 4 significant digits; '—' for missing or non-finite."""
    if isinstance(value, bool) or value is None:
        return "—"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.{digits}g}"
    return "—"


def pct_change(new: float | None, old: float | None) -> float | None:
    """(new − old) / |old|; None where either is missing or not finite, or old is 0."""
    if new is None or old is None or not (math.isfinite(new) and math.isfinite(old)) or old == 0:
        return None
    return (new - old) / abs(old)


def fmt_pct_change(change: float | None) -> str:
    """A relative change as "+12%", "−0.4%" (a real minus sign, never a bare "−0%"); '—' for None."""
    if change is None:
        return "—"
    pct = change * 100
    text = f"{pct:+.1f}%" if abs(pct) < 1 else f"{pct:+.0f}%"
    return text.replace("-", "−")


def fmt_when(iso: str | None) -> str:
    """An ISO timestamp as a lab manager reads it: "2026-12-12 13:00 UTC" (the JSON keeps ISO)."""
    if not iso:
        return "—"
    t = datetime.fromisoformat(iso)
    t = t.astimezone(timezone.utc) if t.tzinfo else t.replace(tzinfo=timezone.utc)
    return f"{t:%Y-%m-%d %H:%M} UTC"


def json_safe(obj: Any) -> Any:
    """JSON-safe: non-finite floats become None, numpy scalars Python numbers; containers are walked."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def dump_json(data: Any) -> bytes:
    """The reports' JSON: strict (no NaN), UTF-8, indented, newline-terminated."""
    return (json.dumps(json_safe(data), indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()


def render_template(template: str, **context: Any) -> str:
    """`pipelines/templates/TEMPLATE` filled with `context` (autoescaped; a missing name is an error)."""
    env = Environment(loader=FileSystemLoader(TEMPLATES), autoescape=True, undefined=StrictUndefined,
                      trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters["num"] = fmt
    env.filters["change"] = fmt_pct_change
    env.filters["when"] = fmt_when
    return env.get_template(template).render(**context)


def trained_on(n_measured: int | None, n_validation: int | None, budget: float | None = None, *,
               chose: bool = False) -> str:
    """How the round report and `round run` say what a round trained on: its measured materials
    (`budget` % of the pool), those it fitted and those it held out to calibrate σ_BRDF (and, where
    the round `chose` its checkpoint on them, to choose it)."""
    said = f"trained on {fmt(n_measured)} measured materials" + (f", {fmt(budget)}% of the pool" if budget is not None else "")
    if not n_validation:
        return said
    use = "choose the checkpoint and calibrate σ_BRDF" if chose else "calibrate σ_BRDF"
    return f"{said} ({fmt(n_measured - n_validation)} fitted, {fmt(n_validation)} held out to {use})"
