"""When to stop measuring: the rule's arithmetic on its own, campaigns that stop by it in real
runs (and say why, and do nothing more), settings that cannot work, and the experiment report's
"where the rule would have stopped" table from made-up rounds.  The real runs use the 64²
library and the helpers of test_rounds.py; every test that takes `backend` runs on SQLite and
on PostgreSQL (conftest.py)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from sqlalchemy import func, select

from catalog.db import init_catalog
from catalog.models import Campaign, Event, Round
from pipelines.campaigns import create_campaign
from pipelines.recipe import AT_CREATION, DEFAULTS
from pipelines.stopping import (Evaluated, decide, improvement_rule, judge, relative_improvement, stop_index,
                                target_rule, would_stop)
from test_rounds import cli, clone, counts, make_lab, round_folder, round_states, selections
from umat_al.calibration import Calibration
from umat_al.errors import UmatError

pytestmark = [pytest.mark.both_backends, pytest.mark.slow]


def curve(*values: float, budgets=(10, 20, 40, 60, 80, 100)) -> list[Evaluated]:
    return [Evaluated(i + 1, b, v) for i, (b, v) in enumerate(zip(budgets, values))]


# --- the arithmetic ----------------------------------------------------------------------------

def test_the_improvement_rule_compares_the_last_round_with_the_one_two_before():
    carry_on = improvement_rule(curve(0.279, 0.267, 0.2603), 0.02)
    assert carry_on.fires is False and carry_on.numbers["rounds"] == [1, 3]
    assert carry_on.numbers["improvement"] == pytest.approx((0.279 - 0.2603) / 0.279)
    assert "improved by 6.7% over the last two rounds (0.279 at round 1, 10%, to 0.2603 at round 3, 40%)" \
        in carry_on.why and "at least the 2.0%" in carry_on.why
    stop = improvement_rule(curve(0.279, 0.2, 0.2745), 0.02)  # round 2 does not count: r−2 to r
    assert stop.fires is True and stop.numbers["improvement"] == pytest.approx(0.0161, abs=1e-4)
    assert "improved by 1.6%" in stop.why and "less than the 2.0% the campaign asks for" in stop.why
    worse = improvement_rule(curve(0.25, 0.26, 0.27, 0.30), 0.02)
    assert worse.fires is True and "got worse by 15%" in worse.why and worse.numbers["rounds"] == [2, 4]


@pytest.mark.parametrize("rounds, fraction, why", [
    (curve(0.28, 0.27), 0.02, "needs 3 evaluated rounds, has 2"),
    (curve(0.28, None, 0.26), 0.02, "round 2 has no test L_BRDF"),
    (curve(0.28, 0.27, 0.27), 0, "off (min_improvement 0)"),
])
def test_the_improvement_rule_says_when_it_cannot_judge(rounds, fraction, why):
    j = improvement_rule(rounds, fraction)
    assert j.fires is None and why in j.why


def test_on_the_documented_learning_curve_the_default_carries_on_to_the_last_budget():
    """docs/learning.md: 0.279 at 10%, 0.267 at 20%, 0.2515 at 100%, log-linear in between: what
    pipelines.stopping's docstring reads the 2% default from."""
    points = [0.279] + [0.267 - (0.267 - 0.2515) * math.log(b / 20) / math.log(5) for b in (20, 40, 60, 80, 100)]
    rounds = curve(*points)
    gains = [relative_improvement(rounds[i - 2].l_brdf, rounds[i].l_brdf) for i in (2, 3, 4)]
    assert gains == pytest.approx([0.067, 0.040, 0.026], abs=1e-3)
    assert stop_index(rounds, DEFAULTS["min_improvement"], final=100) is None
    assert stop_index(rounds, 0.03, final=100) == 4  # at 80%
    assert stop_index(rounds, 1.0, final=100) == 2  # the first round that can be judged
    assert stop_index(rounds[:3], 1.0, final=40) is None  # the final budget is never judged


