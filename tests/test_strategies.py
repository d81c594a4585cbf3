"""Strategies on hand-made score tables: ordering, ties, non-finite scores, names, diversity, family quotas,
density and k-means++ in embedding space, the cold starts."""

import math
from collections import Counter

import numpy as np
import pytest

from umat_al.cold_start import kmeans, typicality
from umat_al.errors import UmatError, UnknownStrategy
from umat_al.strategies import (COLD_START, COLD_STARTS, STRATEGIES, Candidate, TypiclustColdStart,
                                check_campaign_strategy, cold_start_name, get_strategy, ordinal, strategy_class,
                                strategy_parameters, stratified_random)
from umat_al.strategies_batch import apportion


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


# --- strategies for an unequal archive (issue 22) ------------------------------------------------

def emb(code, family="satin", brdf=-3.0, vector=(0.0, 0.0)):
    return Candidate(code, family, sigma_brdf=brdf, embedding=np.asarray(vector, dtype=np.float64))


def unequal_pool():
    """7 satins and 3 jerseys; every jersey more uncertain than every satin."""
    return ([cand(f"S{i}", "satin", brdf=-2.0 - 0.1 * i) for i in range(7)]
            + [cand(f"J{i}", "jersey", brdf=-1.0 - 0.1 * i) for i in range(3)])


def test_largest_remainder_apportions_exactly_ties_to_the_larger_then_by_name_and_passes_on():
    seven_three = {"satin": 7, "jersey": 3}
    # 5 × 7/10 = 3.5 and 5 × 3/10 = 1.5: the tied remainders go to the larger family.
    assert apportion(5, seven_three, seven_three) == {"satin": 4, "jersey": 1}
    assert apportion(4, seven_three, seven_three) == {"satin": 3, "jersey": 1}  # 2.8, 1.2
    # 3 × (6, 2, 2)/10 = 1.8, 0.6, 0.6: satin's 0.8 first, then jersey before rib (equal weights: by name).
    assert apportion(3, {"satin": 6, "rib": 2, "jersey": 2}, {"satin": 6, "rib": 2, "jersey": 2}) == \
        {"satin": 2, "rib": 0, "jersey": 1}
    # a's share of 6 by weight (4.8) exceeds its 2: the 4 left go to b by the same rule.
    assert apportion(6, {"a": 8, "b": 2}, {"a": 2, "b": 10}) == {"a": 2, "b": 4}
    assert apportion(7, {"a": 1, "b": 1, "c": 2}, {"a": 1, "b": 5, "c": 1}) == {"a": 1, "b": 5, "c": 1}


def test_proportional_follows_the_unmeasured_pools_families_not_the_highest_sigma():
    table = unequal_pool()
    plain = Counter(p.family for p in get_strategy("sigma_brdf").select(table, 5))
    picks = get_strategy("sigma_brdf_proportional").select(table, 5)
    assert plain == {"jersey": 3, "satin": 2}
    assert Counter(p.family for p in picks) == {"satin": 4, "jersey": 1}
    # the most uncertain of each family, the batch in σ_BRDF order
    assert [p.code for p in picks] == ["J0", "S0", "S1", "S2", "S3"] and [p.rank for p in picks] == [1, 2, 3, 4, 5]
    assert picks[2].reason == "\u03c3_BRDF \u22122.100, 2nd of satin's quota of 4 (satin is 70% of the unmeasured pool)"
    assert picks[0].reason.endswith("1st of jersey's quota of 1 (jersey is 30% of the unmeasured pool)")
    # what is measured does not change the unmeasured pool's shares
    assert get_strategy("sigma_brdf_proportional").select(table, 5, measured={"jersey": 9},
                                                          family_sizes={"satin": 7, "jersey": 12}) == picks
    assert [p.code for p in get_strategy("sigma_brdf_proportional").rank(table)] == \
        [p.code for p in get_strategy("sigma_brdf").rank(table)]


