"""Export for render engines: the textures and their conventions, MaterialX and glTF documents (by
their structure everywhere, by their own libraries where installed), the Mitsuba preview, and
`umat-al export` on a small catalog, bad input included."""

from __future__ import annotations

import json
import math
import re
import struct
import sys
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import OpenImageIO as oiio
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from catalog.db import init_catalog
from catalog.models import Campaign, Checkpoint, Material, Round, Selection
from pipelines.campaigns import create_campaign
from pipelines.importing import import_measurements, import_scans
from umat_al import export, mapio
from umat_al.cli import app
from umat_al.maps import MapStack

CODE = "jacq.uard-01"  # '.' and '-' are fine in a code, not in a MaterialX name
runner = CliRunner()


def flat(maps: MapStack) -> MapStack:
    """The same roughness and specular with normals straight up."""
    n = np.zeros_like(maps.normals)
    n[2] = 1.0
    return MapStack(n, maps.roughness, maps.specular)


@pytest.fixture(scope="module")
def swatch() -> export.Swatch:
    from umat_al.synth.materials import generate_material

    m = generate_material("jacquard", size=64, seed=3)
    return export.Swatch(CODE, m.scan, m.maps, 1000.0, {"kind": "measured", "instrument": "test"})


@pytest.fixture(scope="module")
def written(tmp_path_factory, swatch) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("export") / CODE
    return folder, export.write_swatch(folder, swatch, export.FORMATS)


# --- conversions and textures ------------------------------------------------------------------

@pytest.mark.parametrize("s", [0.0, 0.25, 0.5, 1.0])
def test_specular_goes_to_f0_and_ior_and_back(s):
    from umat_al.render import SPECULAR_F0

    assert export.f0_of(s) == pytest.approx(SPECULAR_F0 * s)
    assert export.specular_of_ior(export.ior_of(export.f0_of(s))) == pytest.approx(s, abs=1e-12)
    assert ((export.GLTF_IOR - 1) / (export.GLTF_IOR + 1)) ** 2 * s == pytest.approx(SPECULAR_F0 * s)


def test_unknown_formats_are_named_with_the_choices():
    assert export.parse_formats("gltf, MaterialX,gltf") == ("gltf", "materialx")
    with pytest.raises(export.UnknownFormat, match=r"unknown format 'usd'.*materialx, gltf, glb, maps"):
        export.parse_formats("usd,gltf")


def test_textures_round_trip_within_16_bit_quantisation(written, swatch):
    folder, _ = written
    base, maps = export.read_swatch(folder, CODE)
    step = 1 / 65535
    truth = swatch.maps.normalised()
    assert np.abs(maps.roughness - truth.roughness).max() <= step / 2 + 1e-7
    assert np.abs(maps.specular - truth.specular).max() <= step / 2 + 1e-7
    assert np.abs(maps.normals - truth.normals).max() <= 2 * step  # (n+1)/2 quantised, then renormalised
    assert np.abs(base - swatch.base_color).max() <= 3e-4  # 16-bit sRGB codes: < 1e-4 apart in light; decoding
    assert np.abs(mapio.read_maps(folder / f"{CODE}.exr").to_array() - truth.to_array()).max() == 0.0


def _png_chunks(path: Path) -> set[bytes]:
    data, at, kinds = path.read_bytes(), 8, set()
    while at < len(data):
        length, kind = struct.unpack(">I4s", data[at:at + 8])
        kinds.add(kind)
        at += 12 + length
    return kinds


@pytest.mark.parametrize("texture, words, colour", [
    ("basecolor", "sRGB-encoded", True),
    ("normal", "OpenGL +Y", False),
    ("roughness", "alpha = r^2", False),
    ("specular", "F0 = 0.08 * s", False),
    ("gltf_specularcolor", "sRGB-encoded", True),
])
def test_each_texture_states_its_convention(written, texture, words, colour):
    path = written[0] / export.texture_name(CODE, texture)
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    inp.close()
    assert str(spec.format) == "uint16" and spec.nchannels == (3 if texture in ("basecolor", "normal") else 1)
    if texture == "normal":
        assert spec.get_string_attribute("umat-al:normal-convention") == "opengl"
    assert words in spec.get_string_attribute("ImageDescription")
    assert spec.get_string_attribute("umat-al:map") == texture and spec.get_string_attribute("umat-al:code") == CODE
    assert spec.get_float_attribute("XResolution") == 1000.0
    assert (b"sRGB" in _png_chunks(path)) == colour and (b"gAMA" in _png_chunks(path)) == colour


# --- MaterialX and glTF, by structure (no extra installed) ----------------------------------------

