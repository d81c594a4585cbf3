"""A digitised swatch as files a render engine reads: 16-bit textures, a MaterialX document, a glTF material.

What the maps mean here (`umat_al.render`): f = X/π + D·G·F / (4 (n·l)(n·v)), isotropic GGX with
α = roughness², separable Smith G, Schlick F with F0 = 0.08 · specular; X, the diffuse albedo, is
the scan (linear RGB), as in `umat_al.prediction_files.relight`.  Every target model below is a metallic-0
dielectric with a diffuse base and one GGX lobe, so the conversion is:

- base colour: the scan -> standard_surface base_color (base = 1), glTF baseColorTexture, Mitsuba
  principled base_color; metalness 0 everywhere.
- roughness r (α = r²) -> specular_roughness = r, glTF roughness = r (metallicRoughnessTexture G),
  principled roughness = r.
- specular s (F0 = 0.08 s) -> specular_IOR = ior(0.08 s); glTF KHR_materials_ior η = ior(0.08) =
  1.7888 with KHR_materials_specular specularColorTexture = s; principled specular = s.
- normals (OpenGL +Y, stored (n + 1)/2) -> MaterialX normalmap, glTF normalTexture (OpenGL +Y
  too), Mitsuba's normalmap BSDF.

All four use α = r² (standard_surface and glTF define their roughness so; Mitsuba squares it too),
so roughness is written as it is.  A dielectric's reflectance at normal incidence is
F0 = ((η − 1)/(η + 1))², so ior(F0) = (1 + √F0)/(1 − √F0): specular_IOR runs from 1 (s = 0) to
1.7888 (s = 1), computed per pixel in the MaterialX graph from the specular texture.  glTF's
KHR_materials_specular multiplies the F0 of KHR_materials_ior's η by specularColor, so
η = ior(0.08) = 1.7888 and specularColor = s give F0 = 0.08 s exactly.  Mitsuba's principled takes
`specular` with the same F0 = 0.08 · specular, but only as a constant: `umat_al.preview` blends
specular 0 and 1 by the map.  At normal incidence (l = v = n) Mitsuba's principled equals our f
(the tests check it).  standard_surface and glTF layer the specular lobe over the diffuse base and
dim the base by about the light the lobe took, F0 at normal incidence (ours adds the two), so
their diffuse is up to 8 % darker (s = 1; 4 % at s = 0.5).  Towards grazing angles all three use
the exact dielectric Fresnel where ours uses Schlick's, and part from ours; roughness below
0.045 renders as 0.045 in ours (`render.ALPHA_MIN`).

Files of one swatch, in its own folder (`write_swatch`), CODE the material's code:

    CODE_basecolor.png   the scan, 16-bit sRGB-encoded (tagged sRGB): base colour, metalness 0
    CODE_normal.png      rgb = (n + 1)/2, 16-bit, tangent space, OpenGL +Y (up the image)
    CODE_roughness.png   r, 16-bit grey, α = r²
    CODE_specular.png    s, 16-bit grey, F0 = 0.08 s
    CODE.mtlx            "materialx": standard_surface through a node graph of the textures
    CODE.gltf            "gltf": the material on a quad of the swatch's size (PPI), buffers inline
    CODE.exr             "maps": the float32 stack in `umat_al.mapio`'s channels (`import measurements` reads it)
    material.json        where the maps came from, the conventions, the files

The data textures carry no colour tag (data, not colour); each texture states its convention in
its ImageDescription and `umat-al:*` attributes (PNG tEXt chunks, EXR header attributes).
`read_swatch` reads the textures back (the round trip the tests check); `check_mtlx` and
`check_gltf` load a document with its own library where installed (`pip install -e '.[export]'`).
"""

from __future__ import annotations

import base64
import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np

from umat_al import __version__, io, mapio
from umat_al.errors import UmatError
from umat_al.maps import CHANNELS, MAP_TAGS, MapStack

