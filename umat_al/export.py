"""A digitised swatch as files a render engine reads: textures, a MaterialX document, a glTF material.

What the maps mean here (`umat_al.render`): f = X/π + D·G·F / (4 (n·l)(n·v)), isotropic GGX with
α = roughness², separable Smith G, Schlick F with F0 = 0.08 · specular; X, the diffuse albedo, is
the scan (linear RGB), as in `umat_al.prediction_files.relight`.  Every target model below is a metallic-0
dielectric with a diffuse base and one GGX lobe, so the conversion is:

- base colour: the scan -> standard_surface base_color (base = 1), glTF baseColorTexture, Mitsuba
  principled base_color; metalness 0 everywhere.
- roughness r (α = r²) -> specular_roughness = r, glTF roughness = r (metallicRoughnessTexture G),
  principled roughness = r.
- specular s (F0 = 0.08 s) -> specular_IOR = ior(0.08 s); glTF KHR_materials_ior η = ior(0.08) =
  1.7888 with KHR_materials_specular specularColorTexture = sRGB(s) (that texture is sRGB-encoded
  by the extension's definition, so it decodes to s); principled specular = s.
- normals (OpenGL +Y, stored (n + 1)/2; DirectX -Y with `Encoding(normals="directx")`) ->
  MaterialX normalmap, glTF normalTexture (always OpenGL +Y), Mitsuba's normalmap BSDF.

All four use α = r² (standard_surface and glTF define their roughness so; Mitsuba squares it too),
so roughness is written as it is.  A dielectric's reflectance at normal incidence is
F0 = ((η − 1)/(η + 1))², so ior(F0) = (1 + √F0)/(1 − √F0): specular_IOR runs from 1 (s = 0) to
1.7888 (s = 1), computed per pixel in the MaterialX graph from the specular texture.  glTF's
KHR_materials_specular multiplies the F0 of KHR_materials_ior's η by specularColor, so
η = ior(0.08) = 1.7888 and specularColor = s give F0 = 0.08 s, up to the texture's quantisation.
Mitsuba's principled takes `specular` with the same F0 = 0.08 · specular, but only as a constant:
`umat_al.preview` blends specular 0 and 1 by the map.  At normal incidence (l = v = n) Mitsuba's principled equals our f
(the tests check it).  standard_surface and glTF layer the specular lobe over the diffuse base and
dim the base by about the light the lobe took, F0 at normal incidence (ours adds the two), so
their diffuse is up to 8 % darker (s = 1; 4 % at s = 0.5).  Towards grazing angles all three use
the exact dielectric Fresnel where ours uses Schlick's, and part from ours; roughness below
0.045 renders as 0.045 in ours (`render.ALPHA_MIN`).

The concepts live in their own modules, all re-exported here: `umat_al.export_textures` (the
swatch, the conversions, the textures and their `Encoding`: bits, normal convention),
`umat_al.export_mtlx` (MaterialX), `umat_al.export_gltf` (glTF and .glb).  This module writes one
swatch's folder (`write_swatch`) and its material.json:

    CODE_*.png           the textures (`umat_al.export_textures` lists them)
    CODE.mtlx            "materialx": standard_surface through a node graph of the textures
    CODE.gltf            "gltf": the material on a quad of the swatch's size (PPI), buffers inline
    CODE.glb             "glb": the same asset in one binary file, its textures inside
    CODE.exr             "maps": the float32 stack in `umat_al.mapio`'s channels (`import measurements` reads it)
    material.json        where the maps came from, the conventions and encoding, the files, the checks

`read_swatch` reads the textures back (the round trip the tests check); `check_mtlx` and
`check_gltf` load a document with its own library where installed (`pip install -e '.[export]'`).
"""

from __future__ import annotations

import json
from pathlib import Path

from umat_al import io
from umat_al.errors import UmatError
from umat_al.export_gltf import GLTF_IOR, check_gltf, gltf_document, gltf_images, write_glb, write_gltf
from umat_al.export_mtlx import check_mtlx, mtlx_document, mtlx_name, write_mtlx
from umat_al.export_textures import (BITS, DEFAULT_PPI, DESCRIPTIONS, GLTF_DESCRIPTIONS, NORMAL_CONVENTIONS,
                                     SOFTWARE, SPECULAR_F0, TEXTURES, BadEncoding, BadExport, Encoding, Swatch,
                                     descriptions, f0_of, gltf_textures, ior_of, parse_normal_convention, read_swatch,
                                     size_m, specular_of_ior, texture_name, write_exr, write_gltf_textures,
                                     write_sigma_textures, write_textures)

