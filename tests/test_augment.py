"""Augmentation: geometry moves scan and maps together (normal vectors included), photometry touches the scan."""

import math

import pytest
import torch

from umat_al.augment import (Augment, AugmentConfig, gaussian_blur, hflip, hsv_jitter, hsv_to_rgb, rescale,
                             rgb_to_hsv, rot90, rotate_crop, vflip)
from umat_al.errors import UmatError


def normals_from_height(h: torch.Tensor) -> torch.Tensor:
    """(H,W) height, row 0 at the top -> (3,H,W) OpenGL normals (+x right, +y up the image)."""
    d_row, d_col = torch.gradient(h)
    n = torch.stack([-d_col, d_row, torch.ones_like(h)])  # dh/dy = -dh/drow
    return n / n.norm(dim=0, keepdim=True)


def height_field(h=48, w=40, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    field = torch.nn.functional.avg_pool2d(torch.rand(1, 1, h + 6, w + 6, generator=g), 7, stride=1)[0, 0]
    return 4 * field + torch.linspace(0, 1, w).view(1, -1) - 2 * torch.linspace(0, 1, h).view(-1, 1) ** 2


def stack(h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A scan and maps made from a height field, roughness/specular tied to it."""
    maps = torch.cat([normals_from_height(h), h.sigmoid()[None], (1 - h.sigmoid())[None]])
    return h.sigmoid().expand(3, *h.shape).clone(), maps


def coordinates(h=64, w=64) -> tuple[torch.Tensor, torch.Tensor]:
    """scan channels 0/1 and roughness/specular both hold each pixel's (row, col) / size."""
    rows = torch.arange(h).float().view(-1, 1).expand(h, w) / h
    cols = torch.arange(w).float().view(1, -1).expand(h, w) / w
    scan = torch.stack([rows, cols, 0.5 * torch.ones(h, w)])
    maps = torch.cat([torch.tensor([0.0, 0.0, 1.0]).view(3, 1, 1).expand(3, h, w), rows[None], cols[None]])
    return scan, maps


@pytest.mark.parametrize("name, on_maps, on_height", [
    ("hflip", hflip, lambda h: h.flip(-1)),
    ("vflip", vflip, lambda h: h.flip(-2)),
    ("rot90", lambda s, m: rot90(s, m, 1), lambda h: torch.rot90(h, 1)),
    ("rot180", lambda s, m: rot90(s, m, 2), lambda h: torch.rot90(h, 2)),
    ("rot270", lambda s, m: rot90(s, m, 3), lambda h: torch.rot90(h, 3)),
    ("rot-90", lambda s, m: rot90(s, m, -1), lambda h: torch.rot90(h, -1)),
])
def test_flips_and_quarter_turns_transform_normals_like_the_height_field(name, on_maps, on_height):
    h = height_field()
    scan, maps = on_maps(*stack(h))
    expected_scan, expected_maps = stack(on_height(h))
    assert torch.allclose(maps, expected_maps, atol=1e-6), name
    assert torch.allclose(scan, expected_scan, atol=1e-6)


def test_arbitrary_rotation_transforms_normals_like_the_height_field():
    size, patch, degrees = 96, 48, 30.0

    def height(x, y):  # smooth, so bilinear resampling is accurate; x right, y up, origin at the centre
        return 3 * torch.sin(0.21 * x + 0.05 * y) + 2 * torch.cos(0.13 * y - 0.07 * x)

    def normals(n, fn):
        c = torch.arange(n).float() - (n - 1) / 2
        y, x = (-c).view(-1, 1).expand(n, n).clone(), c.view(1, -1).expand(n, n).clone()
        x.requires_grad_(True), y.requires_grad_(True)
        dx, dy = torch.autograd.grad(fn(x, y).sum(), (x, y))
        nrm = torch.stack([-dx, -dy, torch.ones(n, n)])
        return nrm / nrm.norm(dim=0, keepdim=True)

    theta = math.radians(degrees)
    turned = lambda x, y: height(math.cos(theta) * x + math.sin(theta) * y,  # noqa: E731 - h(R(-θ) p)
                                 -math.sin(theta) * x + math.cos(theta) * y)
    maps = torch.cat([normals(size, height), torch.rand(2, size, size)])
    _, out = rotate_crop(torch.rand(3, size, size), maps, degrees=degrees, size=patch)
    angle_error = torch.rad2deg(torch.acos((out[:3] * normals(patch, turned)).sum(0).clamp(-1, 1)))
    assert float(angle_error.max()) < 1.0
    _, unturned = rotate_crop(torch.rand(3, size, size), maps, degrees=0.0, size=patch)
    assert float(torch.rad2deg(torch.acos((unturned[:3] * normals(patch, turned)).sum(0).clamp(-1, 1))).max()) > 10


def test_rotation_by_90_degrees_matches_the_quarter_turn():
    scan, maps = stack(height_field(40, 40))
    s1, m1 = rotate_crop(scan, maps, degrees=90.0, size=40)
    s2, m2 = rot90(scan, maps, 1)
    assert torch.allclose(s1, s2, atol=1e-5) and torch.allclose(m1, m2, atol=1e-5)


def geometric_only(**changes) -> AugmentConfig:
    return AugmentConfig.identity(**changes)


def test_plain_crops_are_exact_aligned_windows():
    scan, maps = coordinates(64, 80)
    out_scan, out_maps = Augment(geometric_only(crop=32))(scan, maps, generator=torch.Generator().manual_seed(1))
    assert out_scan.shape == (3, 32, 32) and out_maps.shape == (5, 32, 32)
    top, left = round(float(out_maps[3, 0, 0]) * 64), round(float(out_maps[4, 0, 0]) * 80)
    assert torch.equal(out_maps, maps[:, top:top + 32, left:left + 32])
    assert torch.equal(out_scan, scan[:, top:top + 32, left:left + 32])


@pytest.mark.parametrize("seed", range(4))
def test_every_geometric_op_keeps_scan_and_maps_aligned(seed):
    scan, maps = coordinates(96, 96)
    config = geometric_only(crop=32, scale=(0.8, 1.6), max_angle=40.0, rot90=True, hflip=0.5, vflip=0.5)
    out_scan, out_maps = Augment(config)(scan, maps, generator=torch.Generator().manual_seed(seed))
    assert torch.allclose(out_scan[0], out_maps[3], atol=1e-6) and torch.allclose(out_scan[1], out_maps[4], atol=1e-6)
    assert torch.allclose(out_maps[:3].norm(dim=0), torch.ones(()), atol=1e-5) and (out_maps[2] >= 0).all()


def test_rescale_zooms_out_by_the_factor():
    scan, maps = coordinates(128, 128)
    _, out = Augment(geometric_only(crop=16, scale=(2.0, 2.0)))(scan, maps, generator=torch.Generator().manual_seed(0))
    span = float(out[3].max() - out[3].min()) * 128  # input rows covered by 16 output rows
    assert 28 < span < 34


def test_a_scan_smaller_than_the_crop_is_enlarged():
    scan, maps = coordinates(20, 24)
    out_scan, out_maps = Augment(geometric_only(crop=32))(scan, maps, generator=torch.Generator().manual_seed(0))
    assert out_scan.shape == (3, 32, 32) and torch.allclose(out_maps[:3].norm(dim=0), torch.ones(()), atol=1e-5)


def test_rescale_renormalises_normals():
    scan, maps = stack(height_field(64, 64))
    _, small = rescale(scan, maps, size=(20, 24))
    assert small.shape == (5, 20, 24) and torch.allclose(small[:3].norm(dim=0), torch.ones(()), atol=1e-5)


def test_photometric_ops_never_touch_the_maps():
    scan, maps = stack(height_field(64, 64))
    config = AugmentConfig.identity(hue=0.2, saturation=0.5, value=0.5, noise=0.05, blur_prob=1.0, erase_prob=1.0)
    out_scan, out_maps = Augment(config)(scan, maps, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out_maps, maps)
    assert not torch.allclose(out_scan, scan, atol=1e-3) and out_scan.min() >= 0 and out_scan.max() <= 1


def test_the_same_seed_gives_the_same_output():
    scan, maps = stack(height_field(64, 64))
    augment = Augment(AugmentConfig(crop=32, max_angle=20.0))
    a, b, c = (augment(scan, maps, generator=torch.Generator().manual_seed(s)) for s in (7, 7, 8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])


def test_batches_get_independent_draws():
    scan, maps = stack(height_field(64, 64))
    scans, stacks = scan.expand(4, -1, -1, -1), maps.expand(4, -1, -1, -1)
    out_scan, out_maps = Augment(AugmentConfig(crop=32))(scans, stacks, generator=torch.Generator().manual_seed(0))
    assert out_scan.shape == (4, 3, 32, 32) and out_maps.shape == (4, 5, 32, 32)
    assert not torch.equal(out_maps[0], out_maps[1])


def test_non_square_batches_without_crop_keep_their_shape():
    scan, maps = stack(height_field(48, 40))
    out_scan, _ = Augment(geometric_only(rot90=True))(scan.expand(6, -1, -1, -1), maps.expand(6, -1, -1, -1),
                                                      generator=torch.Generator().manual_seed(0))
    assert out_scan.shape == (6, 3, 48, 40)


def test_hsv_round_trip_and_hue_shift():
    rgb = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(rgb)), rgb, atol=1e-5)
    red = torch.tensor([1.0, 0.0, 0.0]).view(3, 1, 1).expand(3, 2, 2)
    assert torch.allclose(hsv_jitter(red, hue=1 / 3), torch.tensor([0.0, 1.0, 0.0]).view(3, 1, 1), atol=1e-5)


def test_blur_keeps_the_mean_and_removes_detail():
    checker = ((torch.arange(32).view(-1, 1) + torch.arange(32).view(1, -1)) % 2).float().expand(3, 32, 32)
    blurred = gaussian_blur(checker, sigma=1.5)
    assert abs(float(blurred.mean()) - 0.5) < 1e-3 and float(blurred.std()) < 0.05


@pytest.mark.parametrize("bad", [dict(hflip=1.5), dict(crop=None, max_angle=10.0), dict(scale=(2.0, 1.0)),
                                 dict(noise=-0.1)])
def test_config_rejects_bad_settings(bad):
    with pytest.raises(UmatError):
        AugmentConfig(**bad)


def test_mismatched_scan_and_maps_are_rejected():
    with pytest.raises(ValueError, match="Augment expects"):
        Augment()(torch.rand(3, 32, 32), torch.rand(5, 32, 30))
