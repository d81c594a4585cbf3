"""A simulated flatbed scan: the scanner's near-diffuse lamp over the material's microgeometry.

The lamp is a tube along the scan line (image x) beside the sensor line: seen from a pixel it
is a fan of directions spread along x, tilted LAMP_TILT_DEG towards +Y (up the image), plus a
weaker reflector on the other side: light mostly from above, with the slight directional bias a
CCD/CIS scanner has.  The sensor looks straight down (view = +Z).

scan = albedo * shading * AO + leak,   shading = sum_k w_k max(n.l_k, 0) / sum_k w_k l_k.z
(1 on a flat surface, so a flat white Lambertian scans as 1), AO from the height field's cavities,
and leak = LEAK * pi * sum_k w_k s_k(n.l_k) / sum_k w_k l_k.z the GGX specular lobe of
`umat_al.render` (`brdf_grey` with albedo 0: `render` less its diffuse term) under the same lamp (strong on glossy satin yarns, ~0 on fleece).
Then the optics' slight blur, shot + read noise, clipped to [0,1].
"""

from __future__ import annotations

import numpy as np

from umat_al.maps import MapStack
from umat_al.synth.heightfields import blur

LAMP_TILT_DEG = 22.0
FAN_DEG = (-30.0, 0.0, 30.0)
REFLECTOR = 0.6  # weight of the fan reflected from the other side (-Y)
LEAK = 0.5  # scale on the GGX lobe (1: as modelled); 0.5 keeps scans near-diffuse, as the paper finds them
AO_PER_PX = 0.15  # occlusion per px of cavity depth
OPTICS_BLUR_PX = 0.5
SHOT_NOISE = 4e-5  # variance per unit signal
READ_NOISE = 1.5e-3  # std


def lamp() -> tuple[np.ndarray, np.ndarray]:
    """The lamp's directions (P,3), unit, tangent frame, and their weights (P,)."""
    tz = np.tan(np.deg2rad(LAMP_TILT_DEG))
    dirs, weights = [], []
    for side, weight in ((1.0, 1.0), (-1.0, REFLECTOR)):
        for fan in FAN_DEG:
            d = np.array([np.tan(np.deg2rad(fan)), side * tz, 1.0])
            dirs.append(d / np.linalg.norm(d))
            weights.append(weight)
    return np.asarray(dirs, np.float32), np.asarray(weights, np.float32)


def ambient_occlusion(height: np.ndarray) -> np.ndarray:
    """(H,W) in (0,1]: darker where the surface lies below its neighbourhood (yarn gaps, creases)."""
    cavity = sum(np.clip(blur(height, s) - height, 0, None) for s in (1.5, 4.0, 10.0)) / 3.0
    return np.exp(-AO_PER_PX * cavity).astype(np.float32)


def specular_leak(maps: MapStack, dirs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(H,W): the lamp's GGX specular reflection towards the sensor, on the scan's scale."""
    import torch

    from umat_al.render import brdf_grey

    n = torch.from_numpy(np.ascontiguousarray(maps.normals))[None]
    r = torch.from_numpy(np.ascontiguousarray(maps.roughness))[None]
    s = torch.from_numpy(np.ascontiguousarray(maps.specular))[None]
    light = torch.from_numpy(dirs)
    view = torch.tensor([[0.0, 0.0, 1.0]]).expand_as(light).contiguous()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one image's tensors are small: a thread pool only adds hand-offs
    try:
        with torch.no_grad():  # render() without its diffuse term, on one channel (F0 is grey)
            spec = brdf_grey(n, r, s, light, view, albedo=0.0)[0]
            spec = spec * torch.einsum("chw,pc->phw", n[0], light).clamp_min(0.0)  # (P,H,W)
            total = torch.einsum("p,phw->hw", torch.from_numpy(weights), spec).numpy()
    finally:
        torch.set_num_threads(threads)
    return (np.pi * LEAK / float((weights * dirs[:, 2]).sum()) * total).astype(np.float32)


def simulate_scan(albedo: np.ndarray, maps: MapStack, height: np.ndarray, *,
                  rng: np.random.Generator) -> np.ndarray:
    """The flatbed image (3,H,W) float32 linear in [0,1] of a material (see module docstring)."""
    if albedo.ndim != 3 or albedo.shape[0] != 3 or albedo.shape[1:] != maps.size or height.shape != maps.size:
        raise ValueError(f"albedo {albedo.shape}, height {height.shape} and maps {maps.size} disagree; "
                         f"expected (3,H,W), (H,W) and (H,W)")
    dirs, weights = lamp()
    ndotl = np.clip(np.einsum("pc,chw->phw", dirs, maps.normals), 0, None)
    shading = np.einsum("p,phw->hw", weights, ndotl) / float((weights * dirs[:, 2]).sum())
    clean = albedo * (shading * ambient_occlusion(height))[None] + specular_leak(maps, dirs, weights)[None]
    clean = np.stack([blur(c, OPTICS_BLUR_PX) for c in clean])
    sigma = np.sqrt(SHOT_NOISE * np.clip(clean, 0, None) + READ_NOISE**2)
    noisy = clean + sigma * rng.standard_normal(clean.shape).astype(np.float32)
    return np.clip(noisy, 0.0, 1.0).astype(np.float32)