FORMATS = ("materialx", "gltf", "maps")
#: F0 = SPECULAR_F0 · specular, as `umat_al.render` (kept here so this module needs no torch).
SPECULAR_F0 = 0.08
#: The scanner resolution a swatch without a PPI tag is taken to have (the paper's scans).
DEFAULT_PPI = 1000.0
SOFTWARE = f"umat-al {__version__}"
MATERIAL_JSON = "material.json"

DESCRIPTIONS = {
    "basecolor": "base colour (diffuse albedo) = the flatbed scan, sRGB-encoded; metalness 0",
    "normal": "tangent-space normal, OpenGL +Y (+X right, +Y up the image, +Z out of the surface); "
              "rgb = (n + 1) / 2; data, not colour",
    "roughness": "GGX roughness r, linear: alpha = r^2 (glTF roughness, standard_surface specular_roughness, "
                 "Mitsuba principled roughness); data, not colour",
    "specular": "specular level s, linear: F0 = 0.08 * s, IOR = (1 + sqrt(F0)) / (1 - sqrt(F0)) "
                "(Mitsuba principled specular); data, not colour",
}
TEXTURES = tuple(DESCRIPTIONS)


class UnknownFormat(UmatError):
    """An export format that is not one of FORMATS."""


class BadExport(UmatError):
    """A written MaterialX or glTF document that its own library refuses."""


@dataclass(frozen=True, eq=False)
class Swatch:
    """What one material exports: its scan as base colour (3,H,W) linear, its maps, its PPI, and
    `source`, where the maps came from (JSON-ready: measured or predicted, by what)."""

    code: str
    base_color: np.ndarray
    maps: MapStack
    ppi: float | None = None
    source: dict[str, Any] = field(default_factory=dict)


