"""The textures of an exported swatch: what each holds, how it is encoded, and writing them.

Our maps (`umat_al.maps`) become PNGs whose conventions are stated in their own metadata
(`umat_al.export` says which engine reads which).  `Encoding` is what a lab chooses of them:

- `bits`: 16 (default) or 8 per channel.  8-bit is what most engines upload anyway; it rounds
  roughness and specular to 1/255 and normals to about 0.45° (the tests bound both).
- `normals`: the normal map's convention.  "opengl" (default, ours: +Y up the image; glTF,
  MaterialX, Blender, Mitsuba) or "directx" (+Y down the image, the green channel inverted:
  Unreal, Substance's default, 3ds Max).  Only CODE_normal.png changes; the glTF asset keeps an
  OpenGL normal texture of its own (its spec fixes +Y up), the MaterialX graph flips the green
  back before its `normalmap`, and the `maps` EXR stays in the project's convention (OpenGL).

Textures of one swatch (`write_textures`, in its folder), CODE its code:

    CODE_basecolor.png            the scan, sRGB-encoded (tagged sRGB): base colour, metalness 0
    CODE_normal.png               rgb = (n + 1)/2, tangent space, OpenGL +Y (or DirectX -Y)
    CODE_roughness.png            r, grey, alpha = r^2
    CODE_specular.png             s, grey, linear, F0 = 0.08 s
    CODE_gltf_specularcolor.png   glTF only: s sRGB-encoded (tagged sRGB), as KHR_materials_specular
                                  defines specularColorTexture, so that its decoding is s again
    CODE_gltf_normal.png          glTF only, with normals "directx": the OpenGL normal map glTF requires
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import OpenImageIO as oiio

from umat_al import __version__, io, mapio
from umat_al.errors import UmatError
from umat_al.maps import CHANNELS, MAP_BY_NAME, MAP_TAGS, MapStack

#: F0 = SPECULAR_F0 · specular, as `umat_al.render` (kept here so this module needs no torch).
SPECULAR_F0 = 0.08
#: The scanner resolution a swatch without a PPI tag is taken to have (the paper's scans).
DEFAULT_PPI = 1000.0
SOFTWARE = f"umat-al {__version__}"
BITS = (16, 8)
NORMAL_CONVENTIONS = ("opengl", "directx")

_NORMAL_WORDS = {
    "opengl": "tangent-space normal, OpenGL +Y (+X right, +Y up the image, +Z out of the surface)",
    "directx": "tangent-space normal, DirectX -Y (+X right, +Y down the image, +Z out of the surface; "
               "the OpenGL map with its green channel inverted)",
}
DESCRIPTIONS = {
    "basecolor": "base colour (diffuse albedo) = the flatbed scan, sRGB-encoded; metalness 0",
    "normal": _NORMAL_WORDS["opengl"] + "; rgb = (n + 1) / 2; data, not colour",
    "roughness": "GGX roughness r, linear: alpha = r^2 (glTF roughness, standard_surface specular_roughness, "
                 "Mitsuba principled roughness); data, not colour",
    "specular": "specular level s, linear: F0 = 0.08 * s, IOR = (1 + sqrt(F0)) / (1 - sqrt(F0)) "
                "(Mitsuba principled specular); data, not colour",
}
TEXTURES = tuple(DESCRIPTIONS)
#: The textures only the glTF asset reads (`gltf_textures` says which a swatch has).
GLTF_DESCRIPTIONS = {
    "gltf_specularcolor": "glTF KHR_materials_specular specularColorTexture: specular level s, sRGB-encoded "
                          "as the extension defines it (decoded: s; with KHR_materials_ior 1.7888, F0 = 0.08 * s)",
    "gltf_normal": _NORMAL_WORDS["opengl"] + " as glTF requires; rgb = (n + 1) / 2; data, not colour",
}


class BadExport(UmatError):
    """A written MaterialX or glTF document that its own library refuses."""


class BadEncoding(UmatError):
    """A --bits or --normal-convention that is not one of the choices."""


@dataclass(frozen=True)
class Encoding:
    """How the textures are written: bits per channel, and the normal map's convention."""

    bits: int = 16
    normals: str = "opengl"

    def __post_init__(self) -> None:
        if self.bits not in BITS:
            raise BadEncoding(f"--bits {self.bits}: expected {' or '.join(map(str, BITS))}")
        if self.normals not in NORMAL_CONVENTIONS:
            raise BadEncoding(f"--normal-convention {self.normals!r}: expected {' or '.join(NORMAL_CONVENTIONS)}")

    def as_dict(self) -> dict[str, Any]:
        return {"bits": self.bits, "normal_convention": self.normals}