def _graph_value(nodes: dict[str, ET.Element], name: str, specular: float) -> float:
    """Evaluate the float node `name` of the node graph with the specular texture at `specular`."""
    node = nodes[name]
    if node.tag == "image":
        assert node.find("input").get("value") == export.texture_name(CODE, "specular")
        return specular
    ins = {i.get("name"): (_graph_value(nodes, i.get("nodename"), specular) if i.get("nodename")
                           else float(i.get("value"))) for i in node.findall("input")}
    ops = {"multiply": lambda: ins["in1"] * ins["in2"], "sqrt": lambda: math.sqrt(ins["in"]),
           "add": lambda: ins["in1"] + ins["in2"], "subtract": lambda: ins["in1"] - ins["in2"],
           "divide": lambda: ins["in1"] / ins["in2"]}
    return ops[node.tag]()


def test_mtlx_feeds_standard_surface_from_the_textures(written):
    folder, _ = written
    root = ET.parse(folder / f"{CODE}.mtlx").getroot()
    assert root.tag == "materialx" and root.get("version") == "1.39"
    assert all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", el.get("name")) for el in root.iter() if el.get("name"))
    graph = root.find("nodegraph")
    nodes = {n.get("name"): n for n in graph if n.tag != "output"}
    outputs = {o.get("name"): o.get("nodename") for o in graph.findall("output")}
    shader = {i.get("name"): i for i in root.find("standard_surface")}
    assert shader["base"].get("value") == "1.0" and shader["metalness"].get("value") == "0.0"
    assert shader["specular"].get("value") == "1.0" and shader["specular_color"].get("value") == "1, 1, 1"
    for key, texture in (("base_color", "basecolor"), ("specular_roughness", "roughness")):
        image = nodes[outputs[shader[key].get("output")]]
        assert image.tag == "image" and image.find("input").get("value") == export.texture_name(CODE, texture)
        assert (folder / image.find("input").get("value")).is_file()
    assert nodes["basecolor"].find("input").get("colorspace") == "srgb_texture"
    normal = nodes[outputs[shader["normal"].get("output")]]
    assert normal.tag == "normalmap" and nodes[normal.find("input").get("nodename")].find("input").get("value") \
        == export.texture_name(CODE, "normal")
    for s in (0.0, 0.3, 1.0):
        assert _graph_value(nodes, outputs[shader["specular_IOR"].get("output")], s) == pytest.approx(
            export.ior_of(0.08 * s))
    material = root.find("surfacematerial")
    assert material.find("input").get("nodename") == root.find("standard_surface").get("name")


def test_gltf_is_a_metallic_roughness_material_with_ior_and_specular(written, swatch):
    import base64

    folder, _ = written
    doc = json.loads((folder / f"{CODE}.gltf").read_text())
    assert doc["asset"]["version"] == "2.0"
    assert set(doc["extensionsUsed"]) == {"KHR_materials_ior", "KHR_materials_specular"}
    (material,) = doc["materials"]
    pbr = material["pbrMetallicRoughness"]

    def image_of(ref: dict) -> str:
        return doc["images"][doc["textures"][ref["index"]]["source"]]["uri"]

    assert pbr["metallicFactor"] == 0 and pbr["roughnessFactor"] == 1
    assert image_of(pbr["baseColorTexture"]) == export.texture_name(CODE, "basecolor")
    assert image_of(pbr["metallicRoughnessTexture"]) == export.texture_name(CODE, "roughness")  # G = roughness
    assert image_of(material["normalTexture"]) == export.texture_name(CODE, "normal")
    ext = material["extensions"]
    assert image_of(ext["KHR_materials_specular"]["specularColorTexture"]) == export.texture_name(
        CODE, "gltf_specularcolor")  # sRGB-encoded, not the linear CODE_specular.png
    ior = ext["KHR_materials_ior"]["ior"]
    assert ((ior - 1) / (ior + 1)) ** 2 == pytest.approx(0.08)  # × specularColor = s: F0 = 0.08 s
    assert all((folder / img["uri"]).is_file() for img in doc["images"])
    (buffer,) = doc["buffers"]
    assert len(base64.b64decode(buffer["uri"].split(",", 1)[1])) == buffer["byteLength"]
    position = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    width = position["max"][0] - position["min"][0]
    assert width == pytest.approx(64 / 1000 * 0.0254, rel=1e-6)  # 64 px at 1000 PPI, in metres


def test_material_json_says_where_the_maps_came_from(written):
    folder, record = written
    on_disk = json.loads((folder / export.MATERIAL_JSON).read_text())
    assert on_disk == record and record["source"] == {"kind": "measured", "instrument": "test"}
    assert sorted(record["files"]) == sorted(p.name for p in folder.iterdir() if p.name != export.MATERIAL_JSON)
    assert record["size_mm"] == [1.626, 1.626]
    assert set(record["validated"]) == {f"{CODE}.mtlx", f"{CODE}.gltf", f"{CODE}.glb"}
    assert record["encoding"] == {"bits": 16, "normal_convention": "opengl"}
    assert "OpenGL +Y" in record["conventions"]["normal"] and "sRGB" in record["conventions"]["gltf_specularcolor"]