#: expected L_BRDF = 0.2 at σ_BRDF −5, rising with σ (b = 0.1).
CAL = Calibration(a=math.log(0.2) + 0.5, b=0.1, s=0.2, dof=4, n=6, mean_x=-5.0, sxx=2.0)


def test_the_target_rule_needs_every_unmeasured_scan_below_the_target():
    below = target_rule(CAL, [-6.0, -5.5], 0.2)
    assert below.fires is True and below.numbers["n_scans"] == 2 and below.numbers["above"] == 0
    assert below.numbers["max_expected"] == pytest.approx(0.2 * math.exp(-0.05 + CAL.s ** 2 / 2))  # log-normal mean
    assert "every one of the 2 unmeasured scans is below the target 0.2 (the highest: 0.194)" in below.why
    one_above = target_rule(CAL, [-6.0, -5.5, -4.0], 0.2)
    assert one_above.fires is False and "1 of the 3 unmeasured scans have an expected L_BRDF at or above" \
        in one_above.why and one_above.numbers["max_sigma_brdf"] == -4.0


@pytest.mark.parametrize("cal, sigmas, target, why", [
    (None, [-6.0], 0.2, "cannot judge without σ_BRDF read as an expected error: cannot calibrate (2 materials)"),
    (CAL, [], 0.2, "no unmeasured pool scan was scored"),
    (CAL, [-6.0, float("-inf")], 0.2, "1 of the 2 unmeasured scans have no finite σ_BRDF"),
    (CAL, [-6.0], 0, "off (no target_lbrdf)"),
])
def test_the_target_rule_says_when_it_cannot_judge(cal, sigmas, target, why):
    j = target_rule(cal, sigmas, target, why_uncalibrated="cannot calibrate (2 materials)")
    assert j.fires is None and j.why == why


def test_either_rule_stops_and_the_verdict_names_the_first_that_fired():
    both = judge(curve(0.3, 0.3, 0.3), CAL, [-6.0], min_improvement=0.02, target=0.2)
    assert both.stop and both.rule == "improvement" and "; and the expected L_BRDF of every one" in both.why
    assert set(both.as_dict()) == {"stop", "rule", "why", "improvement", "target"}
    target_only = judge(curve(0.3, 0.25), CAL, [-6.0], min_improvement=0.02, target=0.2)
    assert target_only.stop and target_only.rule == "target"
    carry_on = decide(improvement_rule(curve(0.3, 0.25), 0.02), target_rule(None, [], 0))
    assert not carry_on.stop and carry_on.rule is None
    assert carry_on.why == "improvement: needs 3 evaluated rounds, has 2; target: off (no target_lbrdf)"


# --- settings ------------------------------------------------------------------------------------

@pytest.mark.parametrize("settings, message", [
    ({"min_improvement": 1.5}, "setting min_improvement=1.5: the share the test L_BRDF must improve by"),
    ({"min_improvement": -0.1}, "expected a number 0..1"),
    ({"min_improvement": "2%"}, "min_improvement='2%'"),
    ({"target_lbrdf": -0.2}, "setting target_lbrdf=-0.2: the expected L_BRDF below which"),
    ({"target_lbrdf": float("inf")}, "target_lbrdf=inf"),
    ({"target_lbrdf": True}, "target_lbrdf=True"),
    ({"stopping": "yes"}, "setting stopping='yes': whether the campaign stops by its rule, expected true or false"),
])
def test_stopping_settings_that_cannot_work_are_refused_at_create(tmp_path, settings, message):
    cat = init_catalog(str(tmp_path / "c.db"), tmp_path / "c.store")
    with pytest.raises(UmatError, match=re.escape(message)):
        create_campaign(cat, "c", settings=settings)
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Campaign)) == 0


