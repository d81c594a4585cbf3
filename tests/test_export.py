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
    with pytest.raises(export.UnknownFormat, match=r"unknown format 'usd'.*materialx, gltf, maps"):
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
])
def test_each_texture_states_its_convention(written, texture, words, colour):
    path = written[0] / export.texture_name(CODE, texture)
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    inp.close()
    assert str(spec.format) == "uint16" and spec.nchannels == (3 if texture in ("basecolor", "normal") else 1)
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
    assert image_of(ext["KHR_materials_specular"]["specularColorTexture"]) == export.texture_name(CODE, "specular")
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
    assert record["size_mm"] == [1.626, 1.626] and set(record["validated"]) == {f"{CODE}.mtlx", f"{CODE}.gltf"}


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
    assert [img.uri for img in gltf.images] == [export.texture_name(CODE, t) for t in export.TEXTURES]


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


@pytest.mark.parametrize("args, message", [
    (["nope-0000"], "no material with code 'nope-0000'"),
    (["UNMEASURED"], "no measurement and no prediction: no model was named"),
    (["UNMEASURED", "--campaign", "fresh"], "campaign fresh has no trained model yet"),
    (["UNMEASURED", "--model", "no-such-run"], "no such run directory"),
    (["MEASURED", "--format", "usd"], "unknown format 'usd'"),
    (["MEASURED", "--all"], "not both"),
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
