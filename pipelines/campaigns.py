"""Campaigns: creating one, finding one, listing them, and what its pool looks like right now.

A campaign's budgets are percentages of the pool that is labelled at each round (default
10, 20, 40, 60, 80, 100), strictly increasing within (0, 100].  Which pool materials count as
labelled for a campaign depends on its `labels` setting:

- ``catalog`` (default, the live lab): every pool material with a measurement in the catalog.
- ``campaign`` (experiments that run several campaigns on one catalog): only the materials
  this campaign requested and that have since been measured, so one strategy's picks do not
  leak into another's training set.

A campaign is finished when the round of its last budget is done, or earlier, when its stopping
rule stopped it (`stop_of`; the rule is pipelines.stopping, checked by pipelines.rounds).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from catalog.db import Catalog
from catalog.errors import CatalogConflict
from catalog.models import Campaign, Family, Material, Measurement, Round, Scan, Selection
from catalog.names import check_campaign_name
from pipelines.lease import holder_name
from pipelines.recipe import AT_CREATION, check_settings, setting
from pipelines.stopping import describe as describe_rule
from umat_al.errors import UmatError
from umat_al.sizes import PRESETS
from umat_al.strategies import check_campaign_strategy, get_strategy, strategy_class

DEFAULT_BUDGETS = (10.0, 20.0, 40.0, 60.0, 80.0, 100.0)
#: tiny: on a CPU it learns more per minute than small (issue 8's measurements, docs/learning.md).
DEFAULT_PRESET = "tiny"
DEFAULT_STRATEGY = "sigma_brdf"
#: The most steps a round trains; its budget is `epochs` over its materials (pipelines.recipe.DEFAULTS).
DEFAULT_STEPS = 2000
LABEL_MODES = ("catalog", "campaign")


class BadSchedule(UmatError):
    """A budget schedule that is not strictly increasing percentages within (0, 100]."""


class UnknownCampaign(UmatError):
    """No campaign of that name (or several campaigns and none named)."""


def parse_budgets(text: str) -> list[float]:
    """'10,20,40' -> [10.0, 20.0, 40.0], checked."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadSchedule(f"budgets {text!r}: expected comma-separated percentages like 10,20,40,100") from None
    return check_budgets(values)


def check_budgets(budgets: list[float] | tuple[float, ...]) -> list[float]:
    values = [float(b) for b in budgets]
    if not values:
        raise BadSchedule("the budget schedule is empty; give percentages like 10,20,40,60,80,100")
    shown = ",".join(f"{b:g}" for b in values)
    bad = [b for b in values if not (0 < b <= 100) or not math.isfinite(b)]
    if bad:
        raise BadSchedule(f"budgets {shown}: {', '.join(f'{b:g}' for b in bad)} outside (0, 100]; "
                          f"budgets are percentages of the pool")
    for a, b in zip(values, values[1:]):
        if b <= a:
            raise BadSchedule(f"budgets {shown}: not strictly increasing ({a:g} then {b:g}); "
                              f"each round labels more of the pool than the one before")
    return values


def target_count(budget: float, n_pool: int) -> int:
    """How many pool materials a budget (percent) means: at least that share, rounded up."""
    return min(n_pool, math.ceil(budget * n_pool / 100 - 1e-9))


def is_cold_start(rnd: Round) -> bool:
    """A round 0 that picks the first materials with no model (strategy `umat_al.strategies.COLD_START`)."""
    return not strategy_class(rnd.strategy).uses_model


def is_final(camp: Campaign, rnd: Round) -> bool:
    """The last budget's round: it trains and evaluates but selects nothing."""
    return not is_cold_start(rnd) and rnd.budget >= max(camp.budgets)


def stop_of(rnd: Round | None) -> dict[str, Any] | None:
    """The stopping rule's verdict (Round.metrics["stop"], pipelines.stopping) where it stopped the
    campaign at `rnd`, its current round; None where it did not."""
    stop = ((rnd.metrics or {}).get("stop") or {}) if rnd is not None else {}
    return {"round": rnd.index, "budget": rnd.budget, **stop} if stop.get("stop") and rnd.state == "done" else None


