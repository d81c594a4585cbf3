"""Campaigns: creating (and refusing) them, listing them, the pool they see, and the lease."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from catalog.models import Campaign, Event, Family, Material, Measurement, Round, Scan, Selection
from pipelines import lease as leases
from pipelines.campaigns import (BadSchedule, UnknownCampaign, check_budgets, create_campaign, get_campaign, pool,
                                 target_count)
from umat_al.cli import app
from umat_al.errors import UnknownStrategy

runner = CliRunner()


def cli(catalog, *args):
    return runner.invoke(app, [*args, "--db", catalog.url.removeprefix("sqlite:///"),
                               "--store", str(catalog.store.root)], catch_exceptions=False)


def n_campaigns(catalog) -> int:
    with catalog.session() as s:
        return s.scalar(select(func.count()).select_from(Campaign))


def test_create_with_defaults_is_the_papers_schedule(catalog):
    r = cli(catalog, "campaign", "create", "lab")
    assert r.exit_code == 0, r.output
    assert "campaign lab: sigma_brdf, budgets 10,20,40,60,80,100%" in r.output
    with catalog.session() as s:
        c = s.scalar(select(Campaign))
        assert (c.name, c.strategy, c.budgets, c.warm_start, c.seed) == \
               ("lab", "sigma_brdf", [10, 20, 40, 60, 80, 100], False, 0)
        assert s.scalar(select(Event).where(Event.kind == "campaign.create")).subject == "lab"


def test_create_with_every_option(catalog):
    r = cli(catalog, "campaign", "create", "exp", "--strategy", "random", "--budgets", "25,50,100", "--preset",
            "tiny", "--steps", "20", "--seed", "7", "--warm-start", "--labels", "campaign",
            "--set", "samples=4", "--set", "train.batch=2")
    assert r.exit_code == 0, r.output
    with catalog.session() as s:
        c = s.scalar(select(Campaign))
    assert (c.strategy, c.budgets, c.preset, c.steps, c.seed, c.warm_start) == \
           ("random", [25, 50, 100], "tiny", 20, 7, True)
    assert c.settings == {"labels": "campaign", "samples": 4, "train": {"batch": 2}, "tile": 256, "overlap": 32,
                          "maps_tile": 0, "maps_overlap": 0}


def test_a_campaign_keeps_the_tiles_of_its_creation(catalog, monkeypatch):
    """How a campaign's rounds predict is recorded when it is made: a later change of the default
    cannot change a running campaign; one made before it was recorded keeps DEFAULTS' tiles."""
    from pipelines import campaigns, recipe

    assert cli(catalog, "campaign", "create", "now").exit_code == 0
    assert cli(catalog, "campaign", "create", "mine", "--set", "tile=128").exit_code == 0
    monkeypatch.setattr(campaigns, "AT_CREATION", {"tile": 32, "overlap": 8})  # the default changes later
    with catalog.session() as s:
        now, mine = (s.scalar(select(Campaign).where(Campaign.name == n)) for n in ("now", "mine"))
        old = Campaign(name="old", settings={"labels": "catalog"})  # made before tiles were recorded
        assert [recipe.setting(c, "tile") for c in (now, mine, old)] == [256, 128, recipe.DEFAULTS["tile"]]
        assert [recipe.setting(c, "overlap") for c in (now, mine, old)] == [32, 32, recipe.DEFAULTS["overlap"]]


@pytest.mark.parametrize("budgets, message", [
    ("10,20,20,40", "not strictly increasing (20 then 20)"),
    ("40,20", "not strictly increasing (40 then 20)"),
    ("0,50,100", "outside (0, 100]"),
    ("10,120", "outside (0, 100]"),
    ("10,abc", "comma-separated percentages"),
    ("", "empty"),
])
def test_bad_budget_schedules_are_refused(catalog, budgets, message):
    r = cli(catalog, "campaign", "create", "lab", "--budgets", budgets)
    assert r.exit_code == 2
    assert message in r.output
    assert n_campaigns(catalog) == 0


def test_unknown_strategy_lists_the_known_ones(catalog):
    r = cli(catalog, "campaign", "create", "lab", "--strategy", "uncertainty")
    assert r.exit_code == 2
    assert "unknown strategy 'uncertainty'" in r.output and "sigma_brdf_diverse" in r.output
    assert n_campaigns(catalog) == 0
    with pytest.raises(UnknownStrategy):
        create_campaign(catalog, "lab", strategy="nope")
    with pytest.raises(UnknownStrategy, match="round 0's pick"):
        create_campaign(catalog, "lab", strategy="cold_start")
    assert n_campaigns(catalog) == 0


