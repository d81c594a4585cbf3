"""The BRDF: Lambertian diffuse + isotropic GGX specular (the paper's material model, after Disney).

    f_{l,v}(M, X) = X/π + s,   s = D·G·F / (4 (n·l)(n·v)),   α = max(roughness², ALPHA_MIN)
    D  = α² / (π ((n·h)²(α²−1) + 1)²)
    G  = G1(n·l) G1(n·v),      G1(c) = 2c / (c + sqrt(α² + (1−α²) c²))      (separable Smith-GGX)
    F  = F0 + (1−F0)(1−v·h)⁵,  F0 = 0.08 · specular                          (Schlick)

f is 0 where n·l ≤ 0 or n·v ≤ 0 (diffuse included).  Shapes: maps (B,C,H,W), directions (P,3)
unit vectors in the tangent frame (+Z out of the surface, +Y up the image); f is (B,P,3,H,W).

Numerics.  G/(4 (n·l)(n·v)) is evaluated as 1 / ((c_l + sqrt(α² + (1−α²)c_l²)) (c_v + …)), which
needs no division by n·l: its denominator is ≥ α² > 0.  Inside it n·l, n·v are clamped to ≥ 0 and
n·h to [0, 1], so D's denominator is ≥ α⁴ > 0 as well; the masked-out branch of `where` therefore
stays finite and gradients never see 0·inf.  Roughness 0 (a perfect mirror) is clamped to
α = ALPHA_MIN = 0.045² (Filament's smallest perceptual roughness for float32 shading), which keeps
the peak D = 1/(π α²) ≈ 7.8e4 representable in float32 with room for its square.  Normals are
assumed unit (the metrics normalise their inputs, the network emits unit normals).

LIGHT_VIEW_PAIRS (50, 2, 3), the set S of both metrics.  The paper takes S from Nielsen et al.
2015, a list not available here, so S is ours: fixed, deterministic, built at import from the
table `PAIR_TABLE` of Rusinkiewicz half/difference angles (θ_h, θ_d, φ_d), the parameterisation
in which Nielsen et al. optimise their directions.  Four groups:

- mirror (10): θ_h = 0, the exact specular direction, at θ_d = 0° (l = v = +Z) … 85°;
- near-specular (12): θ_h ∈ {2.5°, 5°, 10°} (the MERL-style dense sampling next to the peak) ×
  θ_d ∈ {10°, 30°, 50°, 70°}, in and out of the plane of incidence;
- off-specular (16): θ_h ∈ {20°, 30°, 45°, 60°} × θ_d ∈ {15°, 30°, 45°, 60°};
- grazing (12): the light at 85° with the view at 75°/45°/15°/0°, the same with l and v swapped,
  both directions near the horizon out of plane, and back-scatter at 80°–85°.

Pair i is turned about +Z by i × the golden angle (φ_h), so the 50 planes of incidence cover the
azimuths (spatially varying normals make the BRDF anisotropic per pixel).  Every direction has
z ≥ cos 85°.  `PAIR_GROUPS[i]` names the group of pair i.
"""

from __future__ import annotations

import math

import torch

#: Smallest α = roughness² used in D and G (roughness 0.045, Filament's float32 minimum).
ALPHA_MIN = 0.045**2
#: F0 = SPECULAR_F0 · specular (dielectric Schlick reflectance at normal incidence, up to 0.08).
SPECULAR_F0 = 0.08
#: Albedo of the metrics' constant neutral grey image K.
GREY_ALBEDO = 0.5

_HALF = 1e-12  # guard for |l + v| (l = −v never passes the n·l > 0, n·v > 0 mask)

#: (θ_h, θ_d, φ_d) in degrees for each pair, grouped; see the module docstring.
PAIR_TABLE: dict[str, list[tuple[float, float, float]]] = {
    "mirror": [(0.0, td, 0.0) for td in (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 85.0)],
    "near_specular": [(th, td, pd) for th in (2.5, 5.0, 10.0)
                      for td, pd in ((10.0, 0.0), (30.0, 90.0), (50.0, 0.0), (70.0, 90.0))],
    "off_specular": [(th, td, pd) for th in (20.0, 30.0, 45.0, 60.0)
                     for td, pd in ((15.0, 0.0), (30.0, 90.0), (45.0, 90.0), (60.0, 90.0))],
    "grazing": [(5.0, 80.0, 0.0), (20.0, 65.0, 0.0), (35.0, 50.0, 0.0), (42.5, 42.5, 0.0),      # light at 85°
                (5.0, 80.0, 180.0), (20.0, 65.0, 180.0), (35.0, 50.0, 180.0),                # view at 85°
                (10.0, 80.0, 90.0), (30.0, 75.0, 90.0), (50.0, 70.0, 90.0),                  # both low
                (80.0, 5.0, 90.0), (85.0, 0.0, 0.0)],                                        # back-scatter
}


def pair_from_angles(theta_h: float, theta_d: float, phi_d: float, phi_h: float) -> tuple[list[float], list[float]]:
    """(light, view) unit vectors from Rusinkiewicz angles in radians: l = Rz(φ_h) Ry(θ_h) d,
    v = Rz(φ_h) Ry(θ_h) d', with d = (sinθ_d cosφ_d, sinθ_d sinφ_d, cosθ_d), d' = (−d_x, −d_y, d_z)."""
    d = (math.sin(theta_d) * math.cos(phi_d), math.sin(theta_d) * math.sin(phi_d), math.cos(theta_d))
    ch, sh, cp, sp = math.cos(theta_h), math.sin(theta_h), math.cos(phi_h), math.sin(phi_h)

    def to_tangent(x: float, y: float, z: float) -> list[float]:
        x, z = x * ch + z * sh, -x * sh + z * ch  # Ry(θ_h)
        return [x * cp - y * sp, x * sp + y * cp, z]  # Rz(φ_h)

    return to_tangent(*d), to_tangent(-d[0], -d[1], d[2])


