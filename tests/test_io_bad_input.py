"""Every kind of bad image file gives one clear error that names the file and says what is wrong."""

from __future__ import annotations

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from umat_al import io
from umat_al import mapio
from umat_al.errors import BadMaps, ImageTooLarge, UmatError, UnreadableImage, UnwritableImage
from umat_al.maps import CHANNELS, MapStack


def rgb(h: int = 16, w: int = 16) -> np.ndarray:
    return np.random.default_rng(1).random((3, h, w)).astype(np.float32)


def good_stack(h: int = 16, w: int = 16) -> MapStack:
    n = np.zeros((3, h, w), np.float32)
    n[2] = 1.0
    return MapStack(n, np.full((1, h, w), 0.5, np.float32), np.full((1, h, w), 0.3, np.float32))


def oiio_write(path, pixels: np.ndarray, fmt: str, **attrs):
    """Write (H,W,C) pixels straight through OIIO, with the given spec attributes; returns `path`."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    for k, v in attrs.items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels)
    out.close()
    return path
    return path


def raw_exr(path, channels: dict[str, np.ndarray]):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: np.ascontiguousarray(v) for k, v in channels.items()}).write(str(path))
    return path


def truncated(tmp_path, ext: str):
    path = io.write_scan(tmp_path / f"full.{ext}", rgb(64, 64), bits=8 if ext == "jpg" else 16)
    data = path.read_bytes()
    cut = tmp_path / f"cut.{ext}"
    cut.write_bytes(data[: len(data) // 2])
    return cut


# Each case makes a bad scan file and returns (path, words the message must contain).
def missing(tmp_path):
    return tmp_path / "nope.tif", "no such file"


def directory(tmp_path):
    (tmp_path / "folder.png").mkdir()
    return tmp_path / "folder.png", "directory"


def empty(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    return tmp_path / "empty.png", "empty"


def garbage(tmp_path):
    (tmp_path / "noise.png").write_bytes(np.random.default_rng(0).bytes(500))
    return tmp_path / "noise.png", "not a readable image"


def text_named_tif(tmp_path):
    (tmp_path / "notes.tif").write_text("this is not a TIFF\n" * 20)
    return tmp_path / "notes.tif", "not a readable image"


def bmp_named_png(tmp_path):
    oiio_write(tmp_path / "real.bmp", np.zeros((16, 16, 3), np.uint8), "uint8")
    (tmp_path / "fake.png").write_bytes((tmp_path / "real.bmp").read_bytes())
    return tmp_path / "fake.png", "bmp images are not supported"


def truncated_tiff(tmp_path):  # directory written last (OIIO's zip TIFF): lost with the tail
    return truncated(tmp_path, "tif"), "not a readable image"


def truncated_tiff_strips(tmp_path):  # directory first: the file opens, its pixel data does not read
    full = oiio_write(tmp_path / "raw.tif", np.zeros((64, 64, 3), np.uint16), "uint16", compression="none")
    cut = tmp_path / "strips.tif"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    assert oiio.ImageInput.open(str(cut)) is not None
    return cut, "truncated"


def truncated_png(tmp_path):
    return truncated(tmp_path, "png"), "truncated"


def truncated_jpeg(tmp_path):
    return truncated(tmp_path, "jpg"), "truncated"


def truncated_exr(tmp_path):
    return truncated(tmp_path, "exr"), "truncated"


def grayscale(tmp_path):
    return oiio_write(tmp_path / "gray.png", np.zeros((16, 16, 1), np.uint8), "uint8"), "1 channel"


def two_channels(tmp_path):
    return oiio_write(tmp_path / "ya.tif", np.zeros((16, 16, 2), np.uint16), "uint16"), "2 channels"


def nan_exr(tmp_path):
    px = rgb().transpose(1, 2, 0).copy()
    px[3, 4, 1] = np.nan
    return oiio_write(tmp_path / "nan.exr", px, "float"), "NaN/Inf"


def inf_exr(tmp_path):
    return raw_exr(tmp_path / "inf.exr", {"R": np.full((16, 16), np.inf, np.float32),
                                          "G": np.zeros((16, 16), np.float32),
                                          "B": np.zeros((16, 16), np.float32)}), "NaN/Inf"


def hdr_exr(tmp_path):
    return oiio_write(tmp_path / "hdr.exr", 3 * rgb().transpose(1, 2, 0).copy(), "float"), "expected [0, 1]"


def maps_exr_as_scan(tmp_path):
    (path,) = mapio.write_maps(tmp_path / "maps.exr", good_stack())
    return path, "expected R, G, B"


def gamma22_png(tmp_path):
    path = oiio_write(tmp_path / "g22.png", np.zeros((16, 16, 3), np.uint8), "uint8",
                      **{"oiio:ColorSpace": "Gamma2.2"})
    return path, "colour space"


SCAN_CASES = [missing, directory, empty, garbage, text_named_tif, bmp_named_png, truncated_tiff, truncated_tiff_strips, truncated_png,
              truncated_jpeg, truncated_exr, grayscale, two_channels, nan_exr, inf_exr, hdr_exr, maps_exr_as_scan,
              gamma22_png]


@pytest.mark.parametrize("case", SCAN_CASES, ids=[c.__name__ for c in SCAN_CASES])
def test_bad_scan(tmp_path, case):
    path, words = case(tmp_path)
    with pytest.raises(UnreadableImage) as err:
        io.read_scan(path)
    assert str(path) in str(err.value)
    assert words in str(err.value)


def test_grayscale_message_says_expected_rgb(tmp_path):
    path, _ = grayscale(tmp_path)
    with pytest.raises(UnreadableImage, match=r"1 channel \(grayscale\), expected RGB \(3\)"):
        io.read_scan(path)


def test_too_large_from_the_header(tmp_path):
    path = io.write_scan(tmp_path / "big.tif", rgb(32, 32))
    with pytest.raises(ImageTooLarge) as err:
        io.read_scan(path, max_pixels=1000)
    assert "big.tif" in str(err.value) and "32x32 = 1024 pixels" in str(err.value)


def test_bad_max_pixels_env(tmp_path, monkeypatch):
    monkeypatch.setenv(io.MAX_PIXELS_ENV, "lots")
    with pytest.raises(UmatError, match="UMAT_AL_MAX_PIXELS='lots'"):
        io.read_scan(tmp_path / "whatever.png")


def test_write_into_missing_directory(tmp_path):
    with pytest.raises(UnwritableImage, match="does not exist"):
        io.write_scan(tmp_path / "no" / "such" / "dir.png", rgb())


# -- map stacks: each case makes a bad stack and returns (file to read, class, file named, words) ---------

def exr_arrays(arr: np.ndarray) -> dict[str, np.ndarray]:
    return {name: arr[i].astype(np.float32) for i, name in enumerate(CHANNELS)}


def maps_missing_channels(tmp_path):
    arr = good_stack().to_array()
    path = raw_exr(tmp_path / "two.exr", {"normal.X": arr[0], "normal.Y": arr[1]})
    return path, BadMaps, path, "missing channel(s) normal.Z, roughness.Y, specular.Y"


def maps_nan(tmp_path):
    arr = good_stack().to_array()
    arr[4, 2, 2] = np.nan
    path = raw_exr(tmp_path / "nan.exr", exr_arrays(arr))
    return path, BadMaps, path, "NaN/Inf"


def maps_not_unit(tmp_path):
    arr = good_stack().to_array()
    arr[0:3] *= 0.5
    path = raw_exr(tmp_path / "short.exr", exr_arrays(arr))
    return path, BadMaps, path, "not unit vectors"


def maps_inward(tmp_path):
    arr = good_stack().to_array()
    arr[2, 5:8] = -1.0
    path = raw_exr(tmp_path / "inward.exr", exr_arrays(arr))
    return path, BadMaps, path, "point into the surface"


def maps_rough_out_of_range(tmp_path):
    arr = good_stack().to_array()
    arr[3, 0, 0] = 1.7
    path = raw_exr(tmp_path / "rough.exr", exr_arrays(arr))
    return path, BadMaps, path, "roughness spans"


def maps_garbage_exr(tmp_path):
    (tmp_path / "junk.exr").write_bytes(b"\x76\x2f\x31\x01" + bytes(200))
    return tmp_path / "junk.exr", UnreadableImage, tmp_path / "junk.exr", "not a readable image"


def maps_png_named_exr(tmp_path):
    png = io.write_scan(tmp_path / "a.png", rgb())
    (tmp_path / "a.exr").write_bytes(png.read_bytes())
    return tmp_path / "a.exr", UnreadableImage, tmp_path / "a.exr", "not OpenEXR"


def maps_missing_sibling(tmp_path):
    written = mapio.write_maps(tmp_path / "m.png", good_stack())
    written[2].unlink()
    return written[0], BadMaps, written[0], "missing m_specular.png"


def maps_sibling_other_size(tmp_path):
    written = mapio.write_maps(tmp_path / "m.tif", good_stack())
    mapio.write_maps(tmp_path / "small.tif", good_stack(8, 8))
    (tmp_path / "small_roughness.tif").replace(written[1])
    return written[0], BadMaps, written[1], "is 8x8 but m_normal.tif is 16x16"


def maps_colour_roughness(tmp_path):
    written = mapio.write_maps(tmp_path / "m.png", good_stack())
    io.write_scan(written[1], rgb())
    return written[0], BadMaps, written[1], "channels that differ"


def maps_gray_normals(tmp_path):
    written = mapio.write_maps(tmp_path / "m.png", good_stack())
    oiio_write(written[0], np.full((16, 16, 1), 40000, np.uint16), "uint16")
    return written[1], BadMaps, written[0], "1 channel(s), expected RGB-encoded normals"


def maps_normals_not_encoded(tmp_path):
    written = mapio.write_maps(tmp_path / "m.png", good_stack())
    flat = np.zeros((16, 16, 3), np.uint16)
    flat[..., 2] = 65535  # n = (0,0,1) stored raw instead of (0.5,0.5,1)
    oiio_write(written[0], flat, "uint16")
    return written[0], BadMaps, written[0], "(n+1)/2"


def maps_wrong_suffix(tmp_path):
    path = io.write_scan(tmp_path / "m.jpg", rgb(), bits=8)
    return path, BadMaps, path, "not '.jpg'"


def maps_too_large(tmp_path):
    (path,) = mapio.write_maps(tmp_path / "m.exr", good_stack(32, 32))
    return path, ImageTooLarge, path, "over the limit of 1000"


MAP_CASES = [maps_missing_channels, maps_nan, maps_not_unit, maps_inward, maps_rough_out_of_range, maps_garbage_exr,
             maps_png_named_exr, maps_missing_sibling, maps_sibling_other_size, maps_colour_roughness,
             maps_gray_normals, maps_normals_not_encoded, maps_wrong_suffix, maps_too_large]


@pytest.mark.parametrize("case", MAP_CASES, ids=[c.__name__ for c in MAP_CASES])
def test_bad_maps(tmp_path, monkeypatch, case):
    path, kind, named, words = case(tmp_path)
    monkeypatch.setenv(io.MAX_PIXELS_ENV, "1000")
    with pytest.raises(kind) as err:
        mapio.read_maps(path)
    assert str(named) in str(err.value)
    assert words in str(err.value)


def test_size_mismatch_between_scan_and_maps(tmp_path):
    scan = io.read_scan(io.write_scan(tmp_path / "s.tif", rgb(16, 24)))
    with pytest.raises(BadMaps) as err:
        mapio.check_same_size(scan, good_stack(16, 16), source="m-0001 (s.tif, m.exr)")
    assert "m-0001 (s.tif, m.exr)" in str(err.value) and "24x16" in str(err.value) and "16x16" in str(err.value)


def test_write_maps_refuses_an_invalid_stack(tmp_path):
    bad = good_stack()
    bad = MapStack(bad.normals * 2, bad.roughness, bad.specular)
    with pytest.raises(BadMaps, match="m.exr"):
        mapio.write_maps(tmp_path / "m.exr", bad)
    assert list(tmp_path.iterdir()) == []


# -- decompression bombs and libtiff's error floods -----------------------------------------------

def test_huge_dimensions_are_refused_before_decoding(tmp_path, monkeypatch):
    from test_import_bad_input import huge_png

    path = huge_png(tmp_path / "bomb.png", 30000)  # 2.6 MB claiming 30000² 16-bit RGB
    assert path.stat().st_size < 3_000_000

    def must_not_decode(inp, path, kind="float"):
        raise AssertionError(f"{path} was decoded")

    monkeypatch.setattr(io, "pixels", must_not_decode)
    with pytest.raises(ImageTooLarge) as err:
        io.read_scan(path)
    assert str(path) in str(err.value) and "30000x30000 pixels x 3 channels" in str(err.value)
    assert "10.8 GB decoded" in str(err.value) and io.MAX_BYTES_ENV in str(err.value)


def test_decoded_bytes_limit_applies_to_maps_and_is_configurable(tmp_path, monkeypatch):
    (path,) = mapio.write_maps(tmp_path / "m.exr", good_stack(32, 32))  # 32² x 5 channels x 4 bytes = 20480
    monkeypatch.setenv(io.MAX_BYTES_ENV, "20000")
    with pytest.raises(ImageTooLarge, match="m.exr: 32x32 pixels x 5 channels would take"):
        mapio.read_maps(path)
    monkeypatch.setenv(io.MAX_BYTES_ENV, "20480")
    assert mapio.read_maps(path).size == (32, 32)
    monkeypatch.setenv(io.MAX_BYTES_ENV, "4 GB")
    with pytest.raises(UmatError, match="UMAT_AL_MAX_BYTES='4 GB' is not a whole number of bytes"):
        io.read_scan(path)


def test_a_header_only_tiff_gives_one_short_line(tmp_path):
    from test_import_bad_input import header_only_tiff

    path = header_only_tiff(tmp_path / "hdr.tif", 4000, 4000)  # libtiff: one "read error" per strip
    with pytest.raises(UnreadableImage) as err:
        io.read_scan(path)
    message = str(err.value)
    assert "\n" not in message and len(message) < len(str(path)) + 400, len(message)
    assert message.startswith(f"{path}: pixel data is truncated or corrupt") and "(and 3999 more like it)" in message


def test_one_line_keeps_each_kind_of_line_once_and_is_short():
    flood = "\n".join(f"strip {i}: read error at {i * 7}" for i in range(4000)) + "\nPNG library error\n"
    assert io._one_line(flood) == "strip 0: read error at 0 (and 3999 more like it); PNG library error"
    long = io._one_line("; ".join(f"distinct line {chr(65 + i % 26) * 5}" for i in range(100)))
    assert len(long) == io.MAX_ERROR_CHARS and long.endswith("…")


@pytest.mark.parametrize("name", ["maps.exr", "scan.tif", "scan.png", "scan.jpg"])
def test_a_link_to_a_text_file_is_named_not_quoted(tmp_path, name):
    """A maps or scan file that links to /etc/passwd-like text: the message names the problem and
    quotes none of the file's bytes (OIIO's own error says `magic 0x746F6F72 …` for EXR)."""
    secret = tmp_path / "passwd"
    secret.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n")
    link = tmp_path / name
    link.symlink_to(secret)
    with pytest.raises(UnreadableImage) as err:
        mapio.read_maps(link) if name.endswith(".exr") else io.read_scan(link)
    message = str(err.value)
    assert message == f"{link}: not a readable image (not an OpenEXR, PNG, TIFF or JPEG file)"
    data, text = secret.read_bytes(), message.lower().replace(str(tmp_path).lower(), "")
    words = {data[i:i + n] for n in (2, 4) for i in (0, 4)}  # the fields readers quote: magic, flags, version
    leaks = {f"{int.from_bytes(w, order):{form}}" for w in words for order in ("little", "big") for form in ("x", "d")}
    assert not [leak for leak in leaks | {data[:8].hex(), "root"} if leak in text], text


def test_a_damaged_image_still_says_what_its_reader_found(tmp_path):
    path = tmp_path / "cut.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(8))
    with pytest.raises(UnreadableImage, match=r"cut.png: not a readable image \(a damaged PNG file: "):
        io.read_scan(path)
