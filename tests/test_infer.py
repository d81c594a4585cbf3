"""Tiled prediction: tiled ≈ whole, no seams, small images, tiled σ maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from umat_al.errors import UmatError
from umat_al.infer import blend_window, owners, predict_tiled, tile_starts
from umat_al.prediction_files import relight
from umat_al.model import build_generator
from umat_al.uncertainty import gather_pixels, mc_predict, stratified_pixels


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_generator("tiny").eval()


@pytest.fixture(scope="module")
def scans(tmp_path_factory) -> list[np.ndarray]:
    """Two 128² synthetic scans: a 64² material mirrored into a seamless 2×2 tiling."""
    from umat_al import io
    from umat_al.synth import write_library

    manifest = write_library(tmp_path_factory.mktemp("lib") / "lib", n=2, size=64, seed=0)
    out = []
    for tif in sorted((manifest.parent / "scans").glob("*.tif")):
        s = io.read_scan(tif).rgb
        s = np.concatenate([s, s[:, ::-1]], axis=1)
        out.append(np.ascontiguousarray(np.concatenate([s, s[:, :, ::-1]], axis=2)))
    return out


def whole(model, scan: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(scan)[None])[0].numpy()


def seam_ratio(model, scan: np.ndarray, *, tile: int, overlap: int) -> float:
    """Mean |tiled − whole| within 3 px of an interior tile edge, over the same elsewhere."""
    err = np.abs(predict_tiled(model, scan, tile=tile, overlap=overlap).maps - whole(model, scan)).mean(0)
    side = scan.shape[1]
    starts = tile_starts(side, tile, overlap)
    edges = {a for a in starts if a > 0} | {a + tile for a in starts if a + tile < side}
    band = np.zeros(err.shape, bool)
    for e in edges:
        band[e - 3:e + 3, :] = True
        band[:, e - 3:e + 3] = True
    return float(err[band].mean() / err[~band].mean())


def test_tile_starts_cover_with_overlap():
    assert tile_starts(100, 128, 16) == [0]
    starts = tile_starts(300, 128, 32)
    assert starts[0] == 0 and starts[-1] == 300 - 128
    assert all(b - a <= 128 - 32 for a, b in zip(starts, starts[1:]))


def test_windows_sum_to_one_where_tiles_overlap_exactly():
    height, width, tile, overlap = 112, 112, 64, 16  # starts 0, 48: overlap exactly 16
    total = torch.zeros(1, height, width)
    for t in tile_starts(height, tile, overlap):
        for l in tile_starts(width, tile, overlap):
            total[:, t:t + tile, l:l + tile] += blend_window(t, l, tile, tile, height, width, overlap)
    assert torch.allclose(total, torch.ones(()), atol=1e-6)


def test_tiled_matches_whole(model, scans):
    for scan in scans:
        diff = np.abs(predict_tiled(model, scan, tile=64, overlap=24).maps - whole(model, scan))
        # GroupNorm statistics and attention see only the tile, so tiled is close, not equal
        assert diff.mean() < 0.01 and np.quantile(diff, 0.999) < 0.1


def test_no_seams_at_tile_borders(model, scans):
    for scan in scans:
        assert seam_ratio(model, scan, tile=64, overlap=24) <= 1.0
        assert seam_ratio(model, scan, tile=64, overlap=0) > 2.0  # the measure does see hard seams


def test_blended_normals_are_unit(model, scans):
    maps = predict_tiled(model, scans[0], tile=48, overlap=16).maps
    assert np.allclose(np.linalg.norm(maps[:3], axis=0), 1.0, atol=1e-5)
    assert (maps[3:] >= 0).all() and (maps[3:] <= 1).all()


@pytest.mark.parametrize("shape", [(40, 50), (37, 128), (128, 70)])
def test_any_size_including_smaller_than_a_tile(model, scans, shape):
    scan = np.ascontiguousarray(scans[0][:, :shape[0], :shape[1]])
    pred = predict_tiled(model, scan, tile=64, overlap=16)
    assert pred.maps.shape == (5, *shape) and np.isfinite(pred.maps).all()
    if max(shape) <= 64:
        assert np.allclose(pred.maps, whole(model, scan), atol=1e-5)


def test_tiled_sigma_maps(model, scans):
    scan = scans[0]
    pred = predict_tiled(model, scan, tile=64, overlap=24, samples=4, seed=1)
    assert set(pred.sigma) == {"normals", "roughness", "specular"}
    for s in [*pred.sigma.values(), pred.sigma_brdf_map]:
        assert s.shape == (1, 128, 128) and np.isfinite(s).all()
    assert all((s >= 0).all() and s.max() > 0 for s in pred.sigma.values())
    assert np.isfinite(pred.sigma_brdf) and pred.sigma_brdf == pytest.approx(float(pred.sigma_brdf_map.mean()),
                                                                               rel=1e-5)
    assert np.allclose(pred.maps, predict_tiled(model, scan, tile=64, overlap=24).maps, atol=1e-6)
    again = predict_tiled(model, scan, tile=64, overlap=24, samples=4, seed=1)
    assert np.array_equal(again.sigma_brdf_map, pred.sigma_brdf_map)


def test_single_tile_sigma_is_mc_predict(model, scans):
    scan = np.ascontiguousarray(scans[0][:, :48, :48])
    pred = predict_tiled(model, scan, tile=64, samples=5, seed=3)
    mc = mc_predict(model, torch.from_numpy(scan), samples=5, seed=3)
    assert pred.sigma_brdf == pytest.approx(mc.sigma_brdf, rel=1e-6)
    assert np.allclose(pred.sigma["roughness"][0], mc.sigma_maps["roughness"].numpy(), atol=1e-7)


class PixelNoise(torch.nn.Module):
    """A Sampler whose samples spread at each pixel by an amount set by that pixel alone (its
    value), the same in every tile and every chunking: sample j is base + c_j · spread(pixel),
    c_j fixed.  Any pixel's σ is then known exactly, wherever it is sampled from."""

    def trunk(self, x):
        return [x]

    def heads(self, feats, *, sample):
        f = feats[0]
        c = torch.linspace(-1.0, 1.0, f.shape[0]).view(-1, 1, 1, 1) if sample else torch.zeros(f.shape[0], 1, 1, 1)
        n = torch.cat([0.3 * c * f[:, :1], 0.2 * c * f[:, 1:2], torch.ones_like(f[:, :1])], dim=1)
        return torch.cat([torch.nn.functional.normalize(n, dim=1), 0.3 + 0.2 * c * f[:, 2:3] + 0.2 * f[:, :1],
                          0.4 + 0.1 * c * f[:, 1:2]], dim=1)

    def forward(self, x):
        return self.heads(self.trunk(x), sample=False)


