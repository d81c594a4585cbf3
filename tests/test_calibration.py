"""σ_BRDF as an expected error (umat_al.calibration): monotone, honest intervals, refusals."""

import numpy as np
import pytest

from umat_al.calibration import (MAX_EXPLAINED, MIN_MATERIALS, CannotCalibrate, Calibration, describe, fit,
                                 reliability)


def synthetic(n, *, b=0.8, a=1.0, s=0.15, seed=0):
    """σ_BRDF (a log, Eq. 2) and L_BRDF with log L = a + b σ + N(0, s²)."""
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(-4, -2, n)
    return sigma, np.exp(a + b * sigma + rng.normal(0, s, n))


def test_fit_recovers_a_log_linear_relation():
    cal = fit(*synthetic(400))
    assert cal.b == pytest.approx(0.8, abs=0.05) and cal.a == pytest.approx(1.0, abs=0.2)
    assert cal.s == pytest.approx(0.15, rel=0.15) and cal.dof == 398


def test_the_interval_covers_its_level_on_new_materials():
    """Over many rounds of 8 validation materials each, 80% of new materials fall inside (a
    normal quantile without the t and the leverage would cover ~70%)."""
    sigma, l_brdf = synthetic(2000, s=0.3, seed=2)  # σ explains ~70%: the floor of the scale rarely binds
    covered = [reliability(fit(*synthetic(8, s=0.3, seed=100 + r)), sigma, l_brdf)["coverage"] for r in range(200)]
    assert np.mean(covered) == pytest.approx(0.8, abs=0.02)
    rel = reliability(fit(*synthetic(4000, s=0.3, seed=1)), sigma, l_brdf)
    assert rel["calibration_error"] < 0.01 and len(rel["bins"]) == 4 and rel["n"] == 2000


def test_a_miscalibrated_map_shows_in_coverage_and_error():
    sigma, l_brdf = synthetic(500, seed=3)
    cal = fit(sigma, l_brdf * 2.0)  # fitted where errors were twice as large
    rel = reliability(cal, sigma, l_brdf)
    assert rel["coverage"] < 0.3 and rel["calibration_error"] > 0.02


def test_recalibration_is_monotone_and_keeps_the_ranking():
    cal = fit(*synthetic(30, seed=4))
    sigma = np.sort(np.random.default_rng(5).uniform(-6, 0, 200))
    expected = cal.expected(sigma)
    low, high = cal.interval(sigma)
    assert np.all(np.diff(expected) > 0)
    assert list(np.argsort(-expected, kind="stable")) == list(np.argsort(-sigma, kind="stable"))
    assert np.all(low < expected) and np.all(expected < high)


def test_a_reversed_relation_becomes_a_constant_not_a_reversal():
    sigma, l_brdf = synthetic(40, b=-0.7, seed=6)
    cal = fit(sigma, l_brdf)
    assert cal.b == 0 and cal.dof == 39
    expected = cal.expected(np.sort(sigma))
    assert np.allclose(expected, expected[0])  # ties: the worklist's σ order stands


def test_too_few_materials_cannot_calibrate_and_says_why():
    sigma, l_brdf = synthetic(MIN_MATERIALS - 1)
    with pytest.raises(CannotCalibrate, match=f"{MIN_MATERIALS - 1} validation materials .* at least {MIN_MATERIALS}"):
        fit(sigma, l_brdf)
    with pytest.raises(CannotCalibrate):  # a missing σ or L does not count
        fit([-3.0, -2.9, float("nan"), -2.7, -2.6], [0.2, 0.2, 0.3, float("nan"), 0.3])


def test_validation_materials_on_a_line_do_not_make_the_interval_vanish():
    """The demo's 10% round: 4 validation materials on a line within 0.1% (numbers from it)."""
    sigma = [-2.9496, -2.9345, -2.9520, -2.9564]
    l_brdf = [0.2248, 0.2751, 0.2175, 0.2046]
    cal = fit(sigma, l_brdf)
    spread = float(np.std(np.log(l_brdf), ddof=1))
    assert cal.b > 0 and cal.s == pytest.approx(np.sqrt(1 - MAX_EXPLAINED) * spread)
    low, high = cal.interval(-2.95)
    assert high / low > 1.15  # the raw residual scale (0.0012) gave 1.005


def test_fewer_materials_give_wider_intervals():
    sigma, l_brdf = synthetic(200, seed=7)
    few, many = fit(sigma[:5], l_brdf[:5]), fit(sigma, l_brdf)
    width = lambda cal: np.subtract(*cal.interval(0.05)[::-1])  # noqa: E731
    assert width(few) > width(many)


def test_round_trips_through_a_dict_and_reads_as_a_sentence():
    cal = fit(*synthetic(10, seed=8))
    again = Calibration.from_dict(cal.as_dict())
    assert again == cal
    text = describe(again, -3.0)
    assert text.startswith("expected L_BRDF ") and "80% interval " in text


def test_reliability_of_no_materials_says_nothing():
    rel = reliability(fit(*synthetic(10)), [], [])
    assert rel["n"] == 0 and rel["coverage"] is None and rel["bins"] == []
