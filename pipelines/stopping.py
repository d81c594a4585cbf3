"""When to stop measuring: the campaign's stopping rule, as arithmetic on what rounds measured.

A round that would pick (not a cold start, not the final budget) is judged once its model is
evaluated and every unmeasured pool scan has its σ_BRDF, before it picks.  Two rules; either
one stops the campaign:

- improvement: the test L_BRDF improved by less than `min_improvement` (a fraction) over the
  last two rounds, (L[r−2] − L[r]) / L[r−2] over the campaign's last three evaluated rounds.
  With fewer than three it cannot judge.
- target: the expected L_BRDF of every unmeasured pool scan the round scored (σ_BRDF read by
  the round's calibration, `umat_al.calibration`) is below `target_lbrdf`, the lab's target.
  A round without a calibration cannot judge, and says why.

The settings (`pipelines.recipe.DEFAULTS`): `min_improvement` 0.02, `target_lbrdf` 0 (off: a
target the lab sets, `campaign create --target-lbrdf 0.2`), `stopping` true (false: the
campaign is never judged; the experiment's campaigns run every budget and its report says,
post hoc, where the rule would have stopped them: `would_stop`).

Why 2%.  docs/learning.md's learning curve (the round recipe, means over three seeds): L_BRDF
0.279 at 10%, 0.267 at 20%, 0.2515 at 100%.  Log-linear between 20% and 100%, the default
budgets' improvement over two rounds is 6.7% at 40% (from 10%), 4.0% at 60%, 2.6% at 80%: on
a curve where measuring still pays, as that one does (the angular error fell from 20° to 15.7°),
2% carries on to the last budget.  The seed alone moves a model's L_BRDF by an sd of 0.003–0.004
(1.1–1.6%) at 20% and 100%, so the difference of two rounds' models by about √2 times that,
~2%: an improvement under 2% is one training noise could have made by itself, and two more
rounds of measuring bought nothing that can be told apart from nothing.

Nothing here touches the catalog: `pipelines.rounds` reads the rounds and scores, asks `judge`
and keeps its verdict in Round.metrics["stop"].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pipelines.formatting import is_number

if TYPE_CHECKING:
    from umat_al.calibration import Calibration

#: The names of the two rules, in the order they are judged (and named in a verdict).
IMPROVEMENT, TARGET = "improvement", "target"


def relative_improvement(before: float, after: float) -> float:
    """(before − after) / before: the share by which an error fell (negative: it rose)."""
    return (before - after) / before


def _pct(x: float) -> str:
    """A share as a verdict says it: "0.4%", "12%"."""
    return f"{x:.1%}" if abs(x) < 0.1 else f"{x:.0%}"


@dataclass(frozen=True)
class Evaluated:
    """An evaluated round as the improvement rule reads it: index, budget (%), test L_BRDF."""

    index: int
    budget: float
    l_brdf: float | None


@dataclass(frozen=True)
class Judgement:
    """One rule on one round: `fires` True (stop), False (carry on) or None (cannot judge), why in
    words, and the numbers it judged by."""

    rule: str
    fires: bool | None
    why: str
    numbers: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"fires": self.fires, "why": self.why, **self.numbers}


def improvement_rule(rounds: Sequence[Evaluated], min_improvement: float) -> Judgement:
    """Whether the test L_BRDF improved by less than `min_improvement` from the third-last of the
    evaluated `rounds` (in index order) to the last; 0 turns the rule off."""
    numbers: dict[str, Any] = {"min_improvement": min_improvement}
    if not min_improvement:
        return Judgement(IMPROVEMENT, None, "off (min_improvement 0)", numbers)
    if len(rounds) < 3:
        return Judgement(IMPROVEMENT, None, f"needs 3 evaluated rounds, has {len(rounds)}", numbers)
    first, last = rounds[-3], rounds[-1]
    missing = [r.index for r in rounds[-3:] if not is_number(r.l_brdf) or r.l_brdf <= 0]
    if missing:
        return Judgement(IMPROVEMENT, None, f"round {missing[0]} has no test L_BRDF (no test material was "
                                            f"measured)", numbers)
    gain = relative_improvement(first.l_brdf, last.l_brdf)
    numbers.update({"rounds": [first.index, last.index], "budgets": [first.budget, last.budget],
                    "l_brdf": [first.l_brdf, last.l_brdf], "improvement": gain})
    fires = gain < min_improvement
    moved = f"improved by {_pct(gain)}" if gain >= 0 else f"got worse by {_pct(-gain)}"
    return Judgement(IMPROVEMENT, fires,
                     f"the test L_BRDF {moved} over the last two rounds ({first.l_brdf:.4g} at round {first.index}, "
                     f"{first.budget:g}%, to {last.l_brdf:.4g} at round {last.index}, {last.budget:g}%), "
                     f"{'less than' if fires else 'at least'} the {_pct(min_improvement)} the campaign asks for",
                     numbers)


def target_rule(cal: Calibration | None, sigmas: Sequence[float], target: float, *,
                why_uncalibrated: str | None = None) -> Judgement:
    """Whether the expected L_BRDF (`cal` read at each σ_BRDF of `sigmas`, the round's unmeasured
    pool scans) is below `target` for every scan; 0 turns the rule off."""
    numbers: dict[str, Any] = {"target_lbrdf": target}
    if not target:
        return Judgement(TARGET, None, "off (no target_lbrdf)", numbers)
    if cal is None:
        reason = why_uncalibrated or "the round has no calibration"
        return Judgement(TARGET, None, f"cannot judge without σ_BRDF read as an expected error: {reason}", numbers)
    if not sigmas:
        return Judgement(TARGET, None, "no unmeasured pool scan was scored", numbers)
    unusable = sum(not is_number(s) for s in sigmas)
    if unusable:
        return Judgement(TARGET, None, f"{unusable} of the {len(sigmas)} unmeasured scans have no finite σ_BRDF",
                         numbers)
    expected = [float(cal.expected(s)) for s in sigmas]
    worst = max(range(len(sigmas)), key=expected.__getitem__)
    above = sum(e >= target for e in expected)
    numbers.update({"n_scans": len(sigmas), "above": above, "max_expected": expected[worst],
                    "max_high": float(cal.interval(sigmas[worst])[1]), "max_sigma_brdf": float(sigmas[worst])})
    if above:
        return Judgement(TARGET, False, f"{above} of the {len(sigmas)} unmeasured scans have an expected L_BRDF at "
                                        f"or above the target {target:g} (the highest: {expected[worst]:.3g})",
                         numbers)
    return Judgement(TARGET, True, f"the expected L_BRDF of every one of the {len(sigmas)} unmeasured scans is "
                                   f"below the target {target:g} (the highest: {expected[worst]:.3g})", numbers)


@dataclass(frozen=True)
class Verdict:
    """The rules on one round: whether the campaign stops there, by which rule, and why."""

    stop: bool
    rule: str | None
    why: str
    judgements: tuple[Judgement, ...]

    def as_dict(self) -> dict[str, Any]:
        """What Round.metrics["stop"] keeps: stop, rule, why, and each rule's judgement by name."""
        return {"stop": self.stop, "rule": self.rule, "why": self.why,
                **{j.rule: j.as_dict() for j in self.judgements}}