def _build_pairs() -> tuple[torch.Tensor, tuple[str, ...]]:
    golden = math.pi * (3.0 - math.sqrt(5.0))
    rows, groups = [], []
    for group, table in PAIR_TABLE.items():
        for th, td, pd in table:
            rows.append(pair_from_angles(*(math.radians(a) for a in (th, td, pd)), len(rows) * golden))
            groups.append(group)
    return torch.tensor(rows, dtype=torch.float32), tuple(groups)


#: The fixed set S of 50 (light, view) pairs, (50, 2, 3) float32; do not modify in place.
LIGHT_VIEW_PAIRS, PAIR_GROUPS = _build_pairs()


def light_cosine(light: torch.Tensor) -> torch.Tensor:
    """cos θ_l = l_z (P,) for lights (P,3): the metrics' weight, the light's angle to the macro surface."""
    return light[..., 2].clamp_min(0.0)


def half_vectors(light: torch.Tensor, view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """h = (l+v)/|l+v| (P,3) and the Schlick factor (1 − v·h)⁵ (P,), for (P,3) directions."""
    s = light + view
    h = s / s.norm(dim=-1, keepdim=True).clamp_min(_HALF)
    return h, (1.0 - (view * h).sum(-1).clamp(0.0, 1.0)).pow(5)


def _check(normals: torch.Tensor, roughness: torch.Tensor, specular: torch.Tensor,
           light: torch.Tensor, view: torch.Tensor) -> None:
    if normals.ndim != 4 or normals.shape[1] != 3:
        raise ValueError(f"normals must be (B,3,H,W), got {tuple(normals.shape)}")
    for name, t in (("roughness", roughness), ("specular", specular)):
        if t.ndim != 4 or t.shape[1] != 1 or t.shape[-2:] != normals.shape[-2:]:
            raise ValueError(f"{name} must be (B,1,H,W) matching normals {tuple(normals.shape)}, got {tuple(t.shape)}")
    if light.ndim != 2 or light.shape[-1] != 3 or light.shape != view.shape:
        raise ValueError(f"light and view must both be (P,3), got {tuple(light.shape)} and {tuple(view.shape)}")


def specular_lobe(normals: torch.Tensor, roughness: torch.Tensor, specular: torch.Tensor,
                  light: torch.Tensor, view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The colourless GGX term s (B,P,H,W), unmasked, and the mask n·l > 0 ∧ n·v > 0 (B,P,H,W)."""
    _check(normals, roughness, specular, light, view)
    light, view = light.to(normals), view.to(normals)
    h, schlick = half_vectors(light, view)
    nl = torch.einsum("bchw,pc->bphw", normals, light)
    nv = torch.einsum("bchw,pc->bphw", normals, view)
    nh = torch.einsum("bchw,pc->bphw", normals, h).clamp(0.0, 1.0)
    a2 = roughness.square().clamp_min(ALPHA_MIN).square()  # α², (B,1,H,W)
    f0 = SPECULAR_F0 * specular
    fresnel = f0 + (1.0 - f0) * schlick[None, :, None, None]
    d = a2 / (math.pi * (nh.square() * (a2 - 1.0) + 1.0).square())
    cl, cv = nl.clamp_min(0.0), nv.clamp_min(0.0)
    vis = 1.0 / ((cl + (a2 + (1.0 - a2) * cl.square()).sqrt()) * (cv + (a2 + (1.0 - a2) * cv.square()).sqrt()))
    return d * fresnel * vis, (nl > 0) & (nv > 0)


def brdf(normals: torch.Tensor, roughness: torch.Tensor, specular: torch.Tensor,
         albedo: torch.Tensor | float, light: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """f (B,P,3,H,W) for maps (B,·,H,W), albedo (B,3,H,W) or a float, directions (P,3)."""
    s, mask = specular_lobe(normals, roughness, specular, light, view)
    if isinstance(albedo, torch.Tensor):
        if albedo.shape != normals.shape:
            raise ValueError(f"albedo must be (B,3,H,W) like normals {tuple(normals.shape)}, got {tuple(albedo.shape)}")
        diffuse = albedo[:, None] / math.pi
    else:
        diffuse = torch.full((1, 1, 3, 1, 1), float(albedo) / math.pi, dtype=normals.dtype, device=normals.device)
    return torch.where(mask[:, :, None], diffuse + s[:, :, None], 0.0)


def brdf_grey(normals: torch.Tensor, roughness: torch.Tensor, specular: torch.Tensor,
              light: torch.Tensor, view: torch.Tensor, *, albedo: float = GREY_ALBEDO) -> torch.Tensor:
    """One channel (B,P,H,W) of `brdf` for a constant grey albedo (F0 is scalar, so all three agree)."""
    s, mask = specular_lobe(normals, roughness, specular, light, view)
    return torch.where(mask, albedo / math.pi + s, 0.0)


def render(normals: torch.Tensor, roughness: torch.Tensor, specular: torch.Tensor,
           albedo: torch.Tensor | float, light: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """The image under a unit light: brdf · max(n·l, 0), (B,P,3,H,W)."""
    f = brdf(normals, roughness, specular, albedo, light, view)
    nl = torch.einsum("bchw,pc->bphw", normals, light.to(normals)).clamp_min(0.0)
    return f * nl[:, :, None]