# --- glTF's sRGB specular colour, DirectX normals, 8-bit textures, .glb ---------------------------

@pytest.fixture(scope="module")
def dx8(tmp_path_factory, swatch) -> tuple[Path, dict]:
    """The swatch exported in every format with 8-bit textures and DirectX normals."""
    folder = tmp_path_factory.mktemp("dx8") / CODE
    return folder, export.write_swatch(folder, swatch, export.FORMATS, export.Encoding(bits=8, normals="directx"))


def _codes(path: Path) -> tuple[np.ndarray, int]:
    """(H,W,C) integer codes of a PNG as stored, and its bits per channel."""
    inp = oiio.ImageInput.open(str(path))
    fmt = str(inp.spec().format)
    px = inp.read_image(fmt)
    inp.close()
    return px, {"uint8": 8, "uint16": 16}[fmt]


def _srgb_decode(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1's decoding, which KHR_materials_specular prescribes for specularColorTexture."""
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _glb(path: Path) -> tuple[dict, bytes]:
    """(JSON, BIN) of a .glb, parsed by the glTF 2.0 binary layout (header, then two chunks)."""
    data = path.read_bytes()
    magic, version, length = struct.unpack("<III", data[:12])
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    n_json, kind = struct.unpack("<II", data[12:20])
    assert kind == 0x4E4F534A and n_json % 4 == 0
    n_bin, kind = struct.unpack("<II", data[20 + n_json:28 + n_json])
    assert kind == 0x004E4942 and n_bin % 4 == 0 and 28 + n_json + n_bin == len(data)
    return json.loads(data[20:20 + n_json]), data[28 + n_json:]


def _image_codes(folder: Path, kind: str, doc: dict, blob: bytes, index: int, tmp: Path) -> tuple[np.ndarray, int]:
    image = doc["images"][doc["textures"][index]["source"]]
    if kind == "gltf":
        return _codes(folder / image["uri"])
    view = doc["bufferViews"][image["bufferView"]]
    path = tmp / f"embedded-{index}.png"
    path.write_bytes(blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]])
    return _codes(path)


@pytest.mark.parametrize("kind", ["gltf", "glb"])
@pytest.mark.parametrize("which", ["written", "dx8"])
def test_gltf_specular_colour_decoded_as_its_spec_says_gives_our_f0(request, swatch, tmp_path, which, kind):
    """KHR_materials_specular: dielectric_f0 = min(F0(ior) · specularColorFactor · specularColorTexture.rgb,
    1) · specularFactor · specularTexture.a, the texture's RGB sRGB-encoded; it must be our 0.08 s."""
    folder, _ = request.getfixturevalue(which)
    doc, blob = (json.loads((folder / f"{CODE}.gltf").read_text()), b"") if kind == "gltf" else \
        _glb(folder / f"{CODE}.glb")
    ext = doc["materials"][0]["extensions"]
    spec = ext["KHR_materials_specular"]
    assert "specularTexture" not in spec  # its (linear) alpha would scale F90 too: ours is 1
    codes, bits = _image_codes(folder, kind, doc, blob, spec["specularColorTexture"]["index"], tmp_path)
    rgb = _srgb_decode(codes.astype(np.float64) / ((1 << bits) - 1))  # a grey PNG reads as r = g = b
    ior = ext["KHR_materials_ior"]["ior"]
    f0 = (np.minimum(((ior - 1) / (ior + 1)) ** 2 * np.asarray(spec.get("specularColorFactor", [1, 1, 1]))
                     * rgb, 1.0) * spec.get("specularFactor", 1.0))
    ours = 0.08 * swatch.maps.specular[0].astype(np.float64)[..., None]
    # half a code step, times the steepest slope of the sRGB decoding on [0, 1] (2.4 / 1.055)
    tolerance = 0.08 * (2.4 / 1.055) * 0.5 / ((1 << bits) - 1) + 1e-7
    assert np.abs(f0 - ours).max() <= tolerance
    assert f0.mean() == pytest.approx(ours.mean(), rel=1e-3 if bits == 16 else 1e-2)