@pytest.mark.parametrize("args, message", [
    (["--target-lbrdf", "-0.2"], "target_lbrdf=-0.2"),
    (["--min-improvement", "2"], "min_improvement=2.0"),
    (["--set", "min_improvement=abc"], "min_improvement='abc'"),
    (["--target-lbrdf", "0.2", "--set", "target_lbrdf=0.3"], "--target-lbrdf 0.2 and --set target_lbrdf=0.3 disagree"),
])
def test_the_cli_refuses_bad_thresholds_before_anything_is_written(catalog, args, message):
    r = cli(catalog, "campaign", "create", "lab", *args)
    assert r.exit_code == 2 and message in r.output, r.output
    with catalog.session() as s:
        assert s.scalar(select(func.count()).select_from(Campaign)) == 0


def test_the_thresholds_are_campaign_settings_and_create_says_the_rule(catalog):
    r = cli(catalog, "campaign", "create", "lab", "--target-lbrdf", "0.2", "--min-improvement", "0.05")
    assert r.exit_code == 0, r.output
    assert "stops when its test L_BRDF improves by less than 5.0% over two rounds, or when every unmeasured " \
           "scan's expected L_BRDF is below 0.2" in r.output
    r = cli(catalog, "campaign", "create", "free", "--set", "stopping=false")
    assert r.exit_code == 0 and "never stops before its last budget" in r.output, r.output
    with catalog.session() as s:
        settings = dict(s.execute(select(Campaign.name, Campaign.settings)).all())
    assert settings["lab"] == {"labels": "catalog", **AT_CREATION, "target_lbrdf": 0.2, "min_improvement": 0.05}
    assert settings["free"] == {"labels": "catalog", **AT_CREATION, "stopping": False}


# --- a campaign that stops by its target -----------------------------------------------------------

@pytest.fixture(scope="module")
def stopped(tmp_path_factory, library, backend) -> Path:
    """A lab whose round 1, calibrated on 4 validation materials, stopped by its target: every
    unmeasured scan's expected L_BRDF is below 1000."""
    folder = tmp_path_factory.mktemp("stopped")
    cat = make_lab(folder, library, backend, settings={"val_min": 4, "target_lbrdf": 1000.0})
    assert cli(cat, "round", "run").exit_code == 0  # the cold start
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")  # round 1 trains, scores, and stops instead of picking
    assert r.exit_code == 0, r.output
    (folder / "round-run.out").write_text(r.output)
    cat.close()
    return folder


def test_a_campaign_stops_by_its_target_and_picks_nothing(stopped, tmp_path, backend):
    cat = clone(stopped, tmp_path, backend)
    assert round_states(cat) == [(0, "cold_start", "done", 25.0), (1, "sigma_brdf", "done", 25.0)]
    assert selections(cat, 1) == []
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        stop, n_scores = r1.metrics["stop"], len(r1.scores)
        events = [e.details for e in s.scalars(select(Event).where(Event.kind == "campaign.stop"))]
    assert stop["stop"] is True and stop["rule"] == "target" and stop["target"]["fires"] is True
    assert stop["target"]["n_scans"] == n_scores == 18 and stop["target"]["max_expected"] < 1000
    assert stop["improvement"] == {"fires": None, "why": "needs 3 evaluated rounds, has 1", "min_improvement": 0.02}
    assert events == [{"round": 1, "budget": 25.0, "rule": "target", "why": stop["why"]}]
    said = (stopped / "round-run.out").read_text()
    assert "round 1: the campaign stops here by its stopping rule: the expected L_BRDF of every one of the 18 " \
           "unmeasured scans is below the target 1000" in said
    assert "campaign lab: round 1 done; stopped by its rule at round 1 (25%)" in said


def test_a_stopped_campaigns_round_run_says_why_and_changes_nothing(stopped, tmp_path, backend):
    cat = clone(stopped, tmp_path, backend)
    before = counts(cat)
    for _ in range(2):
        again = cli(cat, "round", "run")
        assert again.exit_code == 0, again.output
        assert "stopped by its rule at round 1 (25%): the expected L_BRDF of every one of the 18 unmeasured " \
               "scans is below the target 1000" in again.output and "nothing more to do" in again.output
        assert counts(cat) == before
    result = json.loads(cli(cat, "round", "run", "--json").output)
    assert result["finished"] is True and result["stopped"]["rule"] == "target" and result["actions"] == []
    assert counts(cat) == before
    with cat.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) is None


