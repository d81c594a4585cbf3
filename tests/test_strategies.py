"""Strategies on hand-made score tables: ordering, ties, non-finite scores, names, diversity."""

import math
from collections import Counter

import numpy as np
import pytest

from umat_al.errors import UmatError, UnknownStrategy
from umat_al.strategies import (COLD_START, STRATEGIES, Candidate, check_campaign_strategy, get_strategy, ordinal,
                                strategy_parameters, stratified_random)


def cand(code, family="satin", brdf=-3.0, normals=0.1, rough=0.1, spec=0.1):
    return Candidate(code, family, sigma_brdf=brdf, sigma={"normals": normals, "roughness": rough, "specular": spec})


TABLE = [cand("A", brdf=-3.0, normals=0.5, rough=0.01, spec=0.2),
         cand("B", brdf=-1.0, normals=0.1, rough=0.30, spec=0.1),
         cand("C", brdf=-2.0, normals=0.3, rough=0.20, spec=0.4)]


@pytest.mark.parametrize("name, expected", [
    ("sigma_brdf", ["B", "C", "A"]),
    ("sigma_normals", ["A", "C", "B"]),
    ("sigma_rough", ["B", "C", "A"]),
    ("sigma_spec", ["C", "A", "B"]),
])
def test_uncertainty_strategies_order_highest_first(name, expected):
    picks = get_strategy(name).rank(TABLE)
    assert [p.code for p in picks] == expected
    assert [p.rank for p in picks] == [1, 2, 3]


def test_ordering_does_not_depend_on_row_order():
    for name in STRATEGIES:
        a = [p.code for p in get_strategy(name, seed=4).rank(TABLE)]
        b = [p.code for p in get_strategy(name, seed=4).rank(TABLE[::-1])]
        assert a == b, name


def test_reason_names_score_and_place():
    picks = get_strategy("sigma_brdf").rank(TABLE)
    assert picks[0].reason == "\u03c3_BRDF \u22121.000, 1st highest of 3 unmeasured"
    assert picks[1].reason.startswith("\u03c3_BRDF \u22122.000, 2nd highest of 3")
    assert picks[0].score == -1.0


def test_reasons_tell_close_scores_apart():
    close = [cand("A", brdf=-2.7912), cand("B", brdf=-2.7941), cand("C", brdf=0.000123)]
    reasons = [p.reason for p in get_strategy("sigma_brdf").rank(close)]
    assert reasons[0].startswith("\u03c3_BRDF 0.0001230,") and reasons[1].startswith("\u03c3_BRDF \u22122.791,")
    assert reasons[2].startswith("\u03c3_BRDF \u22122.794,")


def test_ties_go_by_code_and_say_so():
    table = [cand("Z", brdf=-1.0), cand("M", brdf=-1.0), cand("Q", brdf=-5.0)]
    picks = get_strategy("sigma_brdf").rank(table)
    assert [p.code for p in picks] == ["M", "Z", "Q"]
    assert "tied with 1 other" in picks[0].reason
    assert "tied" not in picks[2].reason


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_scores_go_last(bad):
    table = [cand("A", brdf=bad), cand("B", brdf=-4.0), cand("C", brdf=-2.0)]
    picks = get_strategy("sigma_brdf").rank(table)
    assert [p.code for p in picks] == ["C", "B", "A"]
    assert "not finite" in picks[2].reason and "after the 2 scored" in picks[2].reason


def test_select_takes_the_top_k_and_refuses_too_many():
    s = get_strategy("sigma_brdf")
    assert [p.code for p in s.select(TABLE, 2)] == ["B", "C"]
    assert s.select(TABLE, 0) == []
    with pytest.raises(UmatError, match="only 3 unmeasured"):
        s.select(TABLE, 4)


def test_duplicate_codes_are_refused():
    with pytest.raises(UmatError, match="repeated"):
        get_strategy("random").rank([cand("A"), cand("A")])


def test_random_is_seeded():
    table = [cand(f"M{i:02d}") for i in range(30)]
    one = [p.code for p in get_strategy("random", seed=1).rank(table)]
    assert one == [p.code for p in get_strategy("random", seed=1).rank(table)]
    assert one != [p.code for p in get_strategy("random", seed=2).rank(table)]
    assert sorted(one) == sorted(c.code for c in table)
    assert "seed 1" in get_strategy("random", seed=1).rank(table)[0].reason


def test_unknown_strategy_lists_the_known_ones():
    with pytest.raises(UnknownStrategy) as e:
        get_strategy("sigma_bdrf")
    for name in ("sigma_brdf", "random", "sigma_normals", "sigma_rough", "sigma_spec", "sigma_brdf_diverse"):
        assert name in str(e.value)


def test_diverse_spreads_a_batch_over_families():
    # satin tops the table, but only a little above jersey and leather (rib is far below).
    table = ([cand(f"S{i}", "satin", brdf=-1.0 - 0.01 * i) for i in range(6)]
             + [cand(f"J{i}", "jersey", brdf=-1.1 - 0.01 * i) for i in range(3)]
             + [cand(f"L{i}", "leather", brdf=-1.2 - 0.01 * i) for i in range(3)]
             + [cand(f"R{i}", "rib", brdf=-5.0 - 0.01 * i) for i in range(6)])
    plain = Counter(p.family for p in get_strategy("sigma_brdf").select(table, 4))
    diverse = get_strategy("sigma_brdf_diverse").select(table, 4)
    assert plain == {"satin": 4}
    assert set(Counter(p.family for p in diverse)) == {"satin", "jersey", "leather"}
    assert diverse[0].code == "S0" and "most uncertain satin" in diverse[0].reason