def is_finished(camp: Campaign, rnd: Round | None) -> bool:
    """Whether the campaign whose current round is `rnd` will do nothing more: its final round is
    done, or its stopping rule stopped it."""
    return rnd is not None and rnd.state == "done" and (is_final(camp, rnd) or stop_of(rnd) is not None)


def stop_rule(camp: Campaign) -> str:
    """The campaign's stopping rule in words (its settings, pipelines.stopping)."""
    return describe_rule(setting(camp, "min_improvement"), setting(camp, "target_lbrdf"), setting(camp, "stopping"))


def next_budget(camp: Campaign, rnd: Round) -> float | None:
    """The budget the round after `rnd` trains at (None after the last)."""
    if is_cold_start(rnd):
        return rnd.budget
    later = [b for b in camp.budgets if b > rnd.budget]
    return min(later) if later else None


def create_campaign(cat: Catalog, name: str, *, strategy: str = DEFAULT_STRATEGY,
                    budgets: list[float] | tuple[float, ...] = DEFAULT_BUDGETS,
                    preset: str = DEFAULT_PRESET, steps: int = DEFAULT_STEPS, seed: int = 0,
                    warm_start: bool = False, labels: str = "catalog",
                    settings: dict[str, Any] | None = None, actor: str = "cli") -> Campaign:
    """Add a campaign; every setting is checked first (nothing is written on an error)."""
    name = check_campaign_name(name.strip())  # it names the campaign's folder under the runs directory
    check_campaign_strategy(strategy)
    budgets = check_budgets(budgets)
    if preset not in PRESETS:
        raise UmatError(f"unknown model preset {preset!r}; known: {', '.join(PRESETS)}")
    if steps < 1:
        raise UmatError(f"--steps {steps}: training needs at least 1 step")
    if labels not in LABEL_MODES:
        raise UmatError(f"labels {labels!r}: expected one of {', '.join(LABEL_MODES)}")
    check_settings(settings or {}, preset=preset)
    get_strategy(strategy, params=(settings or {}).get("strategy_params"))
    with cat.transaction(actor=actor) as tx:
        if tx.session.scalar(select(Campaign.id).where(Campaign.name == name)) is not None:
            raise CatalogConflict(f"a campaign named {name!r} already exists; pick another name "
                                  f"(`umat-al campaign list` shows them)")
        camp = Campaign(name=name, strategy=strategy, budgets=budgets, preset=preset, steps=steps,
                        seed=seed, warm_start=warm_start,
                        settings={"labels": labels, **AT_CREATION, **(settings or {})})
        tx.session.add(camp)
        tx.session.flush()
        tx.event("campaign.create", name, strategy=strategy, budgets=budgets, preset=preset, steps=steps,
                 seed=seed, warm_start=warm_start, labels=labels)
    return camp


def get_campaign(session: Session, name: str | None) -> Campaign:
    """Campaign `name`; without a name, the only campaign (an error if there are 0 or several)."""
    if name is not None:
        camp = session.scalar(select(Campaign).where(Campaign.name == name))
        if camp is None:
            known = ", ".join(session.scalars(select(Campaign.name).order_by(Campaign.name))) or "none"
            raise UnknownCampaign(f"no campaign named {name!r} (campaigns: {known})")
        return camp
    camps = list(session.scalars(select(Campaign).order_by(Campaign.name)))
    if not camps:
        raise UnknownCampaign("no campaigns yet; create one with `umat-al campaign create NAME`")
    if len(camps) > 1:
        raise UnknownCampaign(f"{len(camps)} campaigns ({', '.join(c.name for c in camps)}); "
                              f"say which with --campaign")
    return camps[0]


def current_round(session: Session, camp: Campaign) -> Round | None:
    return session.scalar(select(Round).where(Round.campaign_id == camp.id)
                          .order_by(Round.index.desc()).limit(1))