def test_a_stopped_campaign_cannot_be_extended_and_nothing_changes(stopped, tmp_path, backend):
    """`campaign extend` refuses a campaign its rule stopped (its σ says nothing more pays), with
    the round and the reason, leaving the schedule, the round and the report as they were."""
    cat = clone(stopped, tmp_path, backend)
    before, report = counts(cat), (round_folder(cat, 1) / "report.json").read_bytes()
    r = cli(cat, "campaign", "extend", "lab", "--budgets", "50")
    assert r.exit_code == 2, r.output
    assert "campaign lab was stopped by its stopping rule at round 1" in r.output and "make a new campaign" in r.output
    assert counts(cat) == before and (round_folder(cat, 1) / "report.json").read_bytes() == report
    with cat.session() as s:
        camp = s.scalar(select(Campaign))
        assert [float(b) for b in camp.budgets] == [25.0, 50.0, 100.0] and camp.lease_holder is None
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind == "campaign.extend")) == 0
    assert round_states(cat)[-1] == (1, "sigma_brdf", "done", 25.0)


def test_campaign_list_round_status_and_the_report_show_the_stop(stopped, tmp_path, backend):
    cat = clone(stopped, tmp_path, backend)
    table = cli(cat, "campaign", "list").output
    assert " stopped " in table and "lab: stopped by its rule at round 1 (25%): the expected L_BRDF" in table
    (info,) = json.loads(cli(cat, "campaign", "list", "--json").output)
    assert info["stopped"]["rule"] == "target" and info["stopped"]["round"] == 1
    assert "every unmeasured scan's expected L_BRDF is below 1000" in info["stop_rule"]
    st = json.loads(cli(cat, "round", "status", "--json").output)
    assert st["campaign_done"] is True and st["stopped"]["why"] == info["stopped"]["why"]
    assert "stopped by its rule at round 1 (25%)" in cli(cat, "round", "status").output
    report = json.loads((round_folder(cat, 1) / "report.json").read_text())
    html = (round_folder(cat, 1) / "report.html").read_text()
    assert report["stop"]["stop"] is True and "the campaign stopped here by its stopping rule" in report["summary"]
    assert 'id="stop"' in html and "Nothing picked: the campaign stopped at this round" in html


def test_a_run_killed_between_the_stop_and_its_report_writes_the_report_and_nothing_else(stopped, tmp_path,
                                                                                        backend):
    cat = clone(stopped, tmp_path, backend)
    for name in ("report.json", "report.html"):
        (round_folder(cat, 1) / name).unlink()
    before = counts(cat)
    r = cli(cat, "round", "run")
    assert r.exit_code == 0 and "report: " in r.output and "stopped by its rule" in r.output, r.output
    assert counts(cat) == before and (round_folder(cat, 1) / "report.html").is_file()


# --- a campaign that stops by its improvement rule ----------------------------------------------------

@pytest.fixture(scope="module")
def improvement(tmp_path_factory, library, backend) -> Path:
    """A lab of budgets 25/50/75/100 that asks for a 100% improvement over two rounds (so round 3,
    the first with two before it, must stop) and for a target it cannot judge (no calibration)."""
    folder = tmp_path_factory.mktemp("improvement")
    cat = make_lab(folder, library, backend, budgets=(25, 50, 75, 100),
                   settings={"min_improvement": 1.0, "target_lbrdf": 0.2})
    for _ in range(5):
        r = cli(cat, "round", "run")
        assert r.exit_code == 0, r.output
        if "stopped by its rule" in r.output:
            break
        assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    cat.close()
    return folder