def test_directx_normals_are_the_opengl_ones_with_green_negated(written, swatch, tmp_path):
    export.write_textures(tmp_path, swatch, export.Encoding(normals="directx"))
    gl, bits = _codes(written[0] / export.texture_name(CODE, "normal"))
    dx, _ = _codes(tmp_path / export.texture_name(CODE, "normal"))
    assert np.array_equal(dx[..., [0, 2]], gl[..., [0, 2]])  # red and blue unchanged
    top = (1 << bits) - 1
    n_y = {k: 2 * v[..., 1].astype(np.float64) / top - 1 for k, v in (("gl", gl), ("dx", dx))}
    assert np.abs(n_y["dx"] + n_y["gl"]).max() <= 2 / top + 1e-12  # each within half a step of ±n_y
    assert (gl[..., 1].astype(np.int64) + dx[..., 1] == top).mean() > 0.99  # codes g and top − g
    assert np.abs(n_y["gl"]).max() > 0.1  # the swatch has relief to flip
    inp = oiio.ImageInput.open(str(tmp_path / export.texture_name(CODE, "normal")))
    assert inp.spec().get_string_attribute("umat-al:normal-convention") == "directx"
    assert "DirectX -Y" in inp.spec().get_string_attribute("ImageDescription")
    inp.close()
    _, maps = export.read_swatch(tmp_path, CODE)  # flipped back by what the texture says
    assert np.abs(maps.normals - swatch.maps.normalised().normals).max() <= 2 / 65535


def test_directx_exports_keep_every_document_right(dx8, written):
    folder, record = dx8
    assert record["encoding"] == {"bits": 8, "normal_convention": "directx"}
    assert "DirectX -Y" in record["conventions"]["normal"]
    doc = json.loads((folder / f"{CODE}.gltf").read_text())
    normal = doc["images"][doc["textures"][doc["materials"][0]["normalTexture"]["index"]]["source"]]["uri"]
    assert normal == export.texture_name(CODE, "gltf_normal")  # glTF's normals are +Y up by its spec
    gl, _ = _codes(folder / normal)
    dx, _ = _codes(folder / export.texture_name(CODE, "normal"))
    assert np.array_equal(gl[..., [0, 2]], dx[..., [0, 2]]) and np.abs(gl[..., 1] + dx[..., 1] - 255.0).max() <= 1
    graph = {n.get("name"): n for n in ET.parse(folder / f"{CODE}.mtlx").getroot().find("nodegraph")}
    chain, name = [], graph["normal"].find("input").get("nodename")
    while graph[name].tag != "image":
        chain.append(graph[name])
        name = graph[name].find("input").get("nodename")
    g = 0.3  # the encoded green the graph reads; normalmap must get the OpenGL encoding, 1 - g
    for node in reversed(chain):
        other = [i for i in node.findall("input") if i.get("value")][0].get("value").split(",")
        g = g * float(other[1]) if node.tag == "multiply" else g + float(other[1])
    assert g == pytest.approx(0.7)
    assert not [n for n in ET.parse(written[0] / f"{CODE}.mtlx").getroot().find("nodegraph")
                if n.get("name") == "normal_flip_y"]  # OpenGL: no flip
    if export.check_mtlx(folder / f"{CODE}.mtlx") is not None:
        assert record["validated"][f"{CODE}.mtlx"].startswith("loaded back by MaterialX")


def test_eight_bit_textures_round_trip_within_8_bit_quantisation(dx8, swatch):
    folder, _ = dx8
    for texture in ("basecolor", "normal", "roughness", "specular", "gltf_specularcolor", "gltf_normal"):
        assert _codes(folder / export.texture_name(CODE, texture))[1] == 8
    base, maps = export.read_swatch(folder, CODE)
    step, truth = 1 / 255, swatch.maps.normalised()
    assert np.abs(maps.roughness - truth.roughness).max() <= step / 2 + 1e-6
    assert np.abs(maps.specular - truth.specular).max() <= step / 2 + 1e-6
    assert np.abs(maps.normals - truth.normals).max() <= 2 * step
    assert np.abs(base - swatch.base_color).max() <= (2.4 / 1.055) * step / 2 + 1e-6


def test_glb_holds_the_gltf_asset_with_its_textures_inside(written):
    folder, record = written
    doc, blob = _glb(folder / f"{CODE}.glb")
    loose = json.loads((folder / f"{CODE}.gltf").read_text())
    assert doc["materials"] == loose["materials"] and doc["accessors"] == loose["accessors"]
    assert doc["buffers"] == [{"byteLength": len(blob)}]
    for image, twin in zip(doc["images"], loose["images"]):
        view = doc["bufferViews"][image["bufferView"]]
        assert "uri" not in image and view["byteOffset"] % 4 == 0
        assert blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]] == (folder / twin["uri"]).read_bytes()
    assert f"{CODE}.glb" in record["files"]


