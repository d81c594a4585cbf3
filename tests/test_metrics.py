"""Metrics on hand-computed cases: per-map accuracy, L_BRDF (Eq. 3), the artifact detector, the trivial
predictor and its skill, and how well an uncertainty ranks the error."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from umat_al.errors import BadMaps
from umat_al.metric_names import TABLE2_KEYS
from umat_al.metrics import (ARTIFACT_THRESHOLDS, QUALITY_KEYS, angular_error_deg, artifacts,
                             box_filter, box_side, homogeneity, l1, l_brdf, mutual_information, pearson, ranks,
                             sigma_brdf_quality, skill, sparsification, spearman, stack_means, table2, topk_capture,
                             trivial_maps)
from umat_al.render import GREY_ALBEDO, LIGHT_VIEW_PAIRS, brdf, light_cosine


def stack(h=16, w=16, seed=0, tilt=0.3):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(3, h, w, generator=g) * tilt
    n[2] = 1.0
    n = n / n.norm(dim=0, keepdim=True)
    return torch.cat([n, torch.rand(2, h, w, generator=g) * 0.8 + 0.1])


def test_identical_maps_are_perfect():
    m = stack()
    result = table2(m, m.clone())
    assert tuple(result) == TABLE2_KEYS
    assert result["spec_l1"] == 0.0 and result["rough_l1"] == 0.0 and result["l_brdf"] == 0.0
    assert result["angular_deg"] == pytest.approx(0.0, abs=1e-6)
    assert result["spec_rho"] == pytest.approx(1.0) and result["rough_rho"] == pytest.approx(1.0)


@pytest.mark.parametrize("angle", [30.0, 5.0, 0.01])
def test_known_tilt_gives_known_angle(angle):
    gt = torch.zeros(3, 8, 8)
    gt[2] = 1.0
    t = math.radians(angle)
    pred = torch.zeros(3, 8, 8)
    pred[0], pred[2] = math.sin(t), math.cos(t)
    assert angular_error_deg(gt, pred) == pytest.approx(angle, rel=1e-5)
    assert angular_error_deg(gt, 3.0 * pred) == pytest.approx(angle, rel=1e-5)  # length does not matter


def test_pearson_cases():
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(10, 10, generator=g), torch.rand(10, 10, generator=g)
    assert pearson(a, 2 * a + 1) == pytest.approx(1.0)
    assert pearson(a, -a) == pytest.approx(-1.0)
    assert pearson(a, b) == pytest.approx(float(np.corrcoef(a.flatten(), b.flatten())[0, 1]), abs=1e-12)
    assert pearson(a, torch.full_like(a, 0.4)) == 0.0  # a constant prediction explains nothing
    assert pearson(torch.full_like(a, 0.4), torch.full_like(a, 0.4)) == 1.0


def test_l1_hand_value():
    assert l1(torch.full((4, 4), 0.2), torch.full((4, 4), 0.5)) == pytest.approx(0.3)


def eq3_direct(gt, pred, pairs=LIGHT_VIEW_PAIRS):
    """Eq. (3) straight from the full RGB brdf(), averaging the three (equal) channels."""
    light, view = pairs[:, 0].double(), pairs[:, 1].double()
    f = [brdf(m[None, :3].double(), m[None, 3:4].double(), m[None, 4:5].double(), GREY_ALBEDO, light, view)[0]
         for m in (gt, pred)]
    cos2 = light_cosine(light).square()[:, None, None, None]
    per = (cos2 * (f[0] - f[1]).square()).pow(1 / 3).mean(1).mean(0).sqrt()
    return float(per.mean())


def test_l_brdf_is_eq3():
    gt, pred = stack(seed=0), stack(seed=1)
    value = l_brdf(gt, pred)
    assert value > 0
    assert value == pytest.approx(eq3_direct(gt, pred), rel=1e-4)
    assert l_brdf(gt, pred, rows_per_chunk=3) == pytest.approx(value, rel=1e-6)  # chunking changes nothing
    assert l_brdf(pred, gt) == pytest.approx(value, rel=1e-6)


def test_l_brdf_single_pair_hand_value():
    """Flat normals, l = v = +Z: f differs by F0/(4π)(1/α_gt² − 1/α_pred²); Eq. 3 gives |Δf|^(1/3)."""
    gt, pred = torch.zeros(5, 4, 4), torch.zeros(5, 4, 4)
    gt[2] = pred[2] = 1.0
    gt[3], pred[3] = 0.5, 0.8
    gt[4] = pred[4] = 1.0
    z = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    delta = 0.08 / (4 * math.pi) * (1 / 0.5**4 - 1 / 0.8**4)
    assert l_brdf(gt, pred, pairs=z) == pytest.approx(abs(delta) ** (1 / 3), rel=1e-5)


def test_metrics_reject_mismatched_shapes():
    with pytest.raises(BadMaps, match="shape"):
        table2(stack(16, 16), stack(16, 8))
    with pytest.raises(BadMaps):
        l1(torch.zeros(3, 3), torch.zeros(3, 4))


# --- artifacts ---------------------------------------------------------------------------

def test_box_filter_matches_avg_pool():
    img = torch.rand(20, 17, dtype=torch.float64)
    ref = F.avg_pool2d(img[None, None], 5, stride=1)[0, 0]
    torch.testing.assert_close(box_filter(img, 5), ref)


def test_homogeneity_of_flat_and_of_blocks():
    assert homogeneity(torch.full((32, 32), 0.7), 4) == 0.0
    blocks = torch.zeros(32, 32)
    blocks[:, 16:] = 1.0  # a step: box means differ by up to 1 across it
    assert homogeneity(blocks, 8) > 0.1


def test_mutual_information_cases():
    g = torch.Generator().manual_seed(2)
    a = torch.rand(64, 64, generator=g)
    noise = torch.rand(64, 64, generator=g)
    entropy = math.log(32)  # a uniform image fills all 32 bins about evenly
    assert mutual_information(a, a) == pytest.approx(entropy, rel=0.01)
    assert mutual_information(a, 0.2 + 0.5 * a) == pytest.approx(mutual_information(a, a), rel=1e-3)  # min-max scaled
    assert mutual_information(a, a.sqrt()) > 0.75 * mutual_information(a, a)  # monotone maps keep most of it
    assert mutual_information(a, noise) < 0.15
    assert mutual_information(a, torch.full_like(a, 0.3)) == 0.0


def test_box_side_from_ppi():
    assert box_side(None) == 128  # 0.1275 · 1000 = 127.5 -> 128
    assert box_side(100) == 13
    assert box_side(1) == 1


def weave_scan(size=64):
    """A homogeneous fine texture (period 4 px): the kind of scan whose maps should be homogeneous."""
    y, x = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    grey = 0.5 + 0.3 * torch.sin(2 * math.pi * x / 4) * torch.sin(2 * math.pi * y / 4)
    return grey.expand(3, size, size).clone()


def test_artifact_detector_flags_checkerboard_noise_not_smooth_maps():
    scan = weave_scan()
    side = artifacts(scan, stack(64, 64))["box_side"]
    g = torch.Generator().manual_seed(4)
    cells = torch.rand(64 // side + 1, 64 // side + 1, generator=g)
    blocky = cells.repeat_interleave(side, 0).repeat_interleave(side, 1)[:64, :64]  # noise at the box scale
    checker = stack(64, 64)
    checker[3] = blocky
    checker[4] = 1.0 - blocky
    flagged = artifacts(scan, checker)
    assert flagged["roughness"]["artifact"] and flagged["specular"]["artifact"] and flagged["artifact"]
    smooth = stack(64, 64)
    smooth[3] = 0.3 + 0.4 * scan[0]  # follows the scan
    smooth[4] = 0.8 - 0.5 * scan[0]
    clean = artifacts(scan, smooth)
    assert not clean["roughness"]["artifact"] and not clean["specular"]["artifact"] and not clean["artifact"]
    for name in ("roughness", "specular"):
        assert flagged[name]["e1"] > ARTIFACT_THRESHOLDS[name][0] > clean[name]["e1"]
        assert flagged[name]["e3"] > clean[name]["e3"]


def test_artifact_box_side_is_clamped_on_small_images():
    scan, pred = weave_scan(64), stack(64, 64)
    small = artifacts(scan, pred)
    assert small["box_side_requested"] == 128 and small["box_side"] == 32 and small["box_clamped"]
    assert small["ppi"] == 1000.0
    low = artifacts(scan, pred, ppi=100)
    assert low["box_side"] == 13 and not low["box_clamped"]
    assert set(low["roughness"]) == {"e1", "e2", "e3", "exceeds", "artifact"} and len(low["roughness"]["exceeds"]) == 3


def test_artifacts_accepts_integer_scans_and_rejects_mismatch():
    scan = weave_scan() * torch.linspace(0.6, 1.0, 64)  # a gentle shading gradient across
    as_uint8 = (scan * 255).round().to(torch.uint8)
    a, b = artifacts(as_uint8.float() / 255, stack(64, 64)), artifacts(as_uint8, stack(64, 64))
    assert a["h_scan"] > 0.01 and a["h_scan"] == pytest.approx(b["h_scan"], rel=1e-6)
    assert a["specular"]["exceeds"] == b["specular"]["exceeds"]
    assert a["specular"]["e2"] == pytest.approx(b["specular"]["e2"], rel=1e-6)
    with pytest.raises(BadMaps, match="size"):
        artifacts(scan, stack(32, 32))


# --- the trivial predictor ---------------------------------------------------------------

def test_trivial_maps_are_flat_unit_normals_and_the_constants():
    like = stack(12, 20, seed=3).double()
    flat = trivial_maps(like, 0.4, 0.25)
    assert flat.shape == like.shape and flat.dtype == torch.float64
    torch.testing.assert_close(flat[:3].norm(dim=0), torch.ones(12, 20, dtype=torch.float64))
    assert (flat[:2] == 0).all() and (flat[2] == 1).all()
    assert (flat[3] == 0.4).all() and (flat[4] == 0.25).all()
    assert angular_error_deg(flat[:3], flat[:3]) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(BadMaps, match=r"\(5, H, W\)"):
        trivial_maps(torch.zeros(3, 4, 4), 0.5, 0.5)


def test_trivial_maps_score_zero_against_a_flat_truth():
    truth = trivial_maps(torch.zeros(5, 8, 8), 0.3, 0.6)
    assert table2(truth, trivial_maps(truth, 0.3, 0.6))["l_brdf"] == 0.0
    assert table2(truth, trivial_maps(truth, 0.5, 0.6))["l_brdf"] > 0.0


def test_stack_means_weight_each_stack_equally():
    small, large = torch.zeros(5, 2, 2), torch.zeros(5, 8, 8)
    small[3], small[4], large[3], large[4] = 0.2, 0.9, 0.6, 0.1
    assert stack_means([small, large.numpy()]) == pytest.approx((0.4, 0.5))
    with pytest.raises(BadMaps, match="no map stacks"):
        stack_means([])


@pytest.mark.parametrize("metric, trivial, expected", [
    (0.25, 0.5, 0.5), (0.5, 0.5, 0.0), (0.6, 0.5, -0.2), (0.0, 0.5, 1.0),
    (0.3, 0.0, None), (None, 0.5, None), (0.3, None, None), (float("nan"), 0.5, None)])
def test_skill(metric, trivial, expected):
    assert skill(metric, trivial) == (pytest.approx(expected) if expected is not None else None)


# --- ranking the error -------------------------------------------------------------------

ERRORS = np.array([0.31, 0.12, 0.55, 0.08, 0.27, 0.9, 0.44, 0.19])


def test_ranks_average_ties():
    assert ranks([3.0, 1.0, 3.0, 2.0, 3.0]).tolist() == [4.0, 1.0, 4.0, 2.0, 4.0]
    assert ranks([0.5]).tolist() == [1.0]


def test_spearman_is_one_for_a_monotone_transform_and_matches_scipy():
    from scipy.stats import spearmanr

    assert spearman(ERRORS, np.exp(3 * ERRORS)) == pytest.approx(1.0)
    assert spearman(torch.tensor(ERRORS), -ERRORS) == pytest.approx(-1.0)
    tied = [1.0, 2.0, 2.0, 3.0, 5.0, 5.0, 5.0, 0.0]
    assert spearman(tied, ERRORS) == pytest.approx(spearmanr(tied, ERRORS).statistic, abs=1e-12)
    with pytest.raises(ValueError, match="same length"):
        spearman([1.0, 2.0], [1.0])


def test_a_perfect_ranking_has_zero_ause_and_full_capture():
    curves = sparsification(2 * ERRORS + 1, ERRORS, steps=8)
    assert curves["ause"] == pytest.approx(0.0, abs=1e-12)
    assert curves["sigma"] == pytest.approx(curves["oracle"])
    assert curves["fraction"][0] == 0.0 and curves["fraction"][-1] == pytest.approx(1 - 1 / len(ERRORS))
    assert curves["oracle"][0] == pytest.approx(ERRORS.mean())
    assert curves["oracle"][-1] == pytest.approx(ERRORS.min())  # one item left: the smallest error
    assert all(a >= b for a, b in zip(curves["oracle"], curves["oracle"][1:]))
    assert topk_capture(2 * ERRORS + 1, ERRORS, 3) == 1.0


def test_a_reversed_ranking_is_worse_than_random():
    curves = sparsification(-ERRORS, ERRORS, steps=8)
    assert curves["ause"] > 2 * curves["ause_random"] > 0
    assert curves["sigma"][-1] == pytest.approx(ERRORS.max())
    assert topk_capture(-ERRORS, ERRORS, 2) == 0.0


def test_a_constant_sigma_is_a_random_ranking():
    curves = sparsification(np.zeros(len(ERRORS)), ERRORS, steps=8)
    assert curves["sigma"] == pytest.approx([ERRORS.mean()] * 8)  # ties are removed at their mean error
    assert curves["ause"] == pytest.approx(curves["ause_random"])


def test_ause_random_is_the_area_to_the_flat_mean_curve():
    curves = sparsification(ERRORS, ERRORS, steps=5)
    x, gap = np.array(curves["fraction"]), ERRORS.mean() - np.array(curves["oracle"])
    assert curves["ause_random"] == pytest.approx(float(((gap[1:] + gap[:-1]) / 2 * np.diff(x)).sum()))


def test_topk_capture_counts_the_overlap():
    sigma = np.array([0.9, 0.8, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6])  # top 2: items 0, 1
    err = np.array([0.9, 0.1, 0.8, 0.2, 0.3, 0.4, 0.5, 0.6])  # worst 2: items 0, 2
    assert topk_capture(sigma, err, 2) == 0.5
    with pytest.raises(ValueError, match="k=9"):
        topk_capture(sigma, err, 9)


def test_sigma_brdf_quality_of_rows():
    rows = [{"sigma_brdf": float(np.log(e)), "l_brdf": float(e)} for e in ERRORS]
    rows.append({"sigma_brdf": None, "l_brdf": 0.5})  # unscored: left out
    q = sigma_brdf_quality(rows, steps=6)
    assert set(q) == {*QUALITY_KEYS, "sparsification"}
    assert q["spearman_sigma_lbrdf"] == pytest.approx(1.0) and 0.9 < q["pearson_sigma_lbrdf"] < 1.0
    assert q["ause"] == pytest.approx(0.0, abs=1e-12) and q["ause_random"] > 0
    assert q["topk_k"] == 2 and q["topk_capture"] == 1.0  # round(8 / 4)
    assert len(q["sparsification"]["sigma"]) == 6
    assert sigma_brdf_quality(rows[:1]) == {**dict.fromkeys(QUALITY_KEYS), "sparsification": None}