def parse_formats(text: str) -> tuple[str, ...]:
    """'materialx,gltf' -> ('materialx', 'gltf'); an unknown name is UnknownFormat."""
    names = tuple(dict.fromkeys(n.strip().lower() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise UnknownFormat(f"--format {text!r}: {'unknown format ' + ', '.join(map(repr, bad)) if bad else 'empty'}; "
                            f"expected one or more of {', '.join(FORMATS)} (comma-separated)")
    return names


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


#: KHR_materials_ior's η whose F0 is 0.08; KHR_materials_specular's specularColor = s scales it.
GLTF_IOR = float(ior_of(SPECULAR_F0))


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


def _write_png(path: Path, arr: np.ndarray, swatch: Swatch, texture: str, *, srgb: bool) -> Path:
    """A 16-bit PNG of (C,H,W) in [0,1]: sRGB-encoded and tagged, or data with no colour tag."""
    arr = np.clip(arr, 0.0, 1.0)
    spec = _spec(arr, "png", 16, swatch, texture, "srgb_rec709_scene" if srgb else "raw", DESCRIPTIONS[texture])
    return io.write_oiio(path, "png", spec, io.quantise(io.linear_to_srgb(arr) if srgb else arr, 16, "png"))


def write_textures(folder: Path, swatch: Swatch) -> dict[str, Path]:
    """The four 16-bit PNGs of a swatch in `folder` (made if missing), by texture name."""
    maps = swatch.maps.validate(swatch.code)
    if swatch.base_color.shape != maps.normals.shape:
        raise UmatError(f"{swatch.code}: scan is {swatch.base_color.shape[1:]} but its maps are {maps.size}")
    planes = {"basecolor": swatch.base_color,
              **{m.tag: m.encode(arr) for m, arr in maps.arrays()}}
    folder.mkdir(parents=True, exist_ok=True)
    return {name: _write_png(folder / texture_name(swatch.code, name), arr, swatch, name, srgb=name == "basecolor")
            for name, arr in planes.items()}


def write_exr(path: Path, swatch: Swatch) -> Path:
    """The float32 stack as `umat_al.mapio` reads it (channels CHANNELS), with the conventions."""
    arr = swatch.maps.validate(swatch.code).to_array()
    words = "; ".join(f"{k}: {DESCRIPTIONS[k]}" for k in MAP_TAGS)
    spec = _spec(arr, "openexr", 32, swatch, "stack", "raw", words.replace("rgb = (n + 1) / 2", "n as is"))
    spec.channelnames = CHANNELS
    spec.attribute("compression", "zip")
    return io.write_oiio(path, "openexr", spec, io.quantise(arr, 32, "openexr"))


def read_swatch(folder: str | Path, code: str) -> tuple[np.ndarray, MapStack]:
    """(base colour (3,H,W) linear, maps) read back from the textures `write_textures` wrote."""
    folder = Path(folder)
    base = io.read_scan(folder / texture_name(code, "basecolor")).rgb
    return base, mapio.read_maps(folder / texture_name(code, MAP_TAGS[0]))


# --- MaterialX --------------------------------------------------------------------------------------

def _node(parent: ET.Element, tag: str, name: str, kind: str, **inputs: tuple[str, str]) -> ET.Element:
    """<tag name= type=> with <input name= type= value=|nodename=> children; a value "@x" links node x."""
    el = ET.SubElement(parent, tag, name=name, type=kind)
    for key, (ty, value) in inputs.items():
        attrs = {"nodename": value[1:]} if value.startswith("@") else {"value": value}
        ET.SubElement(el, "input", name=key, type=ty, **attrs)
    return el


def mtlx_name(code: str) -> str:
    """A code as a MaterialX element name, which holds letters, digits and '_' only."""
    return re.sub(r"[^A-Za-z0-9_]", "_", code)


def mtlx_document(swatch: Swatch) -> ET.ElementTree:
    """standard_surface (MaterialX 1.39) fed by a node graph of the swatch's four textures."""
    code, name = swatch.code, mtlx_name(swatch.code)
    root = ET.Element("materialx", version="1.39", colorspace="lin_rec709")
    graph = ET.SubElement(root, "nodegraph", name=f"NG_{name}")
    base = _node(graph, "image", "basecolor", "color3", file=("filename", texture_name(code, "basecolor")))
    base.find("input").set("colorspace", "srgb_texture")
    _node(graph, "image", "roughness", "float", file=("filename", texture_name(code, "roughness")))
    _node(graph, "image", "specular", "float", file=("filename", texture_name(code, "specular")))
    _node(graph, "image", "normal_texture", "vector3", file=("filename", texture_name(code, "normal")))
    _node(graph, "normalmap", "normal", "vector3", **{"in": ("vector3", "@normal_texture")})
    _node(graph, "multiply", "f0", "float", in1=("float", "@specular"), in2=("float", repr(SPECULAR_F0)))
    _node(graph, "sqrt", "sqrt_f0", "float", **{"in": ("float", "@f0")})
    _node(graph, "add", "ior_above", "float", in1=("float", "1.0"), in2=("float", "@sqrt_f0"))
    _node(graph, "subtract", "ior_below", "float", in1=("float", "1.0"), in2=("float", "@sqrt_f0"))
    _node(graph, "divide", "ior", "float", in1=("float", "@ior_above"), in2=("float", "@ior_below"))
    outputs = {"base_color_out": ("color3", "basecolor"), "roughness_out": ("float", "roughness"),
               "ior_out": ("float", "ior"), "normal_out": ("vector3", "normal")}
    for out, (ty, node) in outputs.items():
        ET.SubElement(graph, "output", name=out, type=ty, nodename=node)
    shader = _node(root, "standard_surface", f"SR_{name}", "surfaceshader", base=("float", "1.0"),
                   metalness=("float", "0.0"), specular=("float", "1.0"), specular_color=("color3", "1, 1, 1"))
    for key, (ty, out) in {"base_color": ("color3", "base_color_out"), "specular_roughness": ("float", "roughness_out"),
                           "specular_IOR": ("float", "ior_out"), "normal": ("vector3", "normal_out")}.items():
        ET.SubElement(shader, "input", name=key, type=ty, nodegraph=f"NG_{name}", output=out)
    material = ET.SubElement(root, "surfacematerial", name=f"M_{name}", type="material")
    ET.SubElement(material, "input", name="surfaceshader", type="surfaceshader", nodename=f"SR_{name}")
    ET.indent(root)
    return ET.ElementTree(root)


def write_mtlx(folder: Path, swatch: Swatch) -> Path:
    """folder/CODE.mtlx: `mtlx_document`, written atomically."""
    path = folder / f"{swatch.code}.mtlx"
    tree = mtlx_document(swatch)
    io.atomic(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))
    return path


def check_mtlx(path: str | Path) -> str | None:
    """Validate a .mtlx with MaterialX against its standard libraries; its version string, or None
    where MaterialX is not installed.  A document it refuses is BadExport."""
    try:
        import MaterialX as mx
    except ImportError:
        return None
    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, str(path))
    except mx.Exception as e:
        raise BadExport(f"{path}: MaterialX cannot read it ({e})") from None
    stdlib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), stdlib)
    doc.importLibrary(stdlib)
    valid, message = doc.validate()
    if not valid:
        raise BadExport(f"{path}: MaterialX {mx.getVersionString()} says it is invalid: {message.strip()}")
    return f"MaterialX {mx.getVersionString()}"


