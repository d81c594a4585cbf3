"""A preview of an exported swatch rendered by a real render engine: Mitsuba 3, `scalar_rgb`, on the CPU.

The scene: a draped cloth (a sheet with folds that deepen towards its hem) facing the camera, lit
by an environment map built here (a sky that is brighter overhead, and a soft box up to the
left of the camera, so a glossy yarn shows a highlight and the relief of the normal map shows in
its shading).  The cloth's BSDF is fed by the files `umat_al.export.write_textures` wrote:

    normalmap(CODE_normal.png, raw)
      └ blendbsdf(weight = CODE_specular.png, raw)
          ├ principled(base_color = CODE_basecolor.png (sRGB), roughness = CODE_roughness.png, specular = 0)
          └ principled(… the same …, specular = 1)

Mitsuba's principled BSDF has our f at normal incidence exactly when its `roughness` is our
roughness and its `specular` our specular (both square roughness into the GGX α; both take
F0 = 0.08 · specular; at l = v = n its Disney diffuse is base_color/π), but it takes `specular`
as one number for the whole surface.  Its specular lobe at normal incidence is linear in F0, so
blending specular 0 and 1 by the specular map keeps that agreement pixel by pixel (off the
normal the blend is within 1 % of principled(s) up to 30°; toward grazing angles its dielectric
Fresnel at η = 1 reflects less).

Orientation: Mitsuba's normal map frame has +X along ∂p/∂u and +Y = n × ∂p/∂u, and its bitmaps
put the image's top row at v = 0.  The cloth's u runs to the right and v down, so the texture is
upright on it and +Y of our (OpenGL) normals points up the image, as in `umat_al.render`.  The
texture repeats so that a texel covers about one pixel of the preview.

The render is linear radiance (3,H,W); `write_preview` puts one or more of them side by side
(predicted | measured), each labelled, in an 8-bit sRGB PNG.  Mitsuba is an optional dependency
(`pip install -e '.[render]'`), imported only when a preview is asked for.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from umat_al import io
from umat_al.errors import UmatError
from umat_al.export import texture_name

VARIANT = "scalar_rgb"
INSTALL = "pip install -e '.[render]'"
#: Side of one preview panel, px, and Mitsuba samples per pixel: a few seconds per swatch on a CPU.
SIZE = 192
SPP = 32
#: Radiance of the sky overhead, at the horizon and below it, and of the soft box.
SKY = (0.25, 0.12, 0.05)
SOFTBOX = 9.0
SOFTBOX_DIRECTION = (-0.6, 0.45, 0.66)  # up to the left of the camera, which looks down -Z
SOFTBOX_RADIUS_DEG = 15.0
#: Texels per preview pixel the texture repeat aims at.
TEXEL_PER_PIXEL = 1.0


class RenderEngineMissing(UmatError):
    """Mitsuba 3, the optional render engine of the previews, is not installed."""


def mitsuba():
    """The mitsuba module in the `scalar_rgb` variant, or RenderEngineMissing saying how to install it."""
    try:
        import mitsuba as mi
    except ImportError:
        raise RenderEngineMissing(f"previews are rendered by Mitsuba 3, which is not installed here: {INSTALL} "
                                  f"(or leave out --preview)") from None
    mi.set_variant(VARIANT)
    return mi


def version() -> str | None:
    """Mitsuba's version, or None where it is not installed."""
    try:
        import mitsuba as mi
    except ImportError:
        return None
    return mi.__version__


def _directions(height: int, width: int) -> np.ndarray:
    """(H,W,3) unit directions of an equirectangular map as Mitsuba's envmap reads it: row 0 is +Y,
    column u is the azimuth φ = 2πu from −Z towards +X."""
    theta = (np.arange(height) + 0.5) / height * math.pi
    phi = (np.arange(width) + 0.5) / width * 2 * math.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], axis=-1)


def studio(height: int = 64, width: int = 128) -> np.ndarray:
    """(H,W,3) float32 radiance of the environment: the sky gradient and the soft box."""
    d = _directions(height, width)
    up = d[..., 1]
    overhead, horizon, ground = SKY
    below = horizon + (ground - horizon) * np.minimum(-4.0 * up, 1.0)  # the ground from 15° under the horizon
    sky = np.where(up > 0, horizon + (overhead - horizon) * up, below)
    box = np.asarray(SOFTBOX_DIRECTION) / np.linalg.norm(SOFTBOX_DIRECTION)
    inside = d @ box > math.cos(math.radians(SOFTBOX_RADIUS_DEG))
    radiance = np.where(inside, SOFTBOX, sky)
    return np.repeat(radiance[..., None], 3, axis=-1).astype(np.float32)