def parse_normal_convention(text: str) -> str:
    """'DirectX' -> 'directx'; anything else than NORMAL_CONVENTIONS is BadEncoding naming the option."""
    name = text.strip().lower()
    return Encoding(normals=name).normals


def descriptions(encoding: Encoding = Encoding()) -> dict[str, str]:
    """Each texture's convention in words, as written into it (ImageDescription) and material.json."""
    words = dict(DESCRIPTIONS)
    words["normal"] = _NORMAL_WORDS[encoding.normals] + "; rgb = (n + 1) / 2; data, not colour"
    return words


@dataclass(frozen=True, eq=False)
class Swatch:
    """What one material exports: its scan as base colour (3,H,W) linear, its maps, its PPI, and
    `source`, where the maps came from (JSON-ready: measured or predicted, by what)."""

    code: str
    base_color: np.ndarray
    maps: MapStack
    ppi: float | None = None
    source: dict[str, Any] = field(default_factory=dict)


# --- the conversions ------------------------------------------------------------------------------

def f0_of(specular: np.ndarray | float) -> np.ndarray | float:
    """Reflectance at normal incidence of our specular level: F0 = 0.08 · s."""
    return SPECULAR_F0 * specular


def ior_of(f0: np.ndarray | float) -> np.ndarray | float:
    """The dielectric index of refraction with that F0: (1 + √F0)/(1 − √F0)."""
    root = np.sqrt(f0)
    return (1.0 + root) / (1.0 - root)


def specular_of_ior(ior: np.ndarray | float) -> np.ndarray | float:
    """Back from an index of refraction to our specular level: ((η − 1)/(η + 1))² / 0.08."""
    return ((ior - 1.0) / (ior + 1.0)) ** 2 / SPECULAR_F0


def size_m(swatch: Swatch) -> tuple[float, float]:
    """(width, height) of the swatch in metres, from its PPI (DEFAULT_PPI where it has none)."""
    h, w = swatch.maps.size
    inch = 0.0254 / (swatch.ppi or DEFAULT_PPI)
    return w * inch, h * inch


# --- textures -------------------------------------------------------------------------------------

def texture_name(code: str, texture: str) -> str:
    """CODE_normal.png…: mapio's per-map names, so `mapio.read_maps` reads the three maps back."""
    return f"{code}_{texture}.png"


def _spec(arr: np.ndarray, fmt: str, bits: int, swatch: Swatch, texture: str, colour: str, description: str):
    """The OIIO spec of one texture: its colour tag, its convention in words, what it is of which swatch."""
    spec = io.oiio_spec(arr, fmt, bits)
    spec.attribute("oiio:ColorSpace", colour)
    spec.attribute("ImageDescription", description)
    spec.attribute("Software", SOFTWARE)
    spec.attribute("DocumentName", f"{swatch.code} {texture}")
    spec.attribute("umat-al:map", texture)
    spec.attribute("umat-al:code", swatch.code)
    spec.attribute("umat-al:source", str(swatch.source.get("kind", "")))
    if swatch.ppi:
        spec.attribute("XResolution", float(swatch.ppi))
        spec.attribute("YResolution", float(swatch.ppi))
        spec.attribute("ResolutionUnit", "in")
    return spec


def _write_png(path: Path, arr: np.ndarray, swatch: Swatch, texture: str, description: str, *, srgb: bool,
               bits: int, normals: str | None = None) -> Path:
    """A PNG of (C,H,W) in [0,1]: sRGB-encoded and tagged, or data with no colour tag."""
    arr = np.clip(arr, 0.0, 1.0)
    spec = _spec(arr, "png", bits, swatch, texture, "srgb_rec709_scene" if srgb else "raw", description)
    if normals is not None:
        spec.attribute("umat-al:normal-convention", normals)
    return io.write_oiio(path, "png", spec, io.quantise(io.linear_to_srgb(arr) if srgb else arr, bits, "png"))


def in_convention(normals: np.ndarray, convention: str) -> np.ndarray:
    """(3,H,W) unit normals, ours (OpenGL +Y), in `convention`: directx negates n_y (its own inverse)."""
    if convention == "directx":
        return normals * np.array([1.0, -1.0, 1.0], normals.dtype)[:, None, None]
    return normals


def _checked_maps(swatch: Swatch) -> MapStack:
    maps = swatch.maps.validate(swatch.code)
    if swatch.base_color.shape != maps.normals.shape:
        raise UmatError(f"{swatch.code}: scan is {swatch.base_color.shape[1:]} but its maps are {maps.size}")
    return maps


