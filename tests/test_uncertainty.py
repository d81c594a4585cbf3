"""MC Dropout on the heads and the σ it measures: Eq. (2) against a direct evaluation, floors,
growth with the dropout rate, equivalence with the naive sampler, the pixel-subset estimator."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from umat_al.model import build_generator
from umat_al.render import LIGHT_VIEW_PAIRS, brdf_grey, light_cosine
from umat_al.uncertainty import (EPS, McPrediction, gather_pixels, mc_predict, mc_predict_naive, sigma_brdf,
                                 sigma_maps, stratified_pixels)


class TinySampler(nn.Module):
    """trunk: two 3×3 convs (deterministic), one feature map per head; heads: pixel-wise MLPs with
    dropout iff sample.  `spatial_heads=True` breaks the pixel-wise contract (a 3×3 conv in a head)."""

    def __init__(self, *, p: float = 0.2, width: int = 8, spatial_heads: bool = False, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.p = p
        self.body = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.SiLU(), nn.Conv2d(width, 3 * width, 3, padding=1))
        k = 3 if spatial_heads else 1
        self.hidden = nn.ModuleList(nn.Conv2d(width, 16, k, padding=k // 2) for _ in range(3))
        self.out = nn.ModuleList(nn.Conv2d(16, c, 1) for c in (3, 1, 1))

    def trunk(self, x):
        return list(self.body(x).chunk(3, dim=1))

    def heads(self, feats, *, sample):
        raw = [o(F.dropout(F.silu(h(f)), self.p, training=sample)) for f, h, o in zip(feats, self.hidden, self.out)]
        n = torch.cat([raw[0][:, :2], F.softplus(raw[0][:, 2:3]) + 0.5], dim=1)
        return torch.cat([F.normalize(n, dim=1), torch.sigmoid(raw[1]), torch.sigmoid(raw[2])], dim=1)

    def forward(self, x):
        return self.heads(self.trunk(x), sample=False)


def scan(size=32, seed=0):
    return torch.rand(3, size, size, generator=torch.Generator().manual_seed(seed))


def spread_samples(n=8, h=24, w=20, seed=0, dtype=torch.float64, spread=0.05):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(1, 3, h, w, generator=g) * 0.3
    base[:, 2] = 1.0
    normals = F.normalize(base + spread * torch.randn(n, 3, h, w, generator=g), dim=1)
    rough = (torch.rand(1, 1, h, w, generator=g) * 0.8 + 0.1 + spread * torch.randn(n, 1, h, w, generator=g)).clamp(0, 1)
    spec = (torch.rand(1, 1, h, w, generator=g) + spread * torch.randn(n, 1, h, w, generator=g)).clamp(0, 1)
    s = torch.cat([normals, rough, spec], dim=1).to(dtype)
    s[:, :3] = F.normalize(s[:, :3], dim=1)
    return s


def eq2_direct(samples, eps=EPS):
    """Eq. (2) written out with the full grey BRDF (diffuse included) and torch.std."""
    light, view = LIGHT_VIEW_PAIRS[:, 0].double(), LIGHT_VIEW_PAIRS[:, 1].double()
    s = samples.double()
    f = brdf_grey(s[:, :3], s[:, 3:4], s[:, 4:5], light, view) * light_cosine(light)[:, None, None]
    per_pixel = torch.log(f.std(0, correction=0).pow(1 / 3).sum(0).sqrt() / len(light) + eps)
    return float(per_pixel.mean()), per_pixel


# --- σ from samples ----------------------------------------------------------------------

def test_sigma_brdf_is_eq2_float64_and_float32():
    samples = spread_samples()
    value, pixel_map = sigma_brdf(samples)
    ref_value, ref_map = eq2_direct(samples)
    assert pixel_map.shape == (24, 20)
    torch.testing.assert_close(pixel_map, ref_map, rtol=0, atol=1e-10)
    assert value == pytest.approx(ref_value, abs=1e-10)
    value32, map32 = sigma_brdf(samples.float())
    assert map32.dtype == torch.float32
    torch.testing.assert_close(map32.double(), ref_map, rtol=0, atol=2e-3)


def test_sigma_brdf_chunking_does_not_change_it(monkeypatch):
    import umat_al.uncertainty as uncertainty

    samples = spread_samples()
    _, whole = sigma_brdf(samples)
    monkeypatch.setitem(uncertainty.CHUNK_ELEMENTS, "cpu", 50 * 7)  # chunks of 7 pixels
    _, chunked = sigma_brdf(samples)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identical_samples_give_the_floor(dtype):
    one = spread_samples(n=1, dtype=dtype)
    same = one.expand(6, -1, -1, -1).clone()
    value, pixel_map = sigma_brdf(same)
    assert value == pytest.approx(math.log(EPS), abs=1e-6)
    assert torch.equal(pixel_map, torch.full_like(pixel_map, math.log(EPS)))
    assert sigma_brdf(one)[0] == pytest.approx(math.log(EPS), abs=1e-6)  # N = 1: no spread
    maps = sigma_maps(same)
    for name in ("normals", "roughness", "specular"):
        assert torch.equal(maps[name], torch.zeros(24, 20, dtype=dtype))
        assert float(maps[name].mean()) == 0.0
    assert sigma_brdf(same, pixels=50)[0] == pytest.approx(math.log(EPS), abs=1e-6)


def test_sigma_maps_hand_values():
    samples = torch.zeros(2, 5, 4, 4)
    samples[0, 2] = 1.0  # +Z
    samples[1, 0] = 1.0  # +X: each component varies by ±0.5, vector std sqrt(0.25 + 0.25)
    samples[0, 3], samples[1, 3] = 0.2, 0.6
    samples[:, 4] = 0.5
    maps = sigma_maps(samples)
    torch.testing.assert_close(maps["normals"], torch.full((4, 4), math.sqrt(0.5)))
    torch.testing.assert_close(maps["roughness"], torch.full((4, 4), 0.2))
    assert float(maps["specular"].mean()) == 0.0 and float(maps["roughness"].mean()) == pytest.approx(0.2)


def test_spread_raises_sigma():
    low, high = spread_samples(spread=0.01), spread_samples(spread=0.1)
    assert sigma_brdf(low)[0] < sigma_brdf(high)[0]
    for name in ("normals", "roughness", "specular"):
        assert float(sigma_maps(low)[name].mean()) < float(sigma_maps(high)[name].mean())


def test_stratified_pixels_one_per_cell_and_fixed():
    index = stratified_pixels(40, 30, 120, seed=5)
    gh, gw = index.shape
    assert (gh, gw) == (round(math.sqrt(120 * 40 / 30)), round(120 / round(math.sqrt(120 * 40 / 30))))
    rows, cols = index // 30, index % 30
    assert int(index.min()) >= 0 and int(index.max()) < 40 * 30 and len(index.unique()) == gh * gw
    for i in range(gh):
        assert ((rows[i] >= i * 40 // gh) & (rows[i] < (i + 1) * 40 // gh)).all()
    for k in range(gw):
        assert ((cols[:, k] >= k * 30 // gw) & (cols[:, k] < (k + 1) * 30 // gw)).all()
    assert torch.equal(index, stratified_pixels(40, 30, 120, seed=5))
    assert not torch.equal(index, stratified_pixels(40, 30, 120, seed=6))


def test_subset_estimate_is_close_and_full_when_asking_for_every_pixel():
    samples = spread_samples(n=8, h=48, w=48, dtype=torch.float32)
    full, _ = sigma_brdf(samples)
    estimate, grid_map = sigma_brdf(samples, pixels=400, seed=0)
    assert grid_map.shape == (20, 20)
    assert estimate == pytest.approx(full, abs=0.02 * abs(full))
    everything, exact_map = sigma_brdf(samples, pixels=48 * 48)
    assert everything == full and exact_map.shape == (48, 48)


def test_bad_samples_raise_and_half_precision_is_upcast():
    with pytest.raises(ValueError, match=r"\(N,5,H,W\)"):
        sigma_brdf(torch.zeros(4, 3, 8, 8))
    with pytest.raises(ValueError, match="H, W >= 1"):
        sigma_maps(torch.zeros(4, 5, 0, 8))
    samples = spread_samples(dtype=torch.float32)
    value, pixel_map = sigma_brdf(samples.bfloat16())
    assert pixel_map.dtype == torch.float32 and torch.isfinite(pixel_map).all()
    assert value == pytest.approx(sigma_brdf(samples)[0], abs=0.2)


# --- sampling ------------------------------------------------------------------------------

def test_mc_predict_shapes_and_deterministic_prediction():
    model, x = TinySampler(), scan()
    result = mc_predict(model, x, samples=5, seed=0)
    assert isinstance(result, McPrediction) and result.samples == 5 and result.pixel_index is None
    torch.testing.assert_close(result.prediction, model(x[None])[0])
    assert set(result.sigma_maps) == {"normals", "roughness", "specular"}
    assert all(m.shape == (32, 32) for m in result.sigma_maps.values()) and result.sigma_brdf_map.shape == (32, 32)
    assert result.sigma_brdf > math.log(EPS) + 1 and result.sigma_means["normals"] > 0
    assert set(result.timings) == {"trunk", "heads", "sigma", "total"}


def test_no_dropout_gives_the_floor():
    result = mc_predict(TinySampler(p=0.0), scan(), samples=4, seed=0)
    assert result.sigma_brdf == pytest.approx(math.log(EPS), abs=1e-6)
    assert result.sigma_means["roughness"] == 0.0 and result.sigma_means["normals"] == 0.0


def test_sigma_grows_with_dropout_rate():
    x = scan(24, seed=1)
    rates = (0.05, 0.2, 0.5)
    results = []
    for p in rates:
        model = TinySampler(p=p)  # same weights (same init seed), only the rate differs
        results.append([mc_predict(model, x, samples=10, seed=s) for s in (0, 1)])
    for key in ("sigma_brdf", "normals", "roughness", "specular"):
        value = (lambda r: r.sigma_brdf) if key == "sigma_brdf" else (lambda r, key=key: r.sigma_means[key])
        means = [sum(value(r) for r in rs) / len(rs) for rs in results]
        assert means[0] < means[1] < means[2], (key, means)


def test_head_sampler_equals_naive_exactly_when_rng_use_matches():
    """chunk=1 draws the dropout masks of the same shapes in the same order as N full forwards."""
    model, x = TinySampler(), scan()
    ours = mc_predict(model, x, samples=6, chunk=1, seed=7)
    naive = mc_predict_naive(model, x, samples=6, seed=7)
    assert ours.sigma_brdf == naive.sigma_brdf
    assert torch.equal(ours.sigma_brdf_map, naive.sigma_brdf_map)
    for name in ("normals", "roughness", "specular"):
        assert torch.equal(ours.sigma_maps[name], naive.sigma_maps[name])
    assert torch.equal(ours.prediction, naive.prediction)


def test_head_sampler_matches_naive_in_distribution():
    """Batched heads (chunk=N) draw other masks; over seeds the σ agree in mean."""
    model, x = TinySampler(), scan(24)
    ours = torch.tensor([mc_predict(model, x, samples=8, seed=s).sigma_brdf for s in range(5)])
    naive = torch.tensor([mc_predict_naive(model, x, samples=8, seed=100 + s).sigma_brdf for s in range(5)])
    spread = math.sqrt(ours.var() / len(ours) + naive.var() / len(naive))
    assert abs(float(ours.mean() - naive.mean())) < 4 * spread + 1e-3


def test_seed_is_reproducible_and_leaves_global_rng_alone():
    model, x = TinySampler(), scan()
    state = torch.get_rng_state()
    a = mc_predict(model, x, samples=4, seed=3)
    assert torch.equal(torch.get_rng_state(), state)
    b = mc_predict(model, x, samples=4, seed=3)
    c = mc_predict(model, x, samples=4, seed=4)
    assert a.sigma_brdf == b.sigma_brdf and a.sigma_brdf != c.sigma_brdf


def test_train_mode_is_restored():
    model = TinySampler().train()
    mc_predict(model, scan(), samples=2, seed=0)
    assert model.training
    mc_predict_naive(model.eval(), scan(), samples=2, seed=0)
    assert not model.training


def test_pixel_subset_runs_heads_on_the_grid_and_stays_close():
    model, x = TinySampler(), scan(48)
    full = mc_predict(model, x, samples=8, seed=0)
    sub = mc_predict(model, x, samples=8, seed=0, pixels=256)
    assert sub.prediction.shape == (5, 48, 48) and sub.pixel_index.shape == (16, 16)
    assert sub.sigma_brdf_map.shape == (16, 16) and sub.sigma_maps["specular"].shape == (16, 16)
    assert sub.sigma_brdf == pytest.approx(full.sigma_brdf, abs=0.05 * abs(full.sigma_brdf))
    assert sub.sigma_means["roughness"] == pytest.approx(full.sigma_means["roughness"], rel=0.25)
    naive = mc_predict_naive(model, x, samples=8, seed=0, pixels=256)
    assert torch.equal(naive.pixel_index, sub.pixel_index) and naive.sigma_brdf_map.shape == (16, 16)


def test_pixel_subset_refuses_heads_that_are_not_pixelwise():
    with pytest.raises(ValueError, match="pixel-wise"):
        mc_predict(TinySampler(spatial_heads=True), scan(), samples=2, pixels=64)


def test_mc_predict_rejects_batches():
    with pytest.raises(ValueError, match="one scan"):
        mc_predict(TinySampler(), torch.rand(2, 3, 16, 16))


def test_with_the_project_generator():
    from umat_al.model import build_generator

    model, x = build_generator("tiny"), scan(32, seed=2)
    ours = mc_predict(model, x, samples=4, chunk=1, seed=1)
    naive = mc_predict_naive(model, x, samples=4, seed=1)
    assert ours.sigma_brdf == naive.sigma_brdf and ours.sigma_brdf > math.log(EPS) + 1
    torch.testing.assert_close(ours.prediction, model.eval()(x[None])[0])
    sub = mc_predict(model, x, samples=4, seed=1, pixels=64)  # its heads pass the pixel-wise check
    assert sub.sigma_brdf_map.shape == (8, 8)


def test_normals_facing_away_from_a_light_stay_finite():
    """n = −l exactly (an inward normal) is masked out, and must not turn into 0·inf."""
    samples = spread_samples(n=4, h=4, w=4, dtype=torch.float32)
    samples[:2, :3, 0, 0] = -LIGHT_VIEW_PAIRS[20, 0]
    value, pixel_map = sigma_brdf(samples)
    assert torch.isfinite(pixel_map).all() and math.isfinite(value)


def test_mc_on_a_pixel_grid_works_for_height_field_normals():
    """Height-field normals are not pixel-wise (a normal is its neighbours' height difference):
    the grid path runs the generator's heads_at, whose deterministic maps match the full image's,
    and whose σ on the grid is the full-image σ's at those pixels in distribution (close means)."""
    torch.manual_seed(0)
    model = build_generator("tiny", height_normals=True, p_drop=0.3)
    x = scan(48)
    grid = mc_predict(model, x, samples=64, seed=0, pixels=256)
    full = mc_predict(model, x, samples=64, seed=0)
    at = gather_pixels(full.sigma_maps["normals"], grid.pixel_index)
    assert grid.sigma_maps["normals"].shape == grid.pixel_index.shape
    assert float(grid.sigma_maps["normals"].mean()) == pytest.approx(float(at.mean()), rel=0.1)
    assert float(at.mean()) > 0


def test_mc_with_decoder_dropout_spreads_where_the_heads_alone_do_not():
    """decoder_drop puts dropout in the decoders' last level: with none left in the MLPs (p_drop 0)
    the maps' σ is 0 without it and > 0 with it, on the pixel grid as on the full image, and the
    grid's σ is the full image's at those pixels in distribution."""
    torch.manual_seed(0)
    x = scan(48)
    still = mc_predict(build_generator("tiny", p_drop=0.0), x, samples=8, seed=0, pixels=256)
    assert all(float(m.max()) == 0 for m in still.sigma_maps.values())
    model = build_generator("tiny", p_drop=0.0, decoder_drop=0.2)
    grid = mc_predict(model, x, samples=64, seed=0, pixels=256)
    full = mc_predict(model, x, samples=64, seed=0)
    at = gather_pixels(full.sigma_maps["normals"], grid.pixel_index)
    assert all(float(m.min()) > 0 for m in (*grid.sigma_maps.values(), *full.sigma_maps.values()))
    assert grid.sigma_brdf > still.sigma_brdf + 5
    assert float(grid.sigma_maps["normals"].mean()) == pytest.approx(float(at.mean()), rel=0.1)