# --- glTF ---------------------------------------------------------------------------------------------

def _quad(width: float, height: float) -> tuple[bytes, list[dict], list[dict]]:
    """A quad facing +Z, `width` x `height` metres, UV (0,0) at its top left as glTF's images:
    the buffer, its bufferViews and accessors (POSITION, NORMAL, TANGENT, TEXCOORD_0, indices)."""
    w, h = width / 2, height / 2
    columns = {"POSITION": ([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]], "VEC3"),
               "NORMAL": ([[0, 0, 1]] * 4, "VEC3"), "TANGENT": ([[1, 0, 0, 1]] * 4, "VEC4"),
               "TEXCOORD_0": ([[0, 1], [1, 1], [1, 0], [0, 0]], "VEC2")}
    data, views, accessors = b"", [], []
    for rows, kind in columns.values():
        arr = np.asarray(rows, dtype="<f4")
        views.append({"buffer": 0, "byteOffset": len(data), "byteLength": arr.nbytes, "target": 34962})
        accessors.append({"bufferView": len(views) - 1, "componentType": 5126, "count": len(arr), "type": kind,
                          "min": arr.min(axis=0).tolist(), "max": arr.max(axis=0).tolist()})
        data += arr.tobytes()
    indices = struct.pack("<6H", 0, 1, 2, 0, 2, 3)
    views.append({"buffer": 0, "byteOffset": len(data), "byteLength": len(indices), "target": 34963})
    accessors.append({"bufferView": len(views) - 1, "componentType": 5123, "count": 6, "type": "SCALAR"})
    return data + indices, views, accessors


def size_m(swatch: Swatch) -> tuple[float, float]:
    """(width, height) of the swatch in metres, from its PPI (DEFAULT_PPI where it has none)."""
    h, w = swatch.maps.size
    inch = 0.0254 / (swatch.ppi or DEFAULT_PPI)
    return w * inch, h * inch


def gltf_document(swatch: Swatch) -> dict[str, Any]:
    """A glTF 2.0 asset: the material (metallicRoughness, KHR_materials_ior and _specular) on a quad."""
    code = swatch.code
    data, views, accessors = _quad(*size_m(swatch))
    names = ("basecolor", "normal", "roughness", "specular")
    texture = {name: {"index": i} for i, name in enumerate(names)}
    material = {
        "name": code, "doubleSided": True,
        "pbrMetallicRoughness": {"baseColorTexture": texture["basecolor"], "baseColorFactor": [1, 1, 1, 1],
                                 "metallicFactor": 0.0, "roughnessFactor": 1.0,
                                 "metallicRoughnessTexture": texture["roughness"]},
        "normalTexture": {**texture["normal"], "scale": 1.0},
        "extensions": {"KHR_materials_ior": {"ior": GLTF_IOR},
                       "KHR_materials_specular": {"specularFactor": 1.0, "specularColorFactor": [1, 1, 1],
                                                  "specularColorTexture": texture["specular"]}},
    }
    return {
        "asset": {"version": "2.0", "generator": SOFTWARE,
                  "extras": {"conventions": {k: DESCRIPTIONS[k] for k in names}, "source": swatch.source}},
        "extensionsUsed": ["KHR_materials_ior", "KHR_materials_specular"],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": code}],
        "meshes": [{"name": code, "primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2,
                                                                 "TEXCOORD_0": 3}, "indices": 4, "material": 0}]}],
        "materials": [material],
        "textures": [{"source": i, "sampler": 0} for i in range(len(names))],
        "images": [{"uri": texture_name(code, n), "mimeType": "image/png"} for n in names],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}],
        "buffers": [{"byteLength": len(data),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}],
        "bufferViews": views, "accessors": accessors,
    }