def test_proportional_on_the_pools_shares_passes_a_full_familys_quota_on():
    # The pool is 20 satins and 10 jerseys, but only 2 satins are left unmeasured.
    table = ([cand(f"S{i}", "satin", brdf=-3.0 - 0.1 * i) for i in range(2)]
             + [cand(f"J{i}", "jersey", brdf=-1.0 - 0.1 * i) for i in range(8)])
    strategy = get_strategy("sigma_brdf_proportional", params={"share": "pool"})
    picks = strategy.select(table, 6, measured={"satin": 18, "jersey": 2}, family_sizes={"satin": 20, "jersey": 10})
    assert Counter(p.family for p in picks) == {"satin": 2, "jersey": 4}  # satin's 4 capped at its 2
    satin = [p for p in picks if p.family == "satin"]
    assert "satin is 67% of the pool; capped at its 2 candidates" in satin[0].reason
    # without the mappings, the pool is the candidates plus what is measured (none given: the candidates)
    assert Counter(p.family for p in strategy.select(table, 5)) == {"satin": 1, "jersey": 4}
    with pytest.raises(UmatError, match="share 'all'"):
        get_strategy("sigma_brdf_proportional", params={"share": "all"})


def test_proportional_puts_a_nan_sigma_last_in_its_familys_quota_and_keeps_a_one_scan_family():
    table = [cand("S0", "satin", brdf=float("nan")), cand("S1", "satin", brdf=-5.0), cand("S2", "satin", brdf=-4.0),
             cand("R0", "rib", brdf=-9.0)]
    picks = get_strategy("sigma_brdf_proportional").select(table, 4)
    assert [p.code for p in picks] == ["S2", "S1", "R0", "S0"]
    assert "\u03c3_BRDF is NaN (not finite), 3rd of satin's quota of 3" in picks[3].reason
    assert [p.code for p in get_strategy("sigma_brdf_proportional").select(table, 1)] == ["S2"]  # 0.75 vs 0.25


def blob(prefix, family, centre, n, brdf=-2.0, step=0.1):
    """`n` candidates around `centre` (one at it, the others on a ring), all with σ_BRDF `brdf`."""
    angles = np.linspace(0, 2 * np.pi, max(n - 1, 1), endpoint=False)
    points = [np.asarray(centre, float)] + [np.asarray(centre, float) + step * np.array([np.cos(a), np.sin(a)])
                                            for a in angles][:n - 1]
    return [emb(f"{prefix}{i}", family, brdf, p) for i, p in enumerate(points)]


def test_density_prefers_a_typical_scan_over_an_outlier_of_equal_sigma():
    table = blob("M", "satin", (1.0, 0.0), 6, brdf=-3.0) + [emb("A", "rib", -2.0, (-4.0, 3.0)),
                                                            emb("B", "satin", -2.0, (1.05, 0.0))]
    assert [p.code for p in get_strategy("sigma_brdf").rank(table)][:2] == ["A", "B"]  # a tie, by code
    picks = get_strategy("sigma_brdf_density").rank(table)
    assert picks[0].code == "B" and "most typical of 8" in picks[0].reason
    assert picks[0].reason.startswith("\u03c3_BRDF \u22122.000 + 1\u00b7log density")
    assert [p.code for p in get_strategy("sigma_brdf_density", params={"beta": 0}).rank(table)] == \
        [p.code for p in get_strategy("sigma_brdf").rank(table)]
    # The score is σ_BRDF + β·log(density), density in (0, 1]: monotone in σ_BRDF, negative or not.
    strategy = get_strategy("sigma_brdf_density", params={"beta": 2.0})
    scores, notes = strategy.scored(table)
    density = np.array([n[1] for n in notes])
    assert np.all((density > 0) & (density <= 1))
    assert np.allclose(scores, [c.sigma_brdf for c in table] + 2.0 * np.log(density))
    with pytest.raises(UmatError, match="beta -1"):
        get_strategy("sigma_brdf_density", params={"beta": -1})