def write_textures(folder: Path, swatch: Swatch, encoding: Encoding = Encoding()) -> dict[str, Path]:
    """The four PNGs of a swatch in `folder` (made if missing), by texture name."""
    maps = _checked_maps(swatch)
    planes = {"basecolor": swatch.base_color,
              **{m.tag: m.encode(in_convention(arr, encoding.normals) if m.vector else arr)
                 for m, arr in maps.arrays()}}
    words = descriptions(encoding)
    folder.mkdir(parents=True, exist_ok=True)
    return {name: _write_png(folder / texture_name(swatch.code, name), arr, swatch, name, words[name],
                             srgb=name == "basecolor", bits=encoding.bits,
                             normals=encoding.normals if name == "normal" else None)
            for name, arr in planes.items()}


def gltf_textures(encoding: Encoding = Encoding()) -> tuple[str, ...]:
    """The glTF-only textures a swatch exported with `encoding` has."""
    return ("gltf_specularcolor",) + (("gltf_normal",) if encoding.normals != "opengl" else ())


def write_gltf_textures(folder: Path, swatch: Swatch, encoding: Encoding = Encoding()) -> dict[str, Path]:
    """The textures only glTF reads (`gltf_textures`): the sRGB-encoded specular colour, and an
    OpenGL normal map where CODE_normal.png is DirectX."""
    maps = _checked_maps(swatch)
    planes = {"gltf_specularcolor": maps.specular, "gltf_normal": MAP_BY_NAME["normals"].encode(maps.normals)}
    folder.mkdir(parents=True, exist_ok=True)
    return {name: _write_png(folder / texture_name(swatch.code, name), planes[name], swatch, name,
                             GLTF_DESCRIPTIONS[name], srgb=name == "gltf_specularcolor", bits=encoding.bits,
                             normals="opengl" if name == "gltf_normal" else None)
            for name in gltf_textures(encoding)}


def write_sigma_textures(folder: Path, swatch: Swatch, sigma: dict[str, np.ndarray],
                         encoding: Encoding = Encoding()) -> dict[str, Path]:
    """CODE_sigma_{tag}.png of a predicted swatch: each map's MC-Dropout σ (`umat_al.infer`'s, name ->
    (1,H,W), a pixel-wise std as `umat_al.uncertainty` defines it) as it is, clipped to [0, 1], in
    16-bit grey data PNGs whatever `encoding.bits` (a σ of 0.01 is 2.5 codes at 8 bits); by name."""
    written = {}
    for m, _ in swatch.maps.arrays():
        if m.name not in sigma:
            continue
        name = f"sigma_{m.tag}"
        words = (f"MC-Dropout sigma of the predicted {m.name} map, per pixel, linear, as it is (not scaled); "
                 f"data, not colour")
        written[name] = _write_png(folder / texture_name(swatch.code, name), sigma[m.name].astype(np.float32), swatch,
                                   name, words, srgb=False, bits=16)  # σ is small: 8 bits would flatten it
    return written


def write_exr(path: Path, swatch: Swatch) -> Path:
    """The float32 stack as `umat_al.mapio` reads it (channels CHANNELS), with the conventions
    (normals always ours, OpenGL +Y, whatever the textures' `Encoding`)."""
    arr = swatch.maps.validate(swatch.code).to_array()
    words = "; ".join(f"{k}: {DESCRIPTIONS[k]}" for k in MAP_TAGS)
    spec = _spec(arr, "openexr", 32, swatch, "stack", "raw", words.replace("rgb = (n + 1) / 2", "n as is"))
    spec.channelnames = CHANNELS
    spec.attribute("compression", "zip")
    spec.attribute("umat-al:normal-convention", "opengl")
    return io.write_oiio(path, "openexr", spec, io.quantise(arr, 32, "openexr"))


def normal_convention_of(path: str | Path) -> str:
    """The convention a normal texture states (`umat-al:normal-convention`); opengl where it states none."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise UmatError(f"{path}: cannot open it ({oiio.geterror()})")
    convention = inp.spec().get_string_attribute("umat-al:normal-convention") or "opengl"
    inp.close()
    return convention


def read_swatch(folder: str | Path, code: str) -> tuple[np.ndarray, MapStack]:
    """(base colour (3,H,W) linear, maps in our convention) read back from `write_textures`' files
    (a DirectX normal map, as its metadata says, flipped back)."""
    folder = Path(folder)
    base = io.read_scan(folder / texture_name(code, "basecolor")).rgb
    maps = mapio.read_maps(folder / texture_name(code, MAP_TAGS[0]))
    convention = normal_convention_of(folder / texture_name(code, "normal"))
    if convention != "opengl":
        maps = MapStack(in_convention(maps.normals, convention), maps.roughness, maps.specular)
    return base, maps