@pytest.mark.parametrize("shape, tile, overlap", [((100, 76), 32, 8), ((64, 64), 64, 8), ((40, 130), 48, 20)])
def test_tiled_pixel_subset_samples_each_grid_pixel_once(shape, tile, overlap):
    scan = torch.rand(3, *shape, generator=torch.Generator().manual_seed(1)).numpy()
    full = predict_tiled(PixelNoise(), scan, tile=tile, overlap=overlap, samples=6, chunk=6)
    sub = predict_tiled(PixelNoise(), scan, tile=tile, overlap=overlap, samples=6, chunk=6, pixels=300)
    grid = stratified_pixels(*shape, 300)
    assert torch.equal(sub.pixel_index, grid) and sub.sigma_brdf_map.shape == (1, *grid.shape)
    # every pixel's σ is its own, so the subset is exactly the full σ map read at the grid's pixels
    for name, value in sub.sigma.items():
        expected = gather_pixels(torch.from_numpy(full.sigma[name]), grid).numpy()
        assert np.allclose(value, expected, atol=1e-5), name
    assert np.allclose(sub.sigma_brdf_map, gather_pixels(torch.from_numpy(full.sigma_brdf_map), grid).numpy(),
                       atol=1e-4)
    assert sub.sigma_brdf == pytest.approx(float(sub.sigma_brdf_map.mean()), rel=1e-5)
    assert np.allclose(sub.maps, full.maps, atol=1e-6)  # the maps are full size either way


def test_each_coordinate_is_owned_by_a_tile_that_contains_it():
    for length, tile, overlap in [(100, 32, 8), (130, 48, 20), (64, 64, 0), (1000, 256, 32)]:
        starts = tile_starts(length, min(tile, length), overlap)
        coords = torch.arange(length)
        own = owners(coords, starts, min(tile, length))
        begin = torch.tensor(starts)[own]
        assert bool(((coords >= begin) & (coords < begin + min(tile, length))).all())
        assert own.diff().ge(0).all() and set(own.tolist()) == set(range(len(starts)))


def test_one_tile_with_a_pixel_subset_is_mc_predict(model, scans):
    scan = np.ascontiguousarray(scans[0][:, :64, :64])
    pred = predict_tiled(model, scan, tile=64, samples=5, seed=3, pixels=500)
    mc = mc_predict(model, torch.from_numpy(scan), samples=5, seed=3, pixels=500)
    assert pred.sigma_brdf == pytest.approx(mc.sigma_brdf, rel=1e-5)
    assert np.allclose(pred.sigma["roughness"][0], mc.sigma_maps["roughness"].numpy(), atol=1e-6)


@pytest.mark.slow
def test_big_scan_ranking_by_pixel_subset_matches_every_pixel(model, scans):
    """Spearman of σ_BRDF (subset vs every pixel) over scans tiled 2×2: the order is what scoring uses."""
    from scipy.stats import spearmanr

    picks = [scans[0], scans[1], np.ascontiguousarray(np.roll(scans[0], 37, axis=1)), 0.6 * scans[1], 0.3 + 0.5 * scans[0]]
    full = [predict_tiled(model, s, tile=64, overlap=16, samples=8).sigma_brdf for s in picks]
    sub = [predict_tiled(model, s, tile=64, overlap=16, samples=8, pixels=2048).sigma_brdf for s in picks]
    assert spearmanr(full, sub).statistic >= 0.9, (full, sub)


def test_bad_input_is_refused(model):
    with pytest.raises(UmatError, match=r"\(3,H,W\)"):
        predict_tiled(model, np.zeros((1, 32, 32), np.float32))
    with pytest.raises(UmatError, match="overlap"):
        predict_tiled(model, np.zeros((3, 32, 32), np.float32), tile=32, overlap=-1)


def test_relight_of_a_flat_white_diffuse_surface():
    maps = np.zeros((5, 4, 4), np.float32)
    maps[2], maps[3], maps[4] = 1.0, 1.0, 0.0  # flat, rough, no specular
    img = relight(maps, np.ones((3, 4, 4), np.float32), (0.0, 0.0, 1.0))
    assert np.allclose(img, 1.0, atol=1e-5)
    grazing = relight(maps, np.ones((3, 4, 4), np.float32), (0.0, 0.87, 0.5))
    assert np.allclose(grazing, 0.5 / np.hypot(0.87, 0.5), atol=1e-3)