@pytest.mark.parametrize("args, message", [
    (["--preset", "huge"], "unknown model preset 'huge'"),
    (["--steps", "0"], "at least 1 step"),
    (["--labels", "mine"], "labels 'mine'"),
    (["--set", "colour=red"], "unknown setting"),
    (["--set", 'train.generator={"decoder_drop":1.5}'], "decoder_drop=1.5"),
])
def test_other_bad_settings_are_refused(catalog, args, message):
    r = cli(catalog, "campaign", "create", "lab", *args)
    assert r.exit_code == 2 and message in r.output
    assert n_campaigns(catalog) == 0


def test_a_name_is_used_once(catalog):
    assert cli(catalog, "campaign", "create", "lab").exit_code == 0
    r = cli(catalog, "campaign", "create", "lab", "--strategy", "random")
    assert r.exit_code == 3 and "already exists" in r.output
    with catalog.session() as s:
        assert s.scalar(select(Campaign.strategy)) == "sigma_brdf"


def test_list_shows_state_round_and_budget(catalog):
    assert "no campaigns yet" in cli(catalog, "campaign", "list").output
    create_campaign(catalog, "b", strategy="random", budgets=[50, 100], preset="tiny", steps=5)
    create_campaign(catalog, "a", preset="tiny", steps=5)
    with catalog.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == "a"))
        s.add(Round(campaign_id=camp.id, index=0, budget=10, strategy="sigma_brdf", state="scoring",
                    metrics={"n_train": 3, "test": {"l_brdf": 0.25, "angular_deg": 12.5}}))
    rows = json.loads(cli(catalog, "campaign", "list", "--json").output)
    assert [r["name"] for r in rows] == ["a", "b"]
    assert (rows[0]["state"], rows[0]["round"], rows[0]["budget"]) == ("scoring", 0, 10)
    assert rows[0]["last_metrics"]["l_brdf"] == 0.25
    assert (rows[1]["state"], rows[1]["round"], rows[1]["last_metrics"]) == ("new", None, None)
    table = cli(catalog, "campaign", "list").output
    assert "scoring" in table and "0.25" in table


def test_list_never_cuts_names_short_on_a_narrow_terminal(catalog):
    create_campaign(catalog, "experiment-2026-sigma_brdf_diverse", strategy="sigma_brdf_diverse", preset="tiny",
                    steps=5)
    table = cli(catalog, "campaign", "list").output  # the test runner's terminal is 80 columns
    assert "experiment-2026-sigma_brdf_diverse" in table and " sigma_brdf_diverse " in table
    assert "…" not in table


def test_get_campaign_needs_a_name_only_when_there_are_several(catalog):
    with catalog.session() as s:
        with pytest.raises(UnknownCampaign, match="campaign create"):
            get_campaign(s, None)
    create_campaign(catalog, "one", preset="tiny", steps=5)
    with catalog.session() as s:
        assert get_campaign(s, None).name == "one"
    create_campaign(catalog, "two", preset="tiny", steps=5)
    with catalog.session() as s:
        with pytest.raises(UnknownCampaign, match="--campaign"):
            get_campaign(s, None)
        with pytest.raises(UnknownCampaign, match="one, two"):
            get_campaign(s, "three")


def test_check_budgets_and_target_count():
    assert check_budgets((10, 20, 100)) == [10.0, 20.0, 100.0]
    with pytest.raises(BadSchedule):
        check_budgets([50, 50])
    assert [target_count(b, 26) for b in (10, 20, 25, 50, 100)] == [3, 6, 7, 13, 26]
    assert target_count(10, 0) == 0


# --- the pool a campaign sees ------------------------------------------------------------------

def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def add_material(s, code, family, *, split="pool", measured=False):
    fam = s.scalar(select(Family).where(Family.name == family))
    m = Material(code=code, family_id=fam.id, split=split)
    s.add(m)
    s.flush()
    s.add(Scan(material_id=m.id, sha256=_sha(code), filename=f"{code}.tif", width=8, height=8, channels=3,
               bit_depth=16, color_space="linear"))
    if measured:
        s.add(Measurement(material_id=m.id, normals_sha256=_sha(code + "m"), roughness_sha256=_sha(code + "m"),
                          specular_sha256=_sha(code + "m"), filename=f"{code}.exr", width=8, height=8))
    return m