def test_kmeanspp_does_not_spend_a_batch_on_near_duplicates():
    table = [emb("A", brdf=-1.0, vector=(0.0, 0.0)), emb("B", brdf=-1.01, vector=(1e-6, 0.0)),
             emb("C", "rib", brdf=-3.0, vector=(5.0, 5.0)), emb("D", brdf=-1.02, vector=(0.0, 1e-6))]
    assert [p.code for p in get_strategy("sigma_brdf").select(table, 2)] == ["A", "B"]
    for seed in range(20):
        picks = get_strategy("sigma_brdf_kmeanspp", seed=seed).select(table, 2)
        assert [p.code for p in picks] == ["A", "C"], seed
    assert "the first of the \u03c3_BRDF-weighted k-means++ batch" in picks[0].reason
    assert "nearest earlier pick, A" in picks[1].reason and "p = 1" in picks[1].reason


def test_kmeanspp_weights_by_sigma_is_seeded_and_does_not_depend_on_row_order():
    rng = np.random.default_rng(0)
    table = [emb(f"M{i:02d}", "satin", brdf=-1.0 - 0.05 * i, vector=rng.normal(size=4)) for i in range(30)]
    one = [p.code for p in get_strategy("sigma_brdf_kmeanspp", seed=1).select(table, 8)]
    assert one == [p.code for p in get_strategy("sigma_brdf_kmeanspp", seed=1).select(table[::-1], 8)]
    assert one != [p.code for p in get_strategy("sigma_brdf_kmeanspp", seed=2).select(table, 8)]
    assert one[0] == "M00" and len(set(one)) == 8
    # a low temperature follows σ_BRDF; the batch's first k of rank() are select(k)
    cold = get_strategy("sigma_brdf_kmeanspp", seed=1, params={"temperature": 1e-3})
    assert [p.code for p in cold.select(table, 5)] == [f"M{i:02d}" for i in range(5)]
    assert [p.code for p in get_strategy("sigma_brdf_kmeanspp", seed=1).rank(table)][:8] == one
    with pytest.raises(UmatError, match="temperature 0"):
        get_strategy("sigma_brdf_kmeanspp", params={"temperature": 0})


def test_kmeanspp_on_identical_embeddings_and_unscored_candidates():
    table = [emb("A", brdf=-2.0), emb("B", brdf=-1.0), emb("C", brdf=-3.0),
             Candidate("D", "rib"), emb("E", brdf=float("nan"), vector=(7.0, 7.0))]
    picks = get_strategy("sigma_brdf_kmeanspp").rank(table)
    assert [p.code for p in picks] == ["B", "A", "C", "D", "E"]
    assert "every candidate left lies on an earlier pick" in picks[1].reason
    assert "after the 3 scored candidates" in picks[3].reason


@pytest.mark.parametrize("name", ["sigma_brdf_density", "sigma_brdf_kmeanspp"])
@pytest.mark.parametrize("broken", ["none", "nan"])
def test_embedding_strategies_fall_back_to_sigma_order_and_say_why(name, broken):
    good = [emb("A", brdf=-2.0, vector=(0.0, 1.0)), emb("B", brdf=-1.0, vector=(1.0, 0.0))]
    bad = (Candidate("C", "rib", sigma_brdf=-1.5) if broken == "none"
           else emb("C", "rib", brdf=-1.5, vector=(float("nan"), 0.0)))
    picks = get_strategy(name).select([*good, bad], 3)
    assert [p.code for p in picks] == ["B", "C", "A"]
    assert all(f"{name} fell back to \u03c3_BRDF order: 1 of 3 scored candidates have no usable embedding (C"
               in p.reason for p in picks)
    # a table with no embedding at all (a round scored before they were kept) falls back too
    old = get_strategy(name).select(TABLE, 2)
    assert [p.code for p in old] == ["B", "C"] and "3 of 3 scored candidates" in old[0].reason


@pytest.mark.parametrize("name", ["sigma_brdf_proportional", "sigma_brdf_density", "sigma_brdf_kmeanspp",
                                  "cold_start_typiclust"])