@pytest.mark.sqlite_only  # what it checks is the rule over four rounds' metrics; the stop's rows are checked on both backends by the target rule's tests
def test_a_campaign_stops_by_its_improvement_rule_after_three_evaluated_rounds(improvement, tmp_path, backend):
    cat = clone(improvement, tmp_path, backend)
    assert [s[2:] for s in round_states(cat)] == [("done", 25.0), ("done", 25.0), ("done", 50.0), ("done", 75.0)]
    assert {r for r, *_ in selections(cat)} == {0, 1, 2}  # round 3 picked nothing
    with cat.session() as s:
        rounds = {r.index: r.metrics for r in s.scalars(select(Round)) if r.metrics}
    for index, seen in ((1, 1), (2, 2)):  # they carried on, and kept why
        verdict = rounds[index]["stop"]
        assert verdict["stop"] is False and verdict["improvement"]["why"] == f"needs 3 evaluated rounds, has {seen}"
        assert verdict["target"]["fires"] is None
        assert "cannot judge without σ_BRDF read as an expected error: cannot calibrate σ_BRDF: 2 validation " \
               "materials" in verdict["target"]["why"]
    stop = rounds[3]["stop"]
    l1, l3 = rounds[1]["test"]["l_brdf"], rounds[3]["test"]["l_brdf"]
    assert stop["stop"] is True and stop["rule"] == "improvement"
    assert stop["improvement"]["rounds"] == [1, 3] and stop["improvement"]["l_brdf"] == pytest.approx([l1, l3])
    assert stop["improvement"]["improvement"] == pytest.approx(relative_improvement(l1, l3))
    st = json.loads(cli(cat, "round", "status", "--json").output)
    assert st["campaign_done"] is True and st["stopped"]["round"] == 3 and st["stopped"]["budget"] == 75.0


# --- the experiment report ------------------------------------------------------------------------