@pytest.mark.parametrize("labels", ["catalog", "campaign"])
def test_pool_excludes_the_test_split_and_counts_labels_by_mode(catalog, labels):
    with catalog.session() as s:
        a = add_material(s, "A", "satin", measured=True)
        b = add_material(s, "B", "satin", measured=True)
        c = add_material(s, "C", "jersey")
        add_material(s, "T", "jersey", split="test", measured=True)
    camp = create_campaign(catalog, "lab", preset="tiny", steps=5, labels=labels)
    with catalog.session() as s:
        r = Round(campaign_id=camp.id, index=0, budget=10, strategy="cold_start", state="awaiting_labels")
        s.add(r)
        s.flush()
        s.add(Selection(round_id=r.id, material_id=b.id, rank=1, score=0.0, status="requested"))
        s.add(Selection(round_id=r.id, material_id=c.id, rank=2, score=0.0, status="skipped"))
    with catalog.session() as s:
        p = pool(s, s.get(Campaign, camp.id))
    assert set(p.code.values()) == {"A", "B", "C"}
    # B was requested by this campaign and is measured: labelled in both modes; A only from the catalog.
    assert {p.code[i] for i in p.labeled} == ({"A", "B"} if labels == "catalog" else {"B"})
    assert {p.code[i] for i in p.skipped} == {"C"}
    assert {p.code[i] for i in p.candidates()} == (set() if labels == "catalog" else {"A"})
    assert a.id in p.family


# --- the lease -----------------------------------------------------------------------------------

def test_second_holder_is_refused_with_who_and_until_when(catalog):
    create_campaign(catalog, "lab", preset="tiny", steps=5)
    first = leases.acquire(catalog, "lab", holder="hostA:1", seconds=60)
    with pytest.raises(leases.CampaignBusy) as e:
        leases.acquire(catalog, "lab", holder="hostB:2", seconds=60)
    assert e.value.exit_code == leases.EXIT_BUSY == 75
    msg = str(e.value)
    assert msg.startswith("campaign lab busy, held by hostA:1 since ") and "(expires " in msg
    first.release()
    again = leases.acquire(catalog, "lab", holder="hostB:2", seconds=60)
    assert again.previous is None
    again.release()
    with catalog.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) is None


def test_an_expired_lease_is_taken_over(catalog):
    create_campaign(catalog, "lab", preset="tiny", steps=5)
    old = leases.acquire(catalog, "lab", holder="crashed-host:99", seconds=60)
    with catalog.session() as s:
        s.scalar(select(Campaign)).lease_expires_at = datetime.now(timezone.utc) - timedelta(seconds=1)
    new = leases.acquire(catalog, "lab", holder="hostB:2", seconds=60)
    assert new.previous == "crashed-host:99"
    with pytest.raises(leases.LeaseLost):
        old.renew()  # the old holder, should it come back, finds out before writing anything
    with catalog.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) == "hostB:2"
    new.release()


def test_a_dead_local_holder_is_taken_over_at_once(catalog):
    create_campaign(catalog, "lab", preset="tiny", steps=5)
    proc = subprocess.run([sys.executable, "-c", "from pipelines.lease import this_holder; print(this_holder())"],
                          capture_output=True, text=True, check=True)
    dead = proc.stdout.strip()  # what it recorded as it took a lease, and then it exited
    leases.acquire(catalog, "lab", holder=dead, seconds=3600)
    new = leases.acquire(catalog, "lab", holder="me:1", seconds=60)
    assert new.previous == leases.holder_name(dead) == dead.split("/")[0]
    new.release()


def test_renewal_moves_the_expiry_forward(catalog):
    create_campaign(catalog, "lab", preset="tiny", steps=5)
    held = leases.acquire(catalog, "lab", holder="me:1", seconds=60)
    first = held.expires
    held.renew()
    with catalog.session() as s:
        stored = s.scalar(select(Campaign.lease_expires_at))
    assert stored >= first and held.expires >= first
    held.release()


def test_work_fenced_by_a_lost_lease_is_rolled_back(catalog):
    camp = create_campaign(catalog, "lab", preset="tiny", steps=5)
    old = leases.acquire(catalog, "lab", holder="hostA:1", seconds=60)
    with catalog.session() as s:
        s.scalar(select(Campaign)).lease_expires_at = datetime.now(timezone.utc) - timedelta(seconds=1)
    new = leases.acquire(catalog, "lab", holder="hostB:2", seconds=60)
    with pytest.raises(leases.LeaseLost, match="lost its lease"):
        with catalog.transaction(actor=old.holder) as tx:
            tx.session.add(Round(campaign_id=camp.id, index=0, budget=10, strategy="sigma_brdf"))
            old.fence(tx.session)
    with catalog.session() as s:
        assert s.scalar(select(func.count()).select_from(Round)) == 0
    with catalog.transaction(actor=new.holder) as tx:  # the holder's own work goes through
        new.fence(tx.session)
        tx.session.add(Round(campaign_id=camp.id, index=0, budget=10, strategy="sigma_brdf"))
    with catalog.session() as s:
        assert s.scalar(select(func.count()).select_from(Round)) == 1
    new.release()