def decide(*judgements: Judgement) -> Verdict:
    """Stop where any rule fires (named by the first that does); else carry on, saying each rule's why."""
    fired = [j for j in judgements if j.fires]
    if fired:
        return Verdict(True, fired[0].rule, "; and ".join(j.why for j in fired), judgements)
    return Verdict(False, None, "; ".join(f"{j.rule}: {j.why}" for j in judgements), judgements)


def judge(rounds: Sequence[Evaluated], cal: Calibration | None, sigmas: Sequence[float], *,
          min_improvement: float, target: float, why_uncalibrated: str | None = None) -> Verdict:
    """Both rules on the last of `rounds` (the campaign's evaluated rounds so far, in index order)."""
    return decide(improvement_rule(rounds, min_improvement),
                  target_rule(cal, sigmas, target, why_uncalibrated=why_uncalibrated))


def describe(min_improvement: float, target: float, enabled: bool = True) -> str:
    """The rule in words, as `campaign create` and `campaign list --json` say it."""
    rules = ([f"its test L_BRDF improves by less than {_pct(min_improvement)} over two rounds"]
             if min_improvement else []) + \
        ([f"every unmeasured scan's expected L_BRDF is below {target:g}"] if target else [])
    if not enabled or not rules:
        return "never stops before its last budget"
    return "stops when " + ", or when ".join(rules)


