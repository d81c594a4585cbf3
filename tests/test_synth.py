"""The synthetic textile library: seeded materials of 14 families, their scans, and libraries on disk."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from umat_al import io
from umat_al import mapio
from umat_al.cli import app
from umat_al.errors import OutputNotEmpty, UnknownFamily
from umat_al.synth import FAMILIES, MIXES, family_counts, generate_material, write_library
from umat_al.synth.library import material_seed, ood_indices
from umat_al.synth.materials import GLOSSY_SATIN, LOOKS, normals_from_height
from umat_al.synth.mix import (LAB_FAMILY_COUNTS, LAB_GLOSSY_SATIN_FRACTION, LAB_OOD_FRACTION, family_order,
                               glossy_indices)

SIZE = 64


def lum(rgb: np.ndarray) -> np.ndarray:
    return rgb.mean(axis=0)


def test_fourteen_families_in_three_groups():
    assert len(FAMILIES) == 14
    assert sorted(set(FAMILIES.values())) == ["knit", "leather", "woven"]
    assert [f for f, g in FAMILIES.items() if g == "woven"] == ["crepe", "jacquard", "pile", "plain", "satin", "twill"]
    assert FAMILIES["french_terry"] == "knit" and FAMILIES["leather"] == "leather"


def test_same_seed_same_material_other_seed_differs():
    a, b = (generate_material("twill", size=SIZE, seed=5) for _ in range(2))
    for name in ("albedo", "scan", "height"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.maps.to_array(), b.maps.to_array())
    c = generate_material("twill", size=SIZE, seed=6)
    assert not np.allclose(a.height, c.height) and not np.allclose(a.scan, c.scan)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_family_makes_valid_maps_and_scan(family):
    m = generate_material(family, size=SIZE, seed=1)
    m.maps.validate(family)  # unit normals, z >= 0, roughness/specular in [0,1]
    assert m.family == family and m.maps.size == (SIZE, SIZE) and m.height.shape == (SIZE, SIZE)
    assert m.scan.shape == m.albedo.shape == (3, SIZE, SIZE)
    assert m.scan.dtype == m.albedo.dtype == np.float32
    assert 0.0 <= m.scan.min() and m.scan.max() <= 1.0 and 0.0 < m.albedo.min() and m.albedo.max() <= 1.0
    assert m.height.std() > 0.05 and m.maps.normals[2].min() < 0.999  # there is relief


def test_unknown_family_is_refused_by_name():
    with pytest.raises(UnknownFamily, match="velour.*satin"):
        generate_material("velour")


def test_families_differ_satin_glossy_fleece_rough():
    satin, fleece = ([generate_material(f, size=SIZE, seed=s) for s in range(3)] for f in ("satin", "fleece"))

    def mean(mats, stat):
        return np.mean([stat(m) for m in mats])

    assert mean(satin, lambda m: m.maps.roughness.mean()) + 0.3 < mean(fleece, lambda m: m.maps.roughness.mean())
    assert mean(satin, lambda m: m.maps.specular.mean()) > 3 * mean(fleece, lambda m: m.maps.specular.mean())
    assert mean(satin, lambda m: m.height.std()) < 0.5 * mean(fleece, lambda m: m.height.std())


def test_two_materials_of_one_family_differ_in_scale():
    spectra = []
    for seed in (0, 1, 2, 3):
        h = generate_material("plain", size=128, seed=seed).height
        power = np.abs(np.fft.rfft(h - h.mean(), axis=1)).mean(axis=0)
        spectra.append(int(np.argmax(power[2:])) + 2)  # dominant frequency across the warp yarns
    assert len(set(spectra)) > 1


def test_normals_of_a_ramp_follow_opengl_y_up():
    rows, cols = np.mgrid[0:16, 0:16].astype(np.float32)
    up = normals_from_height(-rows)  # higher towards row 0 = the top: the slope faces down the image
    assert np.all(up[1] < -0.5) and np.allclose(up[0], 0)
    right = normals_from_height(cols)  # higher to the right: the slope faces left
    assert np.all(right[0] < -0.5) and np.allclose(right[1], 0)


@pytest.mark.parametrize("family", ["jersey", "leather", "twill"])
def test_normals_agree_with_the_height_slope(family):
    m = generate_material(family, size=SIZE, seed=2)
    d_row, d_col = np.diff(m.height, axis=0)[:, :-1], np.diff(m.height, axis=1)[:-1, :]
    n = m.maps.normals[:, :-1, :-1]
    for slope, component, sign in ((d_col, n[0], -1), (d_row, n[1], +1)):
        steep = np.abs(slope) > 0.3
        assert steep.sum() > 50
        assert np.mean(np.sign(component[steep]) == sign * np.sign(slope[steep])) > 0.9


def test_scan_follows_albedo():
    mats = [generate_material(f, size=SIZE, seed=s) for f in FAMILIES for s in (0, 1)]
    r = np.corrcoef([lum(m.scan).mean() for m in mats], [lum(m.albedo).mean() for m in mats])[0, 1]
    assert r > 0.8
    printed = max(mats, key=lambda m: lum(m.albedo).std())
    assert np.corrcoef(lum(printed.scan).ravel(), lum(printed.albedo).ravel())[0, 1] > 0.5


def test_specular_level_is_only_partly_visible_in_the_scan():
    mats = [generate_material(f, size=SIZE, seed=s) for f in FAMILIES for s in (10, 11, 12)]
    level = np.array([m.specular_level for m in mats])
    assert level.std() > 0.1
    assert np.corrcoef(level, [m.maps.specular.mean() for m in mats])[0, 1] > 0.8  # it is in the truth
    brightness = [lum(m.scan).mean() for m in mats]
    highlights = [np.percentile(lum(m.scan), 99) / lum(m.scan).mean() for m in mats]
    assert abs(np.corrcoef(level, brightness)[0, 1]) < 0.5
    assert abs(np.corrcoef(level, highlights)[0, 1]) < 0.5


def test_ood_sews_on_mirror_like_sequins():
    plain_ = generate_material("rib", size=128, seed=4)
    ood = generate_material("rib", size=128, seed=4, ood=True)
    ood.maps.validate("ood")
    assert ood.ood and not plain_.ood
    assert ood.maps.specular.max() >= 0.9 > plain_.maps.specular.max()
    sequin = ood.maps.roughness[0] < 0.1
    assert 0.02 < sequin.mean() < 0.8 and not (plain_.maps.roughness[0] < 0.1).any()
    assert np.array_equal(ood.maps.roughness[0][~sequin], plain_.maps.roughness[0][~sequin])  # only added
    assert lum(ood.scan)[sequin].mean() > lum(plain_.scan)[sequin].mean()
    flat = sequin & (np.abs(np.gradient(ood.height)[0]) + np.abs(np.gradient(ood.height)[1]) == 0)
    assert flat.sum() > 0.5 * sequin.sum() and np.allclose(ood.maps.normals[2][flat], 1.0)


def test_glossy_satin_is_smoother_and_shinier_than_any_family():
    for seed in (0, 1, 2):
        ordinary = generate_material("satin", size=SIZE, seed=seed)
        glossy = generate_material("satin", size=SIZE, seed=seed, glossy=True)
        glossy.maps.validate("glossy")
        assert glossy.glossy and not ordinary.glossy
        assert np.array_equal(glossy.height, ordinary.height) and np.array_equal(glossy.albedo, ordinary.albedo)
        assert glossy.maps.roughness.mean() < min(look.rough[0] for look in LOOKS.values())
        assert glossy.maps.roughness.mean() + 0.1 < ordinary.maps.roughness.mean()
        assert glossy.specular_level >= GLOSSY_SATIN.spec[0] >= max(look.spec[1] for look in LOOKS.values())
        assert glossy.maps.specular.mean() > ordinary.maps.specular.mean()


def test_glossy_is_refused_for_other_families():
    with pytest.raises(ValueError, match="satin finish.*fleece"):
        generate_material("fleece", size=16, glossy=True)


# ---------------------------------------------------------------------------------- mixes

def test_balanced_mix_is_round_robin():
    families = list(FAMILIES)
    for n in (1, 13, 30, 280):
        assert family_order(n, mix="balanced", seed=4) == [families[i % 14] for i in range(n)]
        assert family_counts(n) == {f: family_order(n).count(f) for f in FAMILIES}
    assert set(family_counts(280).values()) == {20}


def test_lab_mix_at_280_is_the_stated_table():
    counts = family_counts(280, "lab")
    assert counts == LAB_FAMILY_COUNTS and list(counts) == list(FAMILIES)
    ranked = sorted(counts.values(), reverse=True)
    assert sum(ranked[:4]) == 140  # four common families hold half the materials
    assert ranked[-6:] == [6] * 6  # six rare ones a handful each


@pytest.mark.parametrize("n", [28, 40, 100, 280, 281, 1000])
def test_lab_mix_family_counts_are_unequal_with_a_floor(n):
    counts = family_counts(n, "lab")
    assert sum(counts.values()) == n and min(counts.values()) >= 2
    ranked = sorted(counts.values(), reverse=True)
    if n >= 40:
        assert sum(ranked[:4]) >= 0.4 * n
        assert all(2 <= c <= max(6, 0.025 * n) for c in ranked[-6:])
    common = ("jersey", "plain", "twill", "interlock")
    rare = ("crepe", "fleece", "jacquard", "milano", "pile", "leather")
    assert min(counts[f] for f in common) >= max(counts[f] for f in rare)
    assert family_counts(n, "lab") == counts  # from n alone: no seed, no state


def test_lab_mix_keeps_every_family_in_the_pool_and_tests_each_at_280():
    from umat_al.data import Pair, holdout_split

    for n in (28, 280):
        pairs = [Pair(f"{f}-{i:04d}", f, None, None) for i, f in enumerate(family_order(n, mix="lab", seed=0))]
        train, held = holdout_split(pairs, fraction=0.1)
        assert {p.family for p in train} == set(FAMILIES)
        if n == 280:
            assert {p.family for p in held} == set(FAMILIES)
            assert all(round(0.1 * c) >= 1 for c in family_counts(n, "lab").values())  # catalog.splits' rule


def test_lab_mix_order_is_a_seeded_shuffle():
    a, b, c = (family_order(100, mix="lab", seed=s) for s in (3, 3, 4))
    assert a == b and a != c
    assert sorted(a) == sorted(c) and {f: a.count(f) for f in FAMILIES} == family_counts(100, "lab")
    assert a[:14] != list(FAMILIES)


def test_lab_mix_hard_materials_are_in_the_stated_share():
    families = family_order(280, mix="lab", seed=0)
    ood = set(ood_indices(280, LAB_OOD_FRACTION, 0))
    glossy = glossy_indices(families, ood, mix="lab", seed=0)
    assert len(ood) == 14
    assert len(glossy) == round(LAB_GLOSSY_SATIN_FRACTION * 28) == 9
    assert all(families[i] == "satin" for i in glossy) and not ood & set(glossy)
    assert glossy == glossy_indices(families, ood, mix="lab", seed=0)
    assert glossy_indices(families, ood, mix="balanced", seed=0) == []


@pytest.mark.parametrize("mix, n", [("zipf", 40), ("lab", 27)])
def test_write_library_refuses_a_mix_it_cannot_make(tmp_path, mix, n):
    with pytest.raises(ValueError, match="balanced" if mix == "zipf" else "at least 28"):
        write_library(tmp_path / "lib", n=n, size=16, mix=mix)
    assert not (tmp_path / "lib").exists()
    assert MIXES == ("balanced", "lab")


# ---------------------------------------------------------------------------------- libraries

@pytest.fixture(scope="module")
def library(tmp_path_factory):
    calls = []
    out = tmp_path_factory.mktemp("lib")
    manifest = write_library(out, n=16, size=48, seed=3, ood_fraction=0.25,
                             progress=lambda i, n: calls.append((i, n)))
    return manifest, calls


def test_library_manifest_lists_every_material_round_robin(library):
    manifest, calls = library
    assert calls == [(i, 16) for i in range(1, 17)]
    assert manifest.name == "manifest.csv" and manifest.read_text().splitlines()[0] == "code,family,scan,maps"
    rows = list(csv.DictReader(manifest.open()))
    families = list(FAMILIES)
    assert [r["code"] for r in rows] == [f"{families[i % 14]}-{i:04d}" for i in range(16)]
    assert [r["family"] for r in rows] == [families[i % 14] for i in range(16)]
    meta = json.loads((manifest.parent / "synth.json").read_text())
    assert len(meta["ood_codes"]) == 4 and set(meta["ood_codes"]) <= {r["code"] for r in rows}


def test_library_files_read_back_with_io(library):
    manifest, _ = library
    row = list(csv.DictReader(manifest.open()))[5]
    scan = io.read_scan(manifest.parent / row["scan"])
    assert scan.rgb.shape == (3, 48, 48) and scan.ppi == pytest.approx(1000.0) and scan.bit_depth == 16
    maps = mapio.read_maps(manifest.parent / row["maps"])
    meta = json.loads((manifest.parent / "synth.json").read_text())
    m = generate_material(row["family"], size=48, seed=material_seed(3, 5), ood=row["code"] in meta["ood_codes"])
    assert np.allclose(maps.to_array(), m.maps.to_array(), atol=1e-6)
    assert np.abs(scan.rgb - m.scan).max() <= 1.0 / 65535 + 1e-6  # 16-bit quantisation only


def test_library_contact_sheet_shows_every_family(library):
    import matplotlib.image

    img = matplotlib.image.imread(library[0].parent / "contact_sheet.png")
    assert img.shape[0] > 14 * 48 and img.shape[1] > 4 * 48  # a row per family, four panels
    assert img[..., :3].std() > 0.05


def test_library_is_deterministic_for_a_seed(tmp_path):
    a, b, c = (write_library(tmp_path / name, n=3, size=32, seed=s) for name, s in (("a", 1), ("b", 1), ("c", 2)))
    for code in ("crepe-0000", "jacquard-0001", "pile-0002"):
        assert (a.parent / f"maps/{code}.exr").read_bytes() == (b.parent / f"maps/{code}.exr").read_bytes()
        # byte-identical, not just equal pixels: the store is content-addressed
        assert (a.parent / f"scans/{code}.tif").read_bytes() == (b.parent / f"scans/{code}.tif").read_bytes()
    assert a.read_text() == b.read_text()
    assert (a.parent / "maps/crepe-0000.exr").read_bytes() != (c.parent / "maps/crepe-0000.exr").read_bytes()


@pytest.mark.slow
def test_library_does_not_depend_on_the_worker_count(tmp_path):
    one = write_library(tmp_path / "one", n=4, size=16, seed=4, ood_fraction=0.5).parent
    two = write_library(tmp_path / "two", n=4, size=16, seed=4, ood_fraction=0.5, workers=2).parent
    assert (one / "manifest.csv").read_text() == (two / "manifest.csv").read_text()
    for path in sorted((one / "maps").iterdir()):
        assert path.read_bytes() == (two / "maps" / path.name).read_bytes()
        scan = f"scans/{path.stem}.tif"
        assert np.array_equal(io.read_scan(one / scan).rgb, io.read_scan(two / scan).rgb)


@pytest.fixture(scope="module")
def lab_library(tmp_path_factory):
    return write_library(tmp_path_factory.mktemp("lab"), n=40, size=24, seed=1, mix="lab")


def test_lab_library_lists_the_mix_families_with_unique_codes(lab_library):
    rows = list(csv.DictReader(lab_library.open()))
    families = family_order(40, mix="lab", seed=1)
    assert [r["family"] for r in rows] == families
    assert [r["code"] for r in rows] == [f"{f}-{i:04d}" for i, f in enumerate(families)]
    assert len({r["code"] for r in rows}) == 40
    assert {f: families.count(f) for f in FAMILIES} == family_counts(40, "lab")


def test_lab_library_records_the_mix_and_its_hard_materials(lab_library):
    meta = json.loads((lab_library.parent / "synth.json").read_text())
    assert meta["settings"]["mix"] == "lab" and meta["settings"]["ood_fraction"] == LAB_OOD_FRACTION
    assert len(meta["ood_codes"]) == round(40 * LAB_OOD_FRACTION) == 2
    satins = family_counts(40, "lab")["satin"]
    assert len(meta["glossy_codes"]) == round(satins * LAB_GLOSSY_SATIN_FRACTION) == 1
    code = meta["glossy_codes"][0]
    assert code.startswith("satin-") and code not in meta["ood_codes"]
    maps = mapio.read_maps(lab_library.parent / f"maps/{code}.exr")
    assert maps.roughness.mean() < min(look.rough[0] for look in LOOKS.values())


def test_lab_library_contact_sheet_has_a_row_per_family(lab_library):
    import matplotlib.image

    img = matplotlib.image.imread(lab_library.parent / "contact_sheet.png")
    assert img.shape[0] > 14 * 24


def test_lab_library_is_deterministic_for_a_seed(tmp_path):
    a, b, c = (write_library(tmp_path / name, n=28, size=16, seed=s, mix="lab").parent
               for name, s in (("a", 2), ("b", 2), ("c", 3)))
    assert _snapshot(a) == _snapshot(b)
    assert (a / "manifest.csv").read_text() != (c / "manifest.csv").read_text()


def test_balanced_is_the_default_and_unchanged(tmp_path):
    plain_ = write_library(tmp_path / "default", n=15, size=16, seed=2).parent
    balanced = write_library(tmp_path / "balanced", n=15, size=16, seed=2, mix="balanced", ood_fraction=0.0).parent
    assert _snapshot(plain_) == _snapshot(balanced)
    rows = list(csv.DictReader((plain_ / "manifest.csv").open()))
    assert [r["code"] for r in rows] == [f"{list(FAMILIES)[i % 14]}-{i:04d}" for i in range(15)]
    meta = json.loads((plain_ / "synth.json").read_text())
    assert meta["settings"] == {"n": 15, "size": 16, "seed": 2, "mix": "balanced", "ood_fraction": 0.0, "version": 1}
    assert meta["ood_codes"] == meta["glossy_codes"] == []


def test_a_library_from_before_mix_reruns_as_balanced(tmp_path):
    lib = write_library(tmp_path / "lib", n=2, size=16, seed=0).parent
    meta = json.loads((lib / "synth.json").read_text())
    del meta["settings"]["mix"], meta["glossy_codes"]
    (lib / "synth.json").write_text(json.dumps(meta))
    write_library(lib, n=2, size=16, seed=0)
    with pytest.raises(OutputNotEmpty, match="mix='balanced' \\(now 'lab'\\)"):
        write_library(lib, n=28, size=16, seed=0, mix="lab")


def test_library_refuses_a_foreign_folder_and_other_settings(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("precious")
    with pytest.raises(OutputNotEmpty, match="not a synthetic library"):
        write_library(foreign, n=2, size=16)
    assert [p.name for p in foreign.iterdir()] == ["thesis.txt"]
    lib = tmp_path / "lib"
    write_library(lib, n=2, size=16, seed=0)
    write_library(lib, n=2, size=16, seed=0)  # the same settings again: allowed
    with pytest.raises(OutputNotEmpty, match="seed=0"):
        write_library(lib, n=2, size=16, seed=1)


# ---------------------------------------------------------------------------------- CLI

runner = CliRunner()


def test_cli_synth_writes_a_library_and_reruns(tmp_path):
    out = tmp_path / "lib"
    args = ["synth", "--out", str(out), "--n", "14", "--size", "24", "--seed", "2"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert f"manifest: {out / 'manifest.csv'}" in r.output and "contact_sheet.png" in r.output
    assert len((out / "manifest.csv").read_text().splitlines()) == 15
    assert len(list((out / "scans").glob("*.tif"))) == 14 and len(list((out / "maps").glob("*.exr"))) == 14
    before = (out / "maps" / "satin-0004.exr").read_bytes()
    assert runner.invoke(app, args).exit_code == 0
    assert (out / "maps" / "satin-0004.exr").read_bytes() == before


def test_cli_synth_lab_mix(tmp_path):
    out = tmp_path / "lib"
    r = runner.invoke(app, ["synth", "--out", str(out), "--n", "28", "--size", "16", "--mix", "lab"])
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "synth.json").read_text())
    assert meta["settings"]["mix"] == "lab" and len(meta["glossy_codes"]) == 1
    r = runner.invoke(app, ["synth", "--out", str(out), "--n", "28", "--size", "16"])
    assert r.exit_code == OutputNotEmpty.exit_code and "mix='lab' (now 'balanced')" in r.output


@pytest.mark.parametrize("args, message", [(["--mix", "zipf"], "'zipf' is not one of 'balanced', 'lab'"),
                                           (["--mix", "lab", "--n", "20"], "needs at least 28 materials")])
def test_cli_synth_refuses_a_mix_it_cannot_make(tmp_path, args, message):
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "lib"), "--size", "16", *args])
    assert r.exit_code == 2 and message in " ".join(r.output.replace("│", " ").split())
    assert "Traceback" not in r.output and not (tmp_path / "lib").exists()


def test_cli_synth_refuses_a_non_empty_foreign_folder(tmp_path):
    out = tmp_path / "data"
    (out / "scans").mkdir(parents=True)
    (out / "scans" / "swatch.tif").write_bytes(b"not mine to touch")
    (out / "manifest.csv").write_text("code,family\nA1,satin\n")
    before = _snapshot(out)
    r = runner.invoke(app, ["synth", "--out", str(out), "--n", "2", "--size", "16"])
    assert r.exit_code == OutputNotEmpty.exit_code
    assert "not a synthetic library" in r.output and "Traceback" not in r.output
    assert _snapshot(out) == before


def _snapshot(folder):
    """Every path under folder, with the bytes of the files."""
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}