def write_gltf(folder: Path, swatch: Swatch) -> Path:
    """folder/CODE.gltf: `gltf_document` as JSON, written atomically."""
    path = folder / f"{swatch.code}.gltf"
    io.atomic_bytes(path, (json.dumps(gltf_document(swatch), indent=1) + "\n").encode())
    return path


def check_gltf(path: str | Path) -> str | None:
    """Load a .gltf back with pygltflib and check its material and images; its version string,
    or None where pygltflib is not installed.  What it cannot load or find is BadExport."""
    try:
        import pygltflib
    except ImportError:
        return None
    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises whatever its JSON decoding meets
        raise BadExport(f"{path}: pygltflib cannot load it ({type(e).__name__}: {e})") from None
    if gltf is None or gltf.asset.version != "2.0" or len(gltf.materials) != 1:
        raise BadExport(f"{path}: pygltflib finds no glTF 2.0 asset with one material")
    missing = [img.uri for img in gltf.images if not (path.parent / img.uri).is_file()]
    if missing:
        raise BadExport(f"{path}: images {', '.join(missing)} are not beside it")
    if len(gltf.binary_blob() or gltf.decode_data_uri(gltf.buffers[0].uri)) != gltf.buffers[0].byteLength:
        raise BadExport(f"{path}: its buffer does not hold {gltf.buffers[0].byteLength} bytes")
    return f"pygltflib {getattr(pygltflib, '__version__', '')}".strip()


# --- one swatch ----------------------------------------------------------------------------------------

def _checked(version: str | None, library: str) -> str:
    """What material.json says of a document's check."""
    return (f"loaded back by {version}" if version else
            f"not loaded back: {library} is not installed (pip install -e '.[export]')")


def write_swatch(folder: str | Path, swatch: Swatch, formats: tuple[str, ...] = ("materialx", "gltf")) -> dict:
    """Everything `formats` asks for of one swatch in `folder` (made if missing), documents validated
    where their libraries are installed; material.json records it.  Returns that record."""
    folder = Path(folder)
    files = [p.name for p in write_textures(folder, swatch).values()]
    checked = {}
    if "materialx" in formats:
        path = write_mtlx(folder, swatch)
        files.append(path.name)
        checked[path.name] = _checked(check_mtlx(path), "MaterialX")
    if "gltf" in formats:
        path = write_gltf(folder, swatch)
        files.append(path.name)
        checked[path.name] = _checked(check_gltf(path), "pygltflib")
    if "maps" in formats:
        files.append(write_exr(folder / f"{swatch.code}.exr", swatch).name)
    width, height = size_m(swatch)
    record = {"code": swatch.code, "source": swatch.source, "size_px": list(swatch.maps.size[::-1]),
              "ppi": swatch.ppi, "size_mm": [round(width * 1000, 3), round(height * 1000, 3)],
              "ppi_assumed": swatch.ppi is None, "conventions": DESCRIPTIONS,
              "conversions": {"roughness": "as is (alpha = r^2 in all targets)",
                              "specular_IOR": "(1 + sqrt(0.08 s)) / (1 - sqrt(0.08 s))",
                              "gltf_ior": round(GLTF_IOR, 6)},
              "files": files, "validated": checked}
    write_record(folder, record)
    return record


def write_record(folder: Path, record: dict) -> Path:
    """`folder`/material.json: what `write_swatch` wrote and why (rewritten when a preview joins it)."""
    return io.atomic_bytes(Path(folder) / MATERIAL_JSON, (json.dumps(record, indent=1) + "\n").encode())