@dataclass
class Pool:
    """A campaign's view of the pool: which materials are labelled, waiting, skipped."""

    family: dict[int, str]                 # every pool material (with a scan): id -> family
    code: dict[int, str]
    labeled: set[int] = field(default_factory=set)
    requested: set[int] = field(default_factory=set)   # asked for, not yet measured
    skipped: set[int] = field(default_factory=set)
    retired: set[int] = field(default_factory=set)     # retired while the current round ran: never picked

    @property
    def size(self) -> int:
        return len(self.family)

    @property
    def unlabeled(self) -> set[int]:
        return set(self.family) - self.labeled

    def candidates(self) -> set[int]:
        """What may still be picked: unlabelled, not waiting, not skipped by this campaign, not retired."""
        return self.unlabeled - self.requested - self.skipped - self.retired

    def labeled_by_family(self) -> dict[str, int]:
        out: dict[str, int] = defaultdict(int)
        for mid in self.labeled:
            out[self.family[mid]] += 1
        return dict(out)


def _in_round(retired_at: datetime | None, since: datetime | None) -> bool:
    """Whether a material retired at `retired_at` is still in the pool of a round begun at `since`."""
    return retired_at is None or (since is not None and retired_at > since)


def pool(session: Session, camp: Campaign) -> Pool:
    """The campaign's pool now (materials of the test split are never in it).

    A retired material leaves it from the next round on: the round in progress when it was retired
    keeps it (its budget and records stay as they were), but never picks it."""
    rnd = current_round(session, camp)
    since = rnd.started_at if rnd is not None else None
    rows = [row for row in session.execute(
        select(Material.id, Material.code, Family.name, Material.retired_at)
        .join(Family, Material.family_id == Family.id)
        .where(Material.split == "pool", Material.id.in_(select(Scan.material_id)))).all()
        if _in_round(row[3], since)]
    p = Pool(family={mid: fam for mid, _, fam, _ in rows}, code={mid: code for mid, code, _, _ in rows},
             retired={mid for mid, _, _, at in rows if at is not None})
    measured = set(session.scalars(select(Measurement.material_id).where(
        Measurement.material_id.in_(list(p.family)))))
    sels = session.execute(select(Selection.material_id, Selection.status)
                           .join(Round, Selection.round_id == Round.id)
                           .where(Round.campaign_id == camp.id)).all()
    asked = {mid for mid, status in sels if status != "skipped"}
    p.skipped = {mid for mid, status in sels if status == "skipped"} - measured
    mode = (camp.settings or {}).get("labels", "catalog")
    p.labeled = measured if mode == "catalog" else measured & asked
    p.requested = {mid for mid, status in sels if status == "requested"} - p.labeled
    return p


@dataclass(frozen=True)
class CampaignInfo:
    name: str
    strategy: str
    budgets: list[float]
    preset: str
    steps: int
    seed: int
    warm_start: bool
    labels: str
    state: str
    round: int | None
    budget: float | None
    labeled: int
    pool: int
    last_metrics: dict[str, Any] | None
    lease_holder: str | None
    stop_rule: str = ""
    stopped: dict[str, Any] | None = None  # where and why its stopping rule stopped it (stop_of)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def describe(session: Session, camp: Campaign) -> CampaignInfo:
    rnd = current_round(session, camp)
    p = pool(session, camp)
    evaluated = session.scalar(select(Round).where(Round.campaign_id == camp.id, Round.metrics.is_not(None))
                               .order_by(Round.index.desc()).limit(1))
    last = None
    if evaluated is not None:
        test = dict((evaluated.metrics or {}).get("test") or {})
        last = {"round": evaluated.index, "budget": evaluated.budget,
                "n_train": (evaluated.metrics or {}).get("n_train"), **test}
    return CampaignInfo(name=camp.name, strategy=camp.strategy, budgets=list(camp.budgets), preset=camp.preset,
                        steps=camp.steps, seed=camp.seed, warm_start=camp.warm_start,
                        labels=(camp.settings or {}).get("labels", "catalog"),
                        state="new" if rnd is None else rnd.state, round=None if rnd is None else rnd.index,
                        budget=None if rnd is None else rnd.budget, labeled=len(p.labeled), pool=p.size,
                        last_metrics=last, lease_holder=holder_name(camp.lease_holder), stop_rule=stop_rule(camp),
                        stopped=stop_of(rnd))


def list_campaigns(cat: Catalog) -> list[CampaignInfo]:
    with cat.session() as s:
        return [describe(s, c) for c in s.scalars(select(Campaign).order_by(Campaign.name))]