def test_new_strategies_refuse_a_batch_larger_than_the_pool_and_repeated_codes(name):
    table = [emb("A", brdf=-1.0), emb("B", "rib", brdf=-2.0, vector=(1.0, 1.0))]
    with pytest.raises(UmatError, match="only 2 unmeasured candidates"):
        get_strategy(name).select(table, 3)
    assert get_strategy(name).select(table, 0) == []
    assert len(get_strategy(name).select(table[:1], 1)) == 1  # a one-scan pool, a one-scan family
    with pytest.raises(UmatError, match="repeated"):
        get_strategy(name).select([table[0], table[0]], 1)


def test_the_new_strategies_are_registered_with_their_parameters():
    assert {"sigma_brdf_proportional", "sigma_brdf_density", "sigma_brdf_kmeanspp"} <= set(STRATEGIES)
    assert strategy_parameters("sigma_brdf_proportional") == ("share",)
    assert strategy_parameters("sigma_brdf_density") == ("beta",)
    assert strategy_parameters("sigma_brdf_kmeanspp") == ("temperature",)
    assert STRATEGIES["sigma_brdf_density"].needs_embeddings and STRATEGIES["sigma_brdf_kmeanspp"].needs_embeddings
    assert not STRATEGIES["sigma_brdf_proportional"].needs_embeddings


# --- the typicality cold start ------------------------------------------------------------------

def test_typiclust_picks_the_most_typical_scan_of_each_cluster_largest_first():
    table = (blob("S", "satin", (0.0, 0.0), 7) + blob("J", "jersey", (10.0, 0.0), 5)
             + blob("R", "rib", (0.0, 10.0), 3) + [emb("L0", "leather", vector=(10.0, 10.0))])
    strategy = get_strategy("cold_start_typiclust", seed=3)
    assert not strategy.uses_model and strategy.needs_embeddings
    picks = strategy.select(table, 4)
    assert [p.code for p in picks] == ["S0", "J0", "R0", "L0"]  # each blob's centre, the biggest blob first
    assert picks[0].reason.startswith("cold start: most typical of cluster 1 of 4 (7 scans, typicality ")
    assert "its only scan" in picks[3].reason and "seed 3" in picks[3].reason
    assert picks == strategy.select(table[::-1], 4)


def test_typiclust_falls_back_to_the_stratified_pick_without_usable_embeddings():
    table = [emb(f"S{i}", "satin", vector=(float(i), 0.0)) for i in range(4)] + [Candidate("J0", "jersey")]
    picks = get_strategy("cold_start_typiclust", seed=2).select(table, 2)
    assert [p.code for p in picks] == [p.code for p in stratified_random(table, 2, seed=2)]
    assert all("typicality cold start fell back: 1 of 5 candidates have no usable embedding (J0)" in p.reason
               for p in picks)


def test_kmeans_is_seeded_and_fills_every_cluster():
    rng = np.random.default_rng(1)
    x = np.vstack([rng.normal(c, 0.1, size=(10, 3)) for c in (0.0, 5.0, 10.0)])
    labels = kmeans(x, 3, seed=0)
    assert sorted(Counter(labels.tolist()).values()) == [10, 10, 10]
    assert all(len(set(labels[i:i + 10].tolist())) == 1 for i in (0, 10, 20))
    assert np.array_equal(labels, kmeans(x, 3, seed=0))
    same = kmeans(np.zeros((4, 2)), 3, seed=0)  # fewer distinct points than clusters: none left empty
    assert set(same.tolist()) == {0, 1, 2}
    typ, used = typicality(np.array([[0.0], [1.0], [3.0]]), 20)
    assert used == 2 and np.allclose(typ, [1 / 2.0, 1 / 1.5, 1 / 2.5])


def test_a_campaign_chooses_its_cold_start_by_setting():
    assert COLD_STARTS == {"stratified": strategy_class(COLD_START), "typiclust": TypiclustColdStart}
    assert cold_start_name("stratified") == COLD_START and cold_start_name("typiclust") == "cold_start_typiclust"
    with pytest.raises(UmatError, match="cold_start='kmeans'"):
        cold_start_name("kmeans")
    with pytest.raises(UnknownStrategy, match="round 0's pick"):
        check_campaign_strategy("cold_start_typiclust")