def _point(seed: int, budget: float, l_brdf: float) -> dict:
    return {"seed": seed, "campaign": f"x-s{seed}", "round": int(budget // 10), "budget": budget, "n_train": 1,
            "train_set": f"{seed}-{budget}", "test": {"l_brdf": l_brdf}, "timings": {},
            "per_material": {"m0": {"l_brdf": l_brdf}}, "report": "../x/round-1/report.html"}


BUDGETS = (10, 20, 40, 60, 80, 100)


def _made_up() -> dict:
    """sigma_brdf: seed 0 flattens out (the rule fires at 80%), seed 1 keeps improving (never);
    random: seed 0 flattens at once (fires at 40%), seed 1 has only reached 20%."""
    from pipelines.comparison import assemble

    curves = {("sigma_brdf", 0): (0.300, 0.280, 0.270, 0.268, 0.267, 0.260),
              ("sigma_brdf", 1): (0.300, 0.270, 0.255, 0.245, 0.235, 0.225),
              ("random", 0): (0.300, 0.299, 0.298, 0.297), ("random", 1): (0.300, 0.290)}
    runs: dict[str, dict[str, list[dict]]] = {}
    for (strategy, seed), values in curves.items():
        runs.setdefault(strategy, {})[str(seed)] = [_point(seed, b, v) for b, v in zip(BUDGETS, values)]
    facts = {f"x-{st}-s{seed}": {"strategy": st, "seed": seed, "budgets": list(BUDGETS), "preset": "tiny",
                                 "steps": 10, "rounds": len(v) + 1, "state": "done", "last_budget": BUDGETS[len(v) - 1],
                                 "cold_start": ["a"], "min_improvement": 0.02, "train_s": 1.0, "evaluate_s": 1.0,
                                 "score_s": 1.0, "select_s": 0.0}
             for (st, seed), v in curves.items()}
    return assemble("x", "sqlite:///x.db", facts, runs, pool=200, test=1, seeds=[0, 1], shared=[])


def test_the_experiment_report_says_where_the_rule_would_have_stopped_each_strategy():
    from pipelines.comparison import render_html

    data = _made_up()
    sigma, random_ = data["stopping"]["sigma_brdf"], data["stopping"]["random"]
    assert (sigma["seeds"]["0"]["fired"], sigma["seeds"]["0"]["budget"]) == (True, 80)
    assert (sigma["seeds"]["1"]["fired"], sigma["seeds"]["1"]["budget"]) == (False, 100)  # measured everything
    assert (sigma["budget"], sigma["materials"], sigma["saved"]) == (90, 180, 10)
    assert sigma["l_brdf"] == pytest.approx((0.267 + 0.225) / 2)
    assert sigma["full_l_brdf"] == pytest.approx((0.260 + 0.225) / 2)
    assert sigma["l_brdf_cost"] == pytest.approx(0.246 / 0.2425 - 1)
    assert random_["seeds"]["1"]["pending"] and random_["known"] == 1 and random_["budget"] == 40
    assert random_["full_l_brdf"] is None and random_["l_brdf_cost"] is None
    html = render_html(data, None)
    table = html[html.index('id="stopping-table"'):]
    table = table[:table.index("</table>")]
    row = table[table.index('data-strategy="sigma_brdf"'):table.index("random")]
    assert "90%" in row and "fired for 1 of 2 seeds" in row and "180 of 200" in row and "+1.4%" in row
    assert "10% of the pool" in row and "0.2425" in row
    seeds = html[html.index('id="stopping-seeds"'):].split("</p>")[0]
    assert "seed 0 at 80% (L_BRDF 0.267)" in seeds and "seed 1 never (L_BRDF 0.225 at 100%)" in seeds
    assert "seed 1 not yet (reached 20%)" in seeds


def test_the_experiment_turns_the_rule_off_for_its_campaigns_and_would_stop_uses_their_threshold():
    """An experiment's campaigns run every budget (stopping false); an older one without the setting
    is the same experiment.  A campaign's own threshold is what the table judges by."""
    from pipelines.experiment import CAMPAIGN_SETTINGS, ExperimentConfig, _have, _wanted

    config = ExperimentConfig(library=Path("lib"), strategies=["sigma_brdf"], budgets=[50, 100], seed=3)
    want = _wanted(config, 10, 3)
    assert want["settings"]["stopping"] is False and CAMPAIGN_SETTINGS == {"stopping": False}
    old = Campaign(name="lib-sigma_brdf", strategy="sigma_brdf", budgets=[50, 100], preset="tiny", steps=10, seed=3,
                   settings={"labels": "campaign", "experiment": want["settings"]["experiment"]})
    assert _have(old, want) == want
    runs = {"sigma_brdf": {"0": [_point(0, b, 0.3) for b in (10, 20, 40, 100)]}}
    facts = {"a": {"strategy": "sigma_brdf", "seed": 0, "budgets": [10, 20, 40, 100], "min_improvement": 0}}
    assert would_stop(runs, facts, pool=100, default=0.02)["sigma_brdf"]["fired"] == 0  # 0: the rule is off
    facts["a"]["min_improvement"] = 0.02
    assert would_stop(runs, facts, pool=100, default=0.02)["sigma_brdf"]["budget"] == 40


def test_an_experiment_carried_on_writes_the_rule_off_into_its_older_campaigns(tmp_path):
    """A campaign of an experiment made before the stopping rule existed would be judged by the
    rule's defaults in its later rounds; carrying the experiment on records `stopping` false in it."""
    from pipelines.experiment import ExperimentConfig, _campaigns, _wanted

    cat = init_catalog(f"sqlite:///{tmp_path / 'x.db'}", tmp_path / "x.store", tmp_path / "x.runs")
    config = ExperimentConfig(library=tmp_path / "lib", strategies=["sigma_brdf"], budgets=[50, 100], seed=3,
                              preset="tiny")
    record = _wanted(config, 10, 3)["settings"]["experiment"]
    create_campaign(cat, config.campaign("sigma_brdf"), strategy="sigma_brdf", budgets=[50, 100], preset="tiny",
                    steps=10, seed=3, labels="campaign", settings={"experiment": record})
    _campaigns(cat, config, 10, log=lambda _: None)
    with cat.session() as s:
        camp = s.scalar(select(Campaign))
        assert camp.settings["stopping"] is False and camp.settings["experiment"] == record
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind == "campaign.settings")) == 1
    _campaigns(cat, config, 10, log=lambda _: None)  # again: nothing more to record
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind == "campaign.settings")) == 1
    cat.close()