def test_diverse_keeps_picking_a_family_that_stands_far_above():
    table = ([cand(f"S{i}", "satin", brdf=10.0 - 0.01 * i) for i in range(3)]
             + [cand(f"J{i}", "jersey", brdf=-1.0 - 0.01 * i) for i in range(3)])
    picks = get_strategy("sigma_brdf_diverse").select(table, 2)
    assert [p.family for p in picks] == ["satin", "satin"]
    assert "2nd satin" in picks[1].reason


def test_a_strategy_takes_its_parameters_from_a_campaign_and_refuses_others():
    table = ([cand(f"S{i}", "satin", brdf=-1.0 - 0.01 * i) for i in range(6)]
             + [cand(f"J{i}", "jersey", brdf=-1.1 - 0.01 * i) for i in range(3)])
    gentle = get_strategy("sigma_brdf_diverse", params={"penalty": 0.0}).select(table, 3)
    assert [p.family for p in gentle] == ["satin"] * 3  # no penalty: plain σ_BRDF order
    assert strategy_parameters("sigma_brdf_diverse") == ("penalty",) and strategy_parameters("random") == ()
    with pytest.raises(UmatError, match="takes no parameter 'penalty'; it takes: none"):
        get_strategy("sigma_brdf", params={"penalty": 1.0})
    with pytest.raises(UmatError, match="bad parameters"):
        get_strategy("sigma_brdf_diverse", params={"penalty": "much"})


def test_diverse_keeps_nothing_between_calls():
    """Its reasons come with its scores, not from the last table it scored."""
    a = [cand("S0", "satin", brdf=-1.0), cand("S1", "satin", brdf=-1.01), cand("J0", "jersey", brdf=-1.5)]
    b = [cand("X0", "rib", brdf=-2.0)]
    strategy = get_strategy("sigma_brdf_diverse")
    first = strategy.rank(a)
    assert [p.code for p in first] == ["S0", "S1", "J0"] and "2nd satin" in first[1].reason
    scores, notes = strategy.scored(a)
    strategy.compute_score(b)  # another table in between
    assert strategy.explain(a[1], scores[1], 2, 3, notes[1]) == first[1].reason
    assert strategy.rank(a) == first


def test_diverse_handles_nan():
    table = [cand("A", "satin", brdf=float("nan")), cand("B", "satin", brdf=-1.0), cand("C", "rib", brdf=-2.0)]
    assert [p.code for p in get_strategy("sigma_brdf_diverse").rank(table)] == ["B", "C", "A"]


def test_stratified_random_spreads_over_families_and_counts_measured():
    table = [cand(f"{f[:2]}{i}", f) for f in ("satin", "jersey", "rib", "leather") for i in range(5)]
    picks = stratified_random(table, 8, seed=3)
    assert Counter(p.family for p in picks) == {"satin": 2, "jersey": 2, "rib": 2, "leather": 2}
    assert [p.rank for p in picks] == list(range(1, 9))
    assert picks == stratified_random(list(reversed(table)), 8, seed=3)
    assert picks != stratified_random(table, 8, seed=4)
    # satin already has 2 measured: the 4 picks go elsewhere first.
    later = stratified_random(table, 3, seed=3, have={"satin": 2})
    assert "satin" not in {p.family for p in later}
    assert all("cold start" in p.reason for p in later)
    with pytest.raises(UmatError):
        stratified_random(table, 21, seed=0)


def test_the_cold_start_is_a_strategy_that_spreads_unscored_picks_over_families():
    table = [Candidate(f"{f[:2]}{i}", f) for f in ("satin", "jersey", "rib") for i in range(6)]
    cold = get_strategy(COLD_START, seed=3)
    assert not cold.uses_model and all(STRATEGIES[name].uses_model for name in STRATEGIES)
    # The pool around the table: satin has 3 of its 9 measured already, so the first picks go elsewhere.
    picks = cold.select(table, 4, measured={"satin": 3}, family_sizes={"satin": 9, "jersey": 6, "rib": 6})
    assert picks == stratified_random(table, 4, seed=3, have={"satin": 3}, sizes={"satin": 9, "jersey": 6, "rib": 6})
    assert Counter(p.family for p in picks) == {"jersey": 2, "rib": 2}
    assert [p.code for p in cold.rank(table)] == [p.code for p in stratified_random(table, len(table), seed=3)]
    with pytest.raises(UmatError, match="only 18 unmeasured"):
        cold.select(table, 19)
    # The other strategies take the same call and rank the table alone.
    scored = [cand("A", "satin", brdf=-1.0), cand("B", "rib", brdf=-2.0)]
    assert get_strategy("sigma_brdf").select(scored, 1, measured={"satin": 5}) == get_strategy("sigma_brdf").select(scored, 1)


def test_a_campaign_cannot_rank_by_the_cold_start():
    assert COLD_START not in STRATEGIES and check_campaign_strategy("random") == "random"
    with pytest.raises(UnknownStrategy, match="round 0's pick"):
        check_campaign_strategy(COLD_START)


@pytest.mark.parametrize("n, text", [(1, "1st"), (2, "2nd"), (3, "3rd"), (4, "4th"), (11, "11th"),
                                     (12, "12th"), (13, "13th"), (21, "21st"), (112, "112th")])
def test_ordinal(n, text):
    assert ordinal(n) == text


def test_scores_are_reported_as_given():
    picks = get_strategy("sigma_spec").rank(TABLE)
    assert [p.score for p in picks] == [0.4, 0.2, 0.1]
    assert all(math.isfinite(p.score) for p in picks)
    assert np.isclose(get_strategy("sigma_brdf_diverse").rank(TABLE)[0].score, -1.0)