def test_pygltflib_loads_the_glb_back(written, tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    folder, record = written
    assert export.check_gltf(folder / f"{CODE}.glb").startswith("pygltflib")
    assert record["validated"][f"{CODE}.glb"].startswith("loaded back by pygltflib")
    gltf = pygltflib.GLTF2().load(str(folder / f"{CODE}.glb"))
    assert gltf.materials[0].extensions["KHR_materials_ior"]["ior"] == pytest.approx(export.GLTF_IOR)
    assert all(img.bufferView is not None and img.uri is None for img in gltf.images)
    broken = tmp_path / "broken.glb"
    data = bytearray((folder / f"{CODE}.glb").read_bytes())
    view = gltf.bufferViews[gltf.images[0].bufferView]
    at = len(data) - len(gltf.binary_blob()) + view.byteOffset
    data[at:at + 8] = b"notapng!"
    broken.write_bytes(bytes(data))
    with pytest.raises(export.BadExport, match="not PNGs inside it"):
        export.check_gltf(broken)


# --- by their own libraries (the `export` extra) --------------------------------------------------

def test_materialx_validates_the_document_and_refuses_a_broken_one(written, tmp_path):
    pytest.importorskip("MaterialX")
    folder, record = written
    assert export.check_mtlx(folder / f"{CODE}.mtlx").startswith("MaterialX 1.")
    assert record["validated"][f"{CODE}.mtlx"].startswith("loaded back by MaterialX")
    broken = tmp_path / "broken.mtlx"
    broken.write_text((folder / f"{CODE}.mtlx").read_text().replace('nodename="normal_texture"', 'nodename="nope"'))
    with pytest.raises(export.BadExport, match="invalid"):
        export.check_mtlx(broken)


def test_pygltflib_loads_the_material_back(written):
    pygltflib = pytest.importorskip("pygltflib")
    folder, _ = written
    assert export.check_gltf(folder / f"{CODE}.gltf").startswith("pygltflib")
    gltf = pygltflib.GLTF2().load(str(folder / f"{CODE}.gltf"))
    material = gltf.materials[0]
    assert material.pbrMetallicRoughness.metallicFactor == 0
    assert material.extensions["KHR_materials_ior"]["ior"] == pytest.approx(export.GLTF_IOR)
    assert [img.uri for img in gltf.images] == [export.texture_name(CODE, t) for t in
                                                ("basecolor", "normal", "roughness", "gltf_specularcolor")]


# --- the Mitsuba preview (the `render` extra) ---------------------------------------------------------

def _eval_at_normal_incidence(mi, bsdf) -> float:
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi, si.uv = mi.Vector3f(0, 0, 1), mi.Point2f(0.5, 0.5)
    return bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(0, 0, 1))[0]


@pytest.mark.parametrize("roughness, specular, albedo", [(0.3, 0.5, 0.5), (0.6, 1.0, 0.2), (0.8, 0.1, 0.7)])
def test_mitsuba_has_our_brdf_at_normal_incidence(tmp_path, roughness, specular, albedo):
    pytest.importorskip("mitsuba")
    import torch

    from umat_al import preview
    from umat_al.render import brdf

    ones = np.ones((1, 4, 4), np.float32)
    maps = MapStack(np.concatenate([0 * ones, 0 * ones, ones]), roughness * ones, specular * ones)
    export.write_textures(tmp_path, export.Swatch("c", np.repeat(albedo * ones, 3, 0), maps))
    mi = preview.mitsuba()
    theirs = _eval_at_normal_incidence(mi, mi.load_dict(preview.swatch_bsdf(tmp_path, "c")))
    z = torch.tensor([[0.0, 0.0, 1.0]])
    t = torch.from_numpy
    ours = brdf(t(maps.normals)[None], t(maps.roughness)[None], t(maps.specular)[None], albedo, z, z)
    assert theirs == pytest.approx(float(ours[0, 0, 0, 0, 0]), rel=2e-3)


def _flat_render(mi, preview, folder: Path, light: np.ndarray) -> np.ndarray:
    """(3,H,W) of a flat sheet of the swatch in `folder`, seen from +Z (orthographic, one texel a
    pixel), under a directional light of irradiance π from `light`."""
    mesh = preview.cloth(mi, tiles=1, drape=0.0, n=2)
    mesh.set_bsdf(mi.load_dict(preview.swatch_bsdf(folder, CODE)))
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"}, "cloth": mesh,
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 64, "height": 64, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 8}},
        "sun": {"type": "directional", "direction": (-light).tolist(), "irradiance": math.pi}})
    return np.asarray(mi.render(scene)).transpose(2, 0, 1)


