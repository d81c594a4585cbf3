"""How the round report sets a round beside its baselines: the trivial predictor on every map, a
random ranking for σ_BRDF, and the campaign's previous round.  Read-only, torch-free: numbers in,
numbers and words out (the report's JSON and HTML both carry them).

- `skills`: 1 − metric / trivial predictor's for L_BRDF, the angular error, roughness L1 and
  specular L1; where a round stored no `skill_*` for a map (rounds store it for L_BRDF and the
  angular error only) it is computed from the stored metric and the trivial predictor's.
- `behind_trivial`: the maps whose skill is ≤ 0 (the red banner names each).
- `ranking_behind_random`: σ_BRDF's AUSE against a random ranking's, where σ_BRDF ranks worse.
- `change`: a change since the previous round as people read it: a relative change for an error
  ("−12%"), a difference for a correlation ("+0.145": 0.009 → 0.154 is not "+1611%").
"""

from __future__ import annotations

from typing import Any

from pipelines.formatting import fmt_pct_change, is_number, pct_change
from umat_al.metric_names import SKILL_LABELS

#: Every map's skill over the trivial predictor, by its metric (how people call it).
MAP_SKILLS: dict[str, str] = {**SKILL_LABELS, "rough_l1": "roughness L1", "spec_l1": "specular L1"}
#: Metrics that are correlations (−1 … 1): their changes are differences, not ratios.
CORRELATIONS = frozenset({"rough_rho", "spec_rho", "pearson_sigma_lbrdf", "spearman_sigma_lbrdf"})


def skills(test: dict[str, Any]) -> dict[str, float | None]:
    """metric -> skill over the trivial predictor (None where the round lacks either number)."""
    out: dict[str, float | None] = {}
    for key in MAP_SKILLS:
        stored, now, trivial = test.get(f"skill_{key}"), test.get(key), test.get(f"trivial_{key}")
        if is_number(stored):
            out[key] = float(stored)
        elif is_number(now) and is_number(trivial) and trivial > 0:
            out[key] = 1.0 - float(now) / float(trivial)
        else:
            out[key] = None
    return out


def behind_trivial(test: dict[str, Any]) -> dict[str, float]:
    """The maps on which the model does not beat the trivial predictor: label -> skill (≤ 0)."""
    return {MAP_SKILLS[k]: v for k, v in skills(test).items() if v is not None and v <= 0}


def ranking_behind_random(test: dict[str, Any]) -> dict[str, float] | None:
    """{"ause", "ause_random"} where σ_BRDF's ranking of the test errors is worse than a random
    ranking's (a larger AUSE), else None (or where either was not measured)."""
    ause, rand = test.get("ause"), test.get("ause_random")
    if is_number(ause) and is_number(rand) and ause > rand:
        return {"ause": float(ause), "ause_random": float(rand)}
    return None


def fmt_difference(diff: float) -> str:
    """A signed difference of correlations: "+0.145", "−0.020" (a real minus sign)."""
    text = f"{diff:+.3f}" if abs(diff) >= 0.0005 or diff == 0 else f"{diff:+.1g}"
    return ("0.000" if text in ("+0.000", "-0.000") else text).replace("-", "−")


def change(key: str, now: Any, before: Any, *, lower: bool) -> dict[str, Any]:
    """{"text", "kind" ("difference" | "relative"), "direction" ("better" | "worse" | None)} of
    `key` going from `before` to `now`."""
    if not (is_number(now) and is_number(before)):
        return {"text": "—", "kind": None, "direction": None}
    direction = None if now == before else ("better" if (now < before) == lower else "worse")
    if key in CORRELATIONS:
        return {"text": fmt_difference(float(now) - float(before)), "kind": "difference", "direction": direction}
    return {"text": fmt_pct_change(pct_change(float(now), float(before))), "kind": "relative", "direction": direction}


def changes(test: dict[str, Any], before: dict[str, Any], metrics: dict[str, tuple[str, bool]]) -> dict[str, dict]:
    """`change` of each metric in `metrics` (key -> (label, lower is better)) the round has."""
    return {k: change(k, test.get(k), before.get(k), lower=lower) for k, (_, lower) in metrics.items() if k in test}