# --- post hoc, for the experiment ----------------------------------------------------------------

def stop_index(rounds: Sequence[Evaluated], min_improvement: float, *, final: float) -> int | None:
    """The first of a campaign's evaluated `rounds` at which the improvement rule would have stopped
    it (None: never); the round of the `final` budget is not judged, as in a live campaign."""
    for i in range(2, len(rounds)):
        if rounds[i].budget < final and improvement_rule(rounds[: i + 1], min_improvement).fires:
            return i
    return None


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _seed_stop(points: list[dict], min_improvement: float, final: float, pool: int) -> dict[str, Any]:
    """One campaign's evaluated rounds (`comparison.read_runs` points, in budget order, at least
    one): where the rule would have stopped it, or that it never would have (it measured
    everything), or neither yet (`pending`)."""
    rounds = [Evaluated(p["round"], p["budget"], p["test"].get("l_brdf")) for p in points]
    full = next((p for p in points if p["budget"] == final), None)
    i = stop_index(rounds, min_improvement, final=final)
    at = points[i] if i is not None else full
    return {"fired": i is not None, "pending": at is None, "reached": points[-1]["budget"],
            "budget": at["budget"] if at else None,
            "materials": math.ceil(at["budget"] * pool / 100 - 1e-9) if at else None,
            "l_brdf": at["test"].get("l_brdf") if at else None,
            "full_l_brdf": full["test"].get("l_brdf") if full else None}


def would_stop(runs: dict[str, dict[str, list[dict]]], facts: dict[str, dict], *, pool: int,
               default: float) -> dict[str, dict[str, Any]]:
    """Per strategy: where the improvement rule would have stopped each seed's campaign (post hoc, on
    the test L_BRDF of its evaluated rounds), what that model cost in measurements (the share of the
    pool measured) and its test L_BRDF, beside the final budget's (measuring everything); means over
    the seeds where the answer is known.  A seed still running whose rule has not fired is `pending`.

    `facts` (by campaign: strategy, seed, budgets, min_improvement) give each campaign's own
    threshold and final budget; `default` is the threshold where a campaign's is not recorded.
    """
    setup = {(f["strategy"], str(f["seed"])): f for f in facts.values()}
    out = {}
    for strategy, by_seed in runs.items():
        seeds = {}
        for seed, points in by_seed.items():
            if not points:
                continue
            f = setup.get((strategy, seed), {})
            final = max(f.get("budgets") or [p["budget"] for p in points])
            threshold = f.get("min_improvement", default)
            seeds[seed] = {**_seed_stop(points, threshold, final, pool), "final": final,
                           "min_improvement": threshold}
        known = [s for s in seeds.values() if not s["pending"]]
        finals = [s["full_l_brdf"] for s in seeds.values() if is_number(s["full_l_brdf"])]
        at = [s["l_brdf"] for s in known if is_number(s["l_brdf"])]
        budget = _mean([s["budget"] for s in known])
        final = max((s["final"] for s in seeds.values()), default=None)
        l_stop, l_full = _mean(at), _mean(finals)
        out[strategy] = {
            "seeds": seeds, "known": len(known), "fired": sum(s["fired"] for s in known),
            "min_improvement": next((s["min_improvement"] for s in seeds.values()), default),
            "final": final, "budget": budget,
            "materials": _mean([s["materials"] for s in known]),
            "saved": final - budget if budget is not None and final is not None else None,
            "l_brdf": l_stop, "full_l_brdf": l_full,
            "l_brdf_cost": (l_stop - l_full) / l_full if l_stop is not None and l_full else None}
    return out