def test_the_preview_puts_our_normals_up_the_image(written):
    """Lit from up the image, Mitsuba's render of the textures follows ours, not ours with n_y flipped."""
    pytest.importorskip("mitsuba")
    import torch

    from umat_al import preview
    from umat_al.render import render

    folder, _ = written
    base, maps = export.read_swatch(folder, CODE)
    light = np.array([0.0, 0.6, 0.8])
    theirs = _flat_render(preview.mitsuba(), preview, folder, light)

    def ours(normals: np.ndarray) -> np.ndarray:
        t = torch.from_numpy
        return math.pi * render(t(normals)[None], t(maps.roughness)[None], t(maps.specular)[None], t(base)[None],
                                torch.tensor(light[None], dtype=torch.float32), torch.tensor([[0.0, 0.0, 1.0]]))[0, 0]

    def corr(a, b) -> float:
        return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])

    right = corr(theirs, ours(maps.normals).numpy())
    flipped = corr(theirs, ours(maps.normals * np.array([1, -1, 1], np.float32)[:, None, None]).numpy())
    assert right > 0.9 and right > flipped + 0.3


def test_the_preview_is_lit_and_shows_the_normal_map(written, swatch, tmp_path):
    pytest.importorskip("mitsuba")
    from umat_al import preview

    folder, _ = written
    export.write_textures(tmp_path, export.Swatch(CODE, swatch.base_color, flat(swatch.maps)))
    bumpy, smooth = (preview.render(f, CODE, size=48, spp=8) for f in (folder, tmp_path))
    assert bumpy.shape == (3, 48, 48) and 0.03 < bumpy.mean() < 0.6
    assert (bumpy.max(axis=0) >= 1.0).mean() < 0.02  # not blown out
    assert np.abs(bumpy - smooth).mean() > 0.1 * smooth.mean()  # the relief shows in the shading
    path = preview.write_preview(tmp_path / "preview.png", [smooth, bumpy], ["flat", "measured"])
    inp = oiio.ImageInput.open(str(path))
    assert (inp.spec().width, inp.spec().height) == (2 * 48 + 4, 48 + 18)
    inp.close()