__all__ = ["BITS", "DEFAULT_PPI", "DESCRIPTIONS", "FORMATS", "GLTF_DESCRIPTIONS", "GLTF_IOR", "MATERIAL_JSON",
           "NORMAL_CONVENTIONS", "SOFTWARE", "SPECULAR_F0", "TEXTURES", "BadEncoding", "BadExport", "Encoding",
           "Swatch", "UnknownFormat", "check_gltf", "check_mtlx", "descriptions", "f0_of", "gltf_document",
           "gltf_images", "gltf_textures", "ior_of", "mtlx_document", "mtlx_name", "parse_formats",
           "parse_normal_convention", "read_swatch", "size_m", "specular_of_ior", "texture_name", "write_exr",
           "write_glb", "write_gltf", "write_gltf_textures", "write_mtlx", "write_record", "write_sigma_textures",
           "write_swatch", "write_textures"]

FORMATS = ("materialx", "gltf", "glb", "maps")
MATERIAL_JSON = "material.json"


class UnknownFormat(UmatError):
    """An export format that is not one of FORMATS."""


def parse_formats(text: str) -> tuple[str, ...]:
    """'materialx,gltf' -> ('materialx', 'gltf'); an unknown name is UnknownFormat."""
    names = tuple(dict.fromkeys(n.strip().lower() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise UnknownFormat(f"--format {text!r}: {'unknown format ' + ', '.join(map(repr, bad)) if bad else 'empty'}; "
                            f"expected one or more of {', '.join(FORMATS)} (comma-separated)")
    return names


def _checked(version: str | None, library: str) -> str:
    """What material.json says of a document's check."""
    return (f"loaded back by {version}" if version else
            f"not loaded back: {library} is not installed (pip install -e '.[export]')")


def write_swatch(folder: str | Path, swatch: Swatch, formats: tuple[str, ...] = ("materialx", "gltf"),
                 encoding: Encoding = Encoding(), *, sigma: dict | None = None, extra: dict | None = None) -> dict:
    """Everything `formats` asks for of one swatch in `folder` (made if missing), textures as
    `encoding` says (with `sigma`, a prediction's σ maps by map name, their textures too),
    documents validated where their libraries are installed; material.json records it (with
    `extra`'s keys: what the σ say).  Returns that record."""
    folder = Path(folder)
    files = [p.name for p in write_textures(folder, swatch, encoding).values()]
    words = descriptions(encoding)
    if sigma:
        files += [p.name for p in write_sigma_textures(folder, swatch, sigma, encoding).values()]
    if "gltf" in formats or "glb" in formats:
        written = write_gltf_textures(folder, swatch, encoding)
        files += [p.name for p in written.values()]
        words.update({name: GLTF_DESCRIPTIONS[name] for name in written})
    checked = {}
    documents = [("materialx", write_mtlx, check_mtlx, "MaterialX"), ("gltf", write_gltf, check_gltf, "pygltflib"),
                 ("glb", write_glb, check_gltf, "pygltflib")]
    for fmt, write, check, library in documents:
        if fmt in formats:
            path = write(folder, swatch, encoding)
            files.append(path.name)
            checked[path.name] = _checked(check(path), library)
    if "maps" in formats:
        files.append(write_exr(folder / f"{swatch.code}.exr", swatch).name)
    width, height = size_m(swatch)
    record = {"code": swatch.code, "source": swatch.source, "size_px": list(swatch.maps.size[::-1]),
              "ppi": swatch.ppi, "size_mm": [round(width * 1000, 3), round(height * 1000, 3)],
              "ppi_assumed": swatch.ppi is None, "encoding": encoding.as_dict(), "conventions": words,
              "conversions": {"roughness": "as is (alpha = r^2 in all targets)",
                              "specular_IOR": "(1 + sqrt(0.08 s)) / (1 - sqrt(0.08 s))",
                              "gltf_ior": round(GLTF_IOR, 6),
                              "gltf_specular_color": "sRGB-encode(s): KHR_materials_specular decodes "
                                                     "specularColorTexture as sRGB, so F0 = 0.08 s"},
              **(extra or {}), "files": files, "validated": checked}
    write_record(folder, record)
    return record


def write_record(folder: Path, record: dict) -> Path:
    """`folder`/material.json: what `write_swatch` wrote and why (rewritten when a preview joins it)."""
    return io.atomic_bytes(Path(folder) / MATERIAL_JSON, (json.dumps(record, indent=1) + "\n").encode())
