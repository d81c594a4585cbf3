"""The renderer against an independent scalar reference, its hand values, symmetries and numerics."""

from __future__ import annotations

import math

import pytest
import torch

from umat_al.render import (ALPHA_MIN, LIGHT_VIEW_PAIRS, PAIR_GROUPS, PAIR_TABLE, _build_pairs, brdf, brdf_grey,
                            light_cosine, render)


def ref_brdf(n, rough, spec, albedo, l, v):
    """The material model written out per pixel in plain Python, G/(4 n·l n·v) as printed."""
    dot = lambda a, b: sum(x * y for x, y in zip(a, b))
    nl, nv = dot(n, l), dot(n, v)
    if nl <= 0 or nv <= 0:
        return 0.0
    s = [a + b for a, b in zip(l, v)]
    h = [c / math.sqrt(dot(s, s)) for c in s]
    nh, vh = dot(n, h), dot(v, h)
    a2 = max(rough * rough, ALPHA_MIN) ** 2
    d = a2 / (math.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    g1 = lambda c: 2 * c / (c + math.sqrt(a2 + (1 - a2) * c * c))
    f0 = 0.08 * spec
    fresnel = f0 + (1 - f0) * (1 - vh) ** 5
    return albedo / math.pi + d * g1(nl) * g1(nv) * fresnel / (4 * nl * nv)


def direction(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def maps_from(normals, rough, spec, dtype=torch.float64):
    """Lists of per-pixel values -> (1,C,1,K) tensors."""
    n = torch.tensor(normals, dtype=dtype).T[None, :, None, :]
    r = torch.tensor(rough, dtype=dtype)[None, None, None, :]
    s = torch.tensor(spec, dtype=dtype)[None, None, None, :]
    return n, r, s


def random_maps(b=1, h=6, w=5, seed=0, dtype=torch.float64, tilt=0.4):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(b, 3, h, w, generator=g, dtype=dtype) * tilt
    n[:, 2] = 1.0
    n = n / n.norm(dim=1, keepdim=True)
    r = torch.rand(b, 1, h, w, generator=g, dtype=dtype) * 0.9 + 0.05
    s = torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    return n, r, s


CASES = [  # (normal, roughness, specular, light, view)
    (direction(0, 0), 0.5, 0.5, direction(0, 0), direction(0, 0)),         # normal incidence
    (direction(0, 0), 0.3, 1.0, direction(30, 0), direction(30, 180)),      # mirror at 30°
    (direction(0, 0), 0.05, 0.7, direction(45, 10), direction(44, 185)),    # smooth, near mirror
    (direction(0, 0), 1.0, 0.2, direction(20, 0), direction(60, 90)),       # fully rough, off-specular
    (direction(0, 0), 0.4, 0.9, direction(85, 0), direction(40, 180)),      # grazing light
    (direction(0, 0), 0.6, 0.3, direction(10, 30), direction(88, 200)),     # grazing view
    (direction(25, 120), 0.2, 0.8, direction(35, 300), direction(50, 100)),  # tilted normal
    (direction(0, 0), 0.0, 1.0, direction(15, 0), direction(15, 180)),      # roughness 0 (clamped)
    (direction(0, 0), 0.7, 0.0, direction(60, 0), direction(60, 180)),      # specular 0
]


@pytest.mark.parametrize("normal, rough, spec, light, view", CASES)
def test_brdf_matches_scalar_reference(normal, rough, spec, light, view):
    n, r, s = maps_from([normal], [rough], [spec])
    f = brdf(n, r, s, 0.5, torch.tensor([light], dtype=torch.float64), torch.tensor([view], dtype=torch.float64))
    assert f.shape == (1, 1, 3, 1, 1)
    expected = ref_brdf(normal, rough, spec, 0.5, light, view)
    assert expected > 0
    torch.testing.assert_close(f[0, 0, :, 0, 0], torch.full((3,), expected, dtype=torch.float64), rtol=1e-10, atol=0)


def test_brdf_every_pixel_and_pair_matches_reference():
    n, r, s = random_maps(b=2, h=3, w=4)
    albedo = torch.rand(2, 3, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    light, view = LIGHT_VIEW_PAIRS[0:49:7, 0].double(), LIGHT_VIEW_PAIRS[3:50:7, 1].double()  # 7 mixed pairs
    f = brdf(n, r, s, albedo, light, view)
    assert f.shape == (2, len(light), 3, 3, 4)
    for b in range(2):
        for p in range(len(light)):
            for y in range(3):
                for x in range(4):
                    for c in range(3):
                        expected = ref_brdf(n[b, :, y, x].tolist(), float(r[b, 0, y, x]), float(s[b, 0, y, x]),
                                            float(albedo[b, c, y, x]), light[p].tolist(), view[p].tolist())
                        assert math.isclose(float(f[b, p, c, y, x]), expected, rel_tol=1e-10, abs_tol=1e-14)


@pytest.mark.parametrize("rough", [0.3, 0.7, 1.0])
def test_normal_incidence_hand_value(rough):
    """n = l = v = +Z: D = 1/(πα²), G = 1, F = F0, so s = F0 / (4πα²)."""
    n, r, s = maps_from([[0, 0, 1]], [rough], [0.6])
    z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    alpha = rough**2
    expected = 0.5 / math.pi + 0.08 * 0.6 / (4 * math.pi * alpha**2)
    assert float(brdf(n, r, s, 0.5, z, z)[0, 0, 0, 0, 0]) == pytest.approx(expected, rel=1e-12)


def test_reciprocity():
    n, r, s = random_maps()
    unit = torch.nn.functional.normalize(LIGHT_VIEW_PAIRS.double(), dim=-1)  # exactly unit in float64
    light, view = unit[:, 0], unit[:, 1]
    torch.testing.assert_close(brdf(n, r, s, 0.5, light, view), brdf(n, r, s, 0.5, view, light), rtol=1e-10, atol=1e-12)


def test_rotating_maps_and_directions_rotates_the_render():
    """rot90 counter-clockwise on screen = +90° about +Z with +X right, +Y up: (x, y) -> (−y, x)."""
    n, r, s = random_maps(h=5, w=7)
    albedo = torch.rand(1, 3, 5, 7, dtype=torch.float64)
    rot = lambda t: torch.rot90(t, 1, dims=(-2, -1))
    turn = lambda d: torch.stack([-d[..., 1], d[..., 0], d[..., 2]], dim=-1)
    light, view = LIGHT_VIEW_PAIRS[:, 0].double(), LIGHT_VIEW_PAIRS[:, 1].double()
    n_rot = rot(torch.stack([-n[:, 1], n[:, 0], n[:, 2]], dim=1))
    expected = rot(render(n, r, s, albedo, light, view))
    got = render(n_rot, rot(r), rot(s), rot(albedo), turn(light), turn(view))
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)


def test_zero_where_light_or_view_below_the_shading_normal():
    normal = direction(60, 0)  # tilted towards +X
    behind = direction(45, 180)  # from −X: n·l < 0
    front = direction(20, 0)
    n, r, s = maps_from([normal], [0.5], [0.5])
    for light, view in ((behind, front), (front, behind), (behind, behind)):
        f = brdf(n, r, s, 0.5, torch.tensor([light], dtype=torch.float64), torch.tensor([view], dtype=torch.float64))
        assert torch.equal(f, torch.zeros_like(f))
    f = brdf(n, r, s, 0.5, torch.tensor([front], dtype=torch.float64), torch.tensor([front], dtype=torch.float64))
    assert (f > 0).all()


def test_render_is_brdf_times_cosine():
    n, r, s = random_maps()
    light, view = LIGHT_VIEW_PAIRS[:, 0].double(), LIGHT_VIEW_PAIRS[:, 1].double()
    cos = torch.einsum("bchw,pc->bphw", n, light).clamp_min(0)[:, :, None]
    torch.testing.assert_close(render(n, r, s, 0.3, light, view), brdf(n, r, s, 0.3, light, view) * cos)


def test_grey_is_one_channel_of_brdf():
    n, r, s = random_maps()
    light, view = LIGHT_VIEW_PAIRS[:, 0].double(), LIGHT_VIEW_PAIRS[:, 1].double()
    full = brdf(n, r, s, 0.5, light, view)
    grey = brdf_grey(n, r, s, light, view, albedo=0.5)
    for c in range(3):
        torch.testing.assert_close(full[:, :, c], grey)


def test_no_nan_at_roughness_zero_and_grazing_angles():
    g = torch.Generator().manual_seed(3)
    n = torch.randn(2, 3, 8, 8, generator=g)
    n[:, 2] = n[:, 2].abs()
    n[0, :, 0, 0] = torch.tensor([1.0, 0.0, 0.0])  # a normal in the surface plane
    n = (n / n.norm(dim=1, keepdim=True)).requires_grad_()
    r = torch.zeros(2, 1, 8, 8, requires_grad=True)  # perfect mirrors
    s = torch.ones(2, 1, 8, 8, requires_grad=True)
    light = torch.tensor([[1.0, 0.0, 0.0], direction(89.9, 0), [0.0, 0.0, 1.0]])
    view = torch.tensor([[-1.0, 0.0, 0.0], direction(89.9, 180), [0.0, 0.0, 1.0]])
    f = render(n, r, s, 0.5, light, view)
    assert torch.isfinite(f).all()
    f.sum().backward()
    for t in (n, r, s):
        assert torch.isfinite(t.grad).all()


def test_gradcheck_float64():
    n, r, s = random_maps(h=2, w=2, tilt=0.2)
    n.requires_grad_()
    r = (r * 0.6 + 0.25).requires_grad_()  # away from the α clamp
    s.requires_grad_()
    albedo = torch.rand(1, 3, 2, 2, dtype=torch.float64, requires_grad=True)
    light = torch.tensor([direction(20, 10), direction(40, 200)], dtype=torch.float64, requires_grad=True)
    view = torch.tensor([direction(25, 180), direction(10, 60)], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(brdf, (n, r, s, albedo, light, view), eps=1e-6, atol=1e-6)


def test_light_view_pairs_are_a_fixed_documented_set():
    pairs = LIGHT_VIEW_PAIRS
    assert pairs.shape == (50, 2, 3) and pairs.dtype == torch.float32
    torch.testing.assert_close(pairs.norm(dim=-1), torch.ones(50, 2))
    assert float(pairs[..., 2].min()) >= math.cos(math.radians(85)) - 1e-6
    rebuilt, groups = _build_pairs()
    assert torch.equal(rebuilt, pairs) and groups == PAIR_GROUPS
    assert {g: PAIR_GROUPS.count(g) for g in PAIR_TABLE} == {"mirror": 10, "near_specular": 12,
                                                               "off_specular": 16, "grazing": 12}
    mirror = pairs[[i for i, g in enumerate(PAIR_GROUPS) if g == "mirror"]]
    torch.testing.assert_close(mirror[:, 1], mirror[:, 0] * torch.tensor([-1.0, -1.0, 1.0]))
    elevations = torch.rad2deg(torch.acos(pairs[..., 2].clamp(-1, 1)))
    assert float(elevations.max()) > 84.9 and float(elevations.min()) < 0.1
    assert len({tuple(round(x, 5) for x in p.flatten().tolist()) for p in pairs}) == 50
    azimuths = torch.atan2(pairs[:, 0, 1], pairs[:, 0, 0])[1:]
    assert float(azimuths.max() - azimuths.min()) > math.radians(300)  # planes of incidence all around


def test_light_cosine_is_lz():
    light = LIGHT_VIEW_PAIRS[:, 0]
    assert torch.equal(light_cosine(light), light[:, 2])
    assert float(light_cosine(torch.tensor([[0.0, 0.6, -0.8]]))[0]) == 0.0


def test_bad_shapes_raise():
    n, r, s = random_maps()
    with pytest.raises(ValueError, match="roughness"):
        brdf(n, r[:, :, :2], s, 0.5, LIGHT_VIEW_PAIRS[:, 0], LIGHT_VIEW_PAIRS[:, 1])
    with pytest.raises(ValueError, match=r"\(P,3\)"):
        brdf(n, r, s, 0.5, LIGHT_VIEW_PAIRS[0, 0], LIGHT_VIEW_PAIRS[0, 1])