# --- `umat-al export` ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A catalog of 4 synthetic materials, 2 measured; campaign `lab` whose round 0 has a (untrained)
    model and picked one measured and one unmeasured material; campaign `fresh` with no round."""
    import torch

    from umat_al import checkpoint
    from umat_al.model.presets import build_generator
    from umat_al.synth import write_library

    folder = tmp_path_factory.mktemp("lab")
    library = folder / "library"
    write_library(library, n=4, size=64, seed=7)
    rows = [line.split(",") for line in (library / "manifest.csv").read_text().splitlines()[1:]]
    codes = sorted(r[0] for r in rows)
    cat = init_catalog(f"sqlite:///{folder / 'lab.db'}", folder / "lab.store", folder / "lab.runs")
    import_scans(cat, manifest=library / "manifest.csv")
    measured = codes[:2]
    import_measurements(cat, [library / r[3] for r in rows if r[0] in measured], manifest=library / "manifest.csv")
    create_campaign(cat, "lab", preset="tiny", settings={"tile": 64, "overlap": 8})
    create_campaign(cat, "fresh", preset="tiny")
    torch.manual_seed(0)
    generator = build_generator("tiny")
    run = folder / "model"
    ck = checkpoint.save(run, step=1, generator=generator, discriminator=None, state={},
                         meta={"preset": "tiny", "generator": generator.config})
    with cat.transaction(actor="test") as tx:
        s = tx.session
        camp = s.scalar(select(Campaign).where(Campaign.name == "lab"))
        rnd = Round(campaign_id=camp.id, index=0, budget=50.0, strategy="sigma_brdf", state="awaiting_labels")
        s.add(rnd)
        s.flush()
        row = Checkpoint(campaign_id=camp.id, round_id=rnd.id, path=str(run), preset="tiny", step=1,
                         sha256=ck.meta["sha256"][checkpoint.GENERATOR_FILE])
        s.add(row)
        s.flush()
        rnd.checkpoint_id = row.id
        ids = dict(s.execute(select(Material.code, Material.id)).all())
        for rank, code in enumerate((codes[0], codes[2]), start=1):
            s.add(Selection(round_id=rnd.id, material_id=ids[code], rank=rank, score=1.0, reason="test",
                            status="measured" if code in measured else "requested"))
        s.add(Selection(round_id=rnd.id, material_id=ids[codes[3]], rank=3, score=1.0, reason="test",
                        status="skipped"))
    cat.close()
    return {"db": str(folder / "lab.db"), "codes": codes, "measured": measured, "run": run}


def cli(lab, *args):
    return runner.invoke(app, ["export", *args, "--db", lab["db"]], catch_exceptions=False)


def test_a_campaign_exports_its_picks_measured_or_predicted(lab, tmp_path):
    out = tmp_path / "exports" / "lab"
    r = cli(lab, "--campaign", "lab", "--out", str(out), "--format", "materialx,gltf,maps")
    assert r.exit_code == 0, r.output
    measured, predicted = lab["codes"][0], lab["codes"][2]  # the skipped pick is not exported
    assert sorted(p.name for p in out.iterdir()) == sorted([measured, predicted, "export.json"])
    summary = json.loads((out / "export.json").read_text())
    sources = {m["code"]: m["source"] for m in summary["materials"]}
    assert sources[measured]["kind"] == "measured" and sources[measured]["measurement_id"] >= 1
    assert sources[predicted]["kind"] == "predicted" and sources[predicted]["campaign"] == "lab"
    assert sources[predicted]["round"] == 0 and sources[predicted]["step"] == 1
    for code in (measured, predicted):
        assert {f"{code}.mtlx", f"{code}.gltf", f"{code}.exr", export.MATERIAL_JSON} <= {
            p.name for p in (out / code).iterdir()}
        base, maps = export.read_swatch(out / code, code)
        assert base.shape == maps.normals.shape == (3, 64, 64)
    assert [p.name for p in out.parent.iterdir()] == ["lab"]  # no temp folder left beside it


def test_a_measured_code_needs_no_model_and_an_unmeasured_one_takes_the_run(lab, tmp_path):
    measured, unmeasured = lab["measured"][0], lab["codes"][3]
    r = cli(lab, measured, "--out", str(tmp_path / "a"), "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["materials"][0]["source"]["kind"] == "measured"
    r = cli(lab, unmeasured, "--model", str(lab["run"]), "--out", str(tmp_path / "b"), "--format", "gltf")
    assert r.exit_code == 0, r.output
    record = json.loads((tmp_path / "b" / unmeasured / export.MATERIAL_JSON).read_text())
    assert record["source"]["kind"] == "predicted" and record["source"]["run"] == str(lab["run"].resolve())
    assert not (tmp_path / "b" / unmeasured / f"{unmeasured}.mtlx").exists()


def test_export_with_a_preview_shows_predicted_beside_measured(lab, tmp_path):
    pytest.importorskip("mitsuba")
    code = lab["measured"][0]
    r = cli(lab, code, "--campaign", "lab", "--out", str(tmp_path / "p"), "--preview", "--preview-size", "32")
    assert r.exit_code == 0, r.output
    folder = tmp_path / "p" / code
    record = json.loads((folder / export.MATERIAL_JSON).read_text())
    assert record["preview"]["panels"] == ["predicted", "measured"]
    assert record["preview"]["renderer"].startswith("Mitsuba 3")
    assert (folder / "predicted" / export.texture_name(code, "normal")).is_file()
    inp = oiio.ImageInput.open(str(folder / "preview.png"))
    assert inp.spec().width == 2 * 32 + 4
    inp.close()


def test_an_unreal_export_is_directx_8_bit_glb(lab, tmp_path):
    code = lab["measured"][0]
    r = cli(lab, code, "--out", str(tmp_path / "u"), "--format", "glb", "--normal-convention", "DirectX", "--bits", "8")
    assert r.exit_code == 0, r.output
    assert "8-bit textures, directx normals" in r.output
    folder = tmp_path / "u" / code
    record = json.loads((folder / export.MATERIAL_JSON).read_text())
    assert record["encoding"] == {"bits": 8, "normal_convention": "directx"}
    assert json.loads((tmp_path / "u" / "export.json").read_text())["encoding"] == record["encoding"]
    assert {f"{code}.glb", export.texture_name(code, "gltf_normal")} <= set(record["files"])
    assert not (folder / f"{code}.gltf").exists() and not (folder / f"{code}.mtlx").exists()
    assert _codes(folder / export.texture_name(code, "normal"))[1] == 8
    assert cli(lab, code, "--out", str(tmp_path / "gl"), "--format", "gltf").exit_code == 0
    (_, maps), (_, truth) = (export.read_swatch(tmp_path / out / code, code) for out in ("u", "gl"))
    assert np.abs(maps.normals - truth.normals).max() <= 2 / 255  # flipped back by its metadata: the same


def test_predicted_maps_carry_their_sigma_and_expected_l_brdf(lab, tmp_path):
    import shutil

    from umat_al.calibration import Calibration
    from umat_al.checkpoint import CALIBRATION

    code = lab["codes"][3]  # unmeasured
    r = cli(lab, code, "--model", str(lab["run"]), "--out", str(tmp_path / "a"), "--format", "gltf")
    assert r.exit_code == 0, r.output
    record = json.loads((tmp_path / "a" / code / export.MATERIAL_JSON).read_text())
    sure = record["uncertainty"]
    assert sure["samples"] == 20 and math.isfinite(sure["sigma_brdf"]) and set(sure["sigma"]) == {
        "normals", "roughness", "specular"}
    assert sure["expected_l_brdf"] is None and CALIBRATION in sure["why"]  # this run has no calibration
    for tag in ("normal", "roughness", "specular"):
        name = export.texture_name(code, f"sigma_{tag}")
        assert name in record["files"]
        codes, bits = _codes(tmp_path / "a" / code / name)
        assert bits == 16 and codes.max() > 0

    run = tmp_path / "run"
    shutil.copytree(lab["run"], run)
    cal = Calibration(a=-2.0, b=0.5, s=0.3, dof=10, n=12, mean_x=-3.0, sxx=1.0, level=0.8)
    (run / CALIBRATION).write_text(json.dumps({"fit": cal.as_dict(),
                                               "sigma_from": {"samples": 4, "tile": 512, "overlap": 64}}))
    r = cli(lab, code, "--model", str(run), "--out", str(tmp_path / "b"), "--format", "gltf")
    assert r.exit_code == 0, r.output
    sure = json.loads((tmp_path / "b" / code / export.MATERIAL_JSON).read_text())["uncertainty"]
    assert sure["samples"] == 4  # as its round measured σ_BRDF, which the calibration maps
    assert sure["expected_l_brdf"] == pytest.approx(float(cal.expected(sure["sigma_brdf"])))
    assert sure["expected_low"] < sure["expected_l_brdf"] < sure["expected_high"] and sure["expected_level"] == 0.8
    assert "expected L_BRDF" in r.output
    r = cli(lab, code, "--model", str(run), "--out", str(tmp_path / "c"), "--samples", "2", "--format", "gltf")
    sure = json.loads((tmp_path / "c" / code / export.MATERIAL_JSON).read_text())["uncertainty"]
    assert sure["expected_l_brdf"] is None and "samples 4 (here 2)" in sure["why"]
    r = cli(lab, code, "--model", str(run), "--out", str(tmp_path / "d"), "--samples", "0", "--format", "gltf")
    record = json.loads((tmp_path / "d" / code / export.MATERIAL_JSON).read_text())
    assert record["uncertainty"]["samples"] == 0 and not [f for f in record["files"] if "_sigma_" in f]
    measured = json.loads(cli(lab, lab["measured"][0], "--out", str(tmp_path / "e"), "--json").stdout)
    assert measured["materials"][0]["uncertainty"] is None  # measured maps: no σ to give


@pytest.mark.parametrize("args, message", [
    (["nope-0000"], "no material with code 'nope-0000'"),
    (["UNMEASURED"], "no measurement and no prediction: no model was named"),
    (["UNMEASURED", "--campaign", "fresh"], "campaign fresh has no trained model yet"),
    (["UNMEASURED", "--model", "no-such-run"], "no such run directory"),
    (["MEASURED", "--format", "usd"], "unknown format 'usd'"),
    (["MEASURED", "--all"], "not both"),
    (["MEASURED", "--normal-convention", "dx"], "--normal-convention 'dx': expected opengl or directx"),
    (["MEASURED", "--bits", "12"], "--bits 12: expected 16 or 8"),
    (["--campaign", "nope"], "no campaign named 'nope'"),
    ([], "say what to export"),
])
def test_bad_input_is_one_line_and_writes_nothing(lab, tmp_path, args, message):
    names = {"UNMEASURED": lab["codes"][3], "MEASURED": lab["measured"][0]}
    out = tmp_path / "out"
    r = cli(lab, *[names.get(a, a) for a in args], "--out", str(out))
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output
    assert list(tmp_path.iterdir()) == []


def test_a_folder_that_is_not_empty_is_left_alone(lab, tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    r = cli(lab, lab["measured"][0], "--out", str(tmp_path))
    assert r.exit_code == 2 and "not empty" in r.output
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_without_mitsuba_a_preview_says_how_to_install_it(lab, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)  # `import mitsuba` raises ImportError
    out = tmp_path / "out"
    r = cli(lab, lab["measured"][0], "--out", str(out), "--preview")
    assert r.exit_code == 2 and "Mitsuba 3" in r.output and "pip install -e '.[render]'" in r.output
    assert not out.exists()
    assert cli(lab, lab["measured"][0], "--out", str(out)).exit_code == 0


def test_the_export_folder_is_whole_or_absent(lab, tmp_path, monkeypatch):
    """A failure after some materials were written leaves no output folder and no temp folder."""
    from umat_al.cli import export_cmds

    real = export_cmds._export_one
    calls = []

    def fail_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise export.BadExport("disk full (simulated)")
        return real(*a, **kw)

    monkeypatch.setattr(export_cmds, "_export_one", fail_second)
    r = cli(lab, *lab["codes"][:2], "--out", str(tmp_path / "out"))
    assert r.exit_code == 2 and "disk full" in r.output
    assert list(tmp_path.iterdir()) == []