def cloth(mi, *, tiles: float, drape: float = 1.0, n: int = 48) -> Any:
    """A 2 x 2 sheet hanging in the xy plane facing +Z, folds along x that deepen towards its hem
    (−y), `drape` times as deep (0: flat), as a Mitsuba mesh with vertex normals and UVs (u right,
    v down, `tiles` repeats across)."""
    s = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(s, s[::-1])  # row 0 at the top (y = 1)
    amp = 0.03 + 0.14 * ((1.0 - y) / 2) ** 1.5
    z = drape * (amp * np.sin(2.6 * math.pi * x + 0.8 * y) - 0.25 * ((1.0 + y) / 2) ** 2)  # the top leans back
    dz_dy, dz_dx = np.gradient(z, s[::-1], s)
    normals = np.stack([-dz_dx, -dz_dy, np.ones_like(z)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    uv = np.stack([(x + 1) / 2 * tiles, (1 - y) / 2 * tiles], axis=-1)
    quads = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([quads, quads + n, quads + n + 1], 1),
                            np.stack([quads, quads + n + 1, quads + 1], 1)])
    mesh = mi.Mesh("cloth", n * n, len(faces), has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.stack([x, y, z], axis=-1).astype(np.float32).ravel()
    params["vertex_normals"] = normals.astype(np.float32).ravel()
    params["vertex_texcoords"] = uv.astype(np.float32).ravel()
    params["faces"] = faces.astype(np.uint32).ravel()
    params.update()
    return mesh


def swatch_bsdf(folder: Path, code: str) -> dict[str, Any]:
    """The cloth's BSDF (module docstring) as a Mitsuba dict, reading the exported textures."""

    def bitmap(texture: str, *, raw: bool = True) -> dict[str, Any]:
        return {"type": "bitmap", "filename": str(folder / texture_name(code, texture)), "raw": raw,
                "filter_type": "bilinear", "wrap_mode": "repeat"}

    def principled(specular: float) -> dict[str, Any]:
        return {"type": "principled", "base_color": bitmap("basecolor", raw=False),
                "roughness": bitmap("roughness"), "metallic": 0.0, "specular": specular}

    return {"type": "normalmap", "normalmap": bitmap("normal"),
            "bsdf": {"type": "blendbsdf", "weight": bitmap("specular"), "bsdf_0": principled(0.0),
                     "bsdf_1": principled(1.0)}}


def tiles_for(width_px: int, size: int) -> float:
    """How many times the texture repeats across the cloth so that a texel is about a preview pixel."""
    return max(1.0, round(0.8 * size / (TEXEL_PER_PIXEL * width_px)))


def render(folder: str | Path, code: str, *, size: int = SIZE, spp: int = SPP, seed: int = 0) -> np.ndarray:
    """(3,size,size) float32 linear radiance of the swatch's exported textures in `folder` on the cloth."""
    mi = mitsuba()
    folder = Path(folder)
    width = io.read_scan(folder / texture_name(code, "basecolor")).rgb.shape[2]
    mesh = cloth(mi, tiles=tiles_for(width, size))
    mesh.set_bsdf(mi.load_dict(swatch_bsdf(folder, code)))
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 38.0,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0.0, 0.9, 3.4], target=[0.0, -0.05, 0.0],
                                                             up=[0.0, 1.0, 0.0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "gaussian"}},
                   "sampler": {"type": "independent", "sample_count": spp, "seed": seed}},
        "cloth": mesh,
        "environment": {"type": "envmap", "bitmap": mi.Bitmap(studio())},
    })
    image = np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)
    return np.ascontiguousarray(image.transpose(2, 0, 1))


def side_by_side(panels: list[np.ndarray], labels: list[str], *, gap: int = 4, band: int = 18) -> np.ndarray:
    """(3,H+band,W) display values (sRGB-encoded, in [0,1]): the renders (linear, clipped at 1) next
    to each other with a white gap, each with its label above it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = panels[0].shape[1:]
    spacer = np.ones((3, h, gap), dtype=np.float32)
    shown = [io.linear_to_srgb(np.clip(p, 0.0, 1.0)) for p in panels]
    row = np.concatenate([part for p in shown for part in (spacer, p)][1:], axis=2)
    width, height = row.shape[2], h + band
    # Agg floors the figure's size in px: half a pixel more keeps float rounding from losing one.
    fig = Figure(figsize=((width + 0.5) / 100, (height + 0.5) / 100), dpi=100, facecolor="white")
    fig.figimage(row.transpose(1, 2, 0), xo=0, yo=0, origin="upper")
    for i, label in enumerate(labels):
        fig.text((i * (w + gap) + w / 2) / width, 1 - band / 2 / height, label, ha="center", va="center",
                 fontsize=9, color="#333333")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba(), dtype=np.float32)[:height, :width, :3] / 255.0
    return np.ascontiguousarray(rgba.transpose(2, 0, 1))


def write_preview(path: str | Path, panels: list[np.ndarray], labels: list[str]) -> Path:
    """The renders side by side (left to right as given), labelled, as an 8-bit sRGB PNG."""
    return io.write_preview(Path(path), side_by_side(panels, labels), srgb=False)
