"""Round trips through real files: scans in every format and depth, PPI, colour decoding, map stacks."""

from __future__ import annotations

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from umat_al import io
from umat_al import mapio
from umat_al.errors import BadMaps, ImageTooLarge
from umat_al.maps import CHANNELS, MapStack
from test_io_bad_input import oiio_write

# Largest error a round trip may show, by how the file stores a channel.
TOL = {8: 0.5 / 255 + 1e-6, 16: 0.5 / 65535 + 1e-6, "half": 2.0**-11, "float": 1e-7}
SCAN_CASES = [("tif", 8), ("tif", 16), ("png", 8), ("png", 16), ("exr", 16), ("exr", 32)]


def ramp(h: int = 24, w: int = 32) -> np.ndarray:
    """A smooth (3,H,W) image covering [0,1] in every channel, JPEG-friendly."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([x / (w - 1), y / (h - 1), (x + y) / (w + h - 2)]).astype(np.float32)


def tol(ext: str, bits: int) -> float:
    return TOL[{16: "half", 32: "float"}[bits]] if ext == "exr" else TOL[bits]


@pytest.mark.parametrize("ext,bits", SCAN_CASES)
def test_scan_round_trip_linear(tmp_path, ext, bits):
    rgb = ramp()
    path = io.write_scan(tmp_path / f"scan.{ext}", rgb, bits=bits, ppi=1200.0)
    scan = io.read_scan(path)
    assert scan.rgb.shape == (3, 24, 32) and scan.rgb.dtype == np.float32
    assert scan.size == (24, 32)
    assert np.abs(scan.rgb - rgb).max() <= tol(ext, bits)
    assert (scan.bit_depth, scan.color_space, scan.channels) == (bits, "linear", 3)
    assert scan.format == {"tif": "tiff", "png": "png", "exr": "openexr"}[ext]
    assert scan.ppi == pytest.approx(1200.0, abs=0.01)
    assert scan.path == path


@pytest.mark.parametrize("ext,bits", SCAN_CASES)
def test_scan_round_trip_srgb(tmp_path, ext, bits):
    rgb = ramp()
    scan = io.read_scan(io.write_scan(tmp_path / f"scan.{ext}", rgb, bits=bits, srgb=True))
    assert scan.color_space == "srgb"
    # quantisation happens on the encoded value; the decoding curve's slope is at most 2.28 (at 1.0)
    assert np.abs(scan.rgb - rgb).max() <= 2.5 * tol(ext, bits)


@pytest.mark.parametrize("srgb", [False, True])
def test_jpeg_round_trip(tmp_path, srgb):
    rgb = ramp(32, 32)
    scan = io.read_scan(io.write_scan(tmp_path / "scan.jpg", rgb, bits=8, srgb=srgb, ppi=600.0))
    assert (scan.format, scan.bit_depth, scan.color_space) == ("jpeg", 8, "srgb" if srgb else "linear")
    assert np.abs(scan.rgb - rgb).mean() < 0.01
    assert scan.ppi == pytest.approx(600.0)


def test_jpeg_needs_8_bits(tmp_path):
    with pytest.raises(ValueError, match="bits=8"):
        io.write_scan(tmp_path / "scan.jpg", ramp(), bits=16)


@pytest.mark.parametrize("ext", ["tif", "png", "jpg", "exr"])
def test_no_ppi_reads_back_none(tmp_path, ext):
    scan = io.read_scan(io.write_scan(tmp_path / f"scan.{ext}", ramp(), bits=8 if ext == "jpg" else 16, ppi=None))
    assert scan.ppi is None


def test_ppi_in_centimetres_is_converted(tmp_path):
    path = tmp_path / "cm.tif"
    oiio_write(path, np.zeros((16, 16, 3), np.uint16), "uint16", XResolution=400.0, YResolution=400.0,
                ResolutionUnit="cm")
    assert io.read_scan(path).ppi == pytest.approx(1016.0)


@pytest.mark.parametrize("ext,unit", [("tif", "in"), ("png", "inch")])
def test_ppi_units_as_oiio_reports_them(tmp_path, ext, unit):
    path = io.write_scan(tmp_path / f"scan.{ext}", ramp(), ppi=1000.0)
    inp = oiio.ImageInput.open(str(path))
    assert inp.spec().get_string_attribute("ResolutionUnit") == unit
    inp.close()
    assert io.read_scan(path).ppi == pytest.approx(1000.0, abs=0.01)


def test_srgb_decode_is_the_srgb_curve(tmp_path):
    path = tmp_path / "gray128.tif"
    oiio_write(path, np.full((16, 16, 3), 128, np.uint8), "uint8", **{"oiio:ColorSpace": "sRGB"})
    scan = io.read_scan(path)
    assert scan.color_space == "srgb"
    assert scan.rgb[:, 3, 5] == pytest.approx([0.21586] * 3, abs=1e-4)


@pytest.mark.parametrize("ext,fmt,value,expected", [
    ("tif", "uint8", 128, 0.21586),      # untagged 8-bit: sRGB
    ("tif", "uint16", 32768, 0.50001),   # untagged 16-bit: linear
    ("exr", "float", 0.5, 0.5),          # untagged float: linear
])
def test_untagged_files_follow_the_bit_depth_rule(tmp_path, ext, fmt, value, expected):
    path = tmp_path / f"untagged.{ext}"
    oiio_write(path, np.full((16, 16, 3), value, {"uint8": np.uint8, "uint16": np.uint16}.get(fmt, np.float32)),
                fmt)
    assert float(io.read_scan(path).rgb.mean()) == pytest.approx(expected, abs=1e-4)


def _bare_png(path, bits: int, value: int) -> None:
    """A 16x16 RGB PNG with no colour chunk at all (OIIO still claims sRGB for it)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\x00" + np.full(16 * 3, value, f">u{bits // 8}").tobytes()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, bits, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(row * 16)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("bits,value,expected,space", [(8, 128, 0.21586, "srgb"), (16, 32768, 0.50001, "linear")])
def test_png_without_colour_chunks_follows_the_rule(tmp_path, bits, value, expected, space):
    path = tmp_path / "bare.png"
    _bare_png(path, bits, value)
    scan = io.read_scan(path)
    assert scan.color_space == space
    assert float(scan.rgb.mean()) == pytest.approx(expected, abs=1e-4)


def test_png_linear_round_trip_is_tagged_gamma_1(tmp_path):
    path = io.write_scan(tmp_path / "lin.png", ramp(), bits=8, srgb=False)
    inp = oiio.ImageInput.open(str(path))
    assert inp.spec().get_string_attribute("oiio:ColorSpace") == "lin_rec709_scene"
    inp.close()
    assert io.read_scan(path).color_space == "linear"


def test_rgba_drops_alpha(tmp_path):
    path = tmp_path / "rgba.png"
    px = np.zeros((16, 16, 4), np.uint16)
    px[..., 0], px[..., 3] = 65535, 1000
    oiio_write(path, px, "uint16")
    scan = io.read_scan(path)
    assert scan.rgb.shape == (3, 16, 16) and scan.channels == 4
    assert scan.rgb[0].min() == pytest.approx(1.0) and scan.rgb[1:].max() == 0.0


def test_max_pixels_env_and_argument(tmp_path, monkeypatch):
    path = io.write_scan(tmp_path / "s.png", ramp(16, 16))
    monkeypatch.setenv(io.MAX_PIXELS_ENV, "100")
    with pytest.raises(ImageTooLarge):
        io.read_scan(path)
    assert io.read_scan(path, max_pixels=256).size == (16, 16)


def test_write_is_atomic_and_replaces(tmp_path):
    path = io.write_scan(tmp_path / "s.tif", ramp())
    io.write_scan(path, np.zeros((3, 8, 8), np.float32))
    assert io.read_scan(path).size == (8, 8)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.tif"]  # no temp file left behind


def test_write_refuses_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        io.write_scan(tmp_path / "s.png", np.zeros((16, 16, 3), np.float32))
    with pytest.raises(ValueError, match="expected \\[0, 1\\]"):
        io.write_scan(tmp_path / "s.png", ramp() * 2)
    with pytest.raises(ValueError, match="extension"):
        io.write_scan(tmp_path / "s.bmp", ramp())
    assert list(tmp_path.iterdir()) == []


def test_preview_is_8bit_png(tmp_path):
    gray = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(1, 16, 16)
    for arr, channels in ((ramp(16, 16), 3), (gray, 1)):
        path = io.write_preview(tmp_path / f"p{channels}.png", arr)
        inp = oiio.ImageInput.open(str(path))
        spec = inp.spec()
        assert (inp.format_name(), str(spec.format), spec.nchannels) == ("png", "uint8", channels)
        px = inp.read_image(0, 0, 0, channels, "uint8").reshape(16, 16, channels)
        inp.close()
        expected = np.round(io.linear_to_srgb(arr).transpose(1, 2, 0) * 255)
        assert np.abs(px.astype(np.float32) - expected).max() <= 1


def png_colour_chunks(path) -> set[bytes]:
    """The colour chunks of a PNG file (sRGB, gAMA, cHRM, iCCP)."""
    data = path.read_bytes()
    return {c for c in (b"sRGB", b"gAMA", b"cHRM", b"iCCP") if c in data}


def test_a_colour_preview_is_tagged_srgb_and_a_data_preview_is_not(tmp_path):
    """Outside tools read a PNG tagged sRGB as colour and decode it: maps and σ must carry no tag."""
    arr = ramp(16, 16)
    assert b"sRGB" in png_colour_chunks(io.write_preview(tmp_path / "scan.png", arr))
    assert png_colour_chunks(io.write_preview(tmp_path / "normal.png", arr, srgb=False)) == set()


# -- map stacks -----------------------------------------------------------------------------------

def stack(h: int = 20, w: int = 28) -> MapStack:
    """Normals tilted up the image (+Y) on the left, right on the right; smooth roughness/specular."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    tilt = 0.6 * (x / (w - 1)) - 0.3
    n = np.stack([tilt, 0.4 * (1 - x / (w - 1)), np.ones_like(x)])
    n /= np.linalg.norm(n, axis=0, keepdims=True)
    return MapStack(n.astype(np.float32), (y / (h - 1))[None].astype(np.float32),
                    (0.2 + 0.5 * x / (w - 1))[None].astype(np.float32))


@pytest.mark.parametrize("half", [False, True])
def test_maps_exr_round_trip(tmp_path, half):
    ref = stack()
    (path,) = mapio.write_maps(tmp_path / "m.exr", ref, half=half)
    back = mapio.read_maps(path)
    atol = 2e-3 if half else 1e-6
    assert np.allclose(back.to_array(), ref.to_array(), atol=atol)
    assert mapio.map_files(path) == [path]
    exr = OpenEXR.File(str(path), separate_channels=True)
    chans = exr.channels()
    assert set(chans) == set(CHANNELS)
    assert chans["roughness.Y"].pixels.dtype == (np.float16 if half else np.float32)


@pytest.mark.parametrize("ext", ["png", "tif", "tiff"])
def test_maps_per_file_round_trip(tmp_path, ext):
    ref = stack()
    written = mapio.write_maps(tmp_path / f"m.{ext}", ref)
    assert [p.name for p in written] == [f"m_normal.{ext}", f"m_roughness.{ext}", f"m_specular.{ext}"]
    for p in written:
        inp = oiio.ImageInput.open(str(p))
        assert str(inp.spec().format) == "uint16"
        inp.close()
    for start in [tmp_path / f"m.{ext}", *written]:  # any one of the files finds its siblings
        assert mapio.map_files(start) == written
        back = mapio.read_maps(start)
        assert np.allclose(back.to_array(), ref.to_array(), atol=1e-4)


def test_normals_encoding_and_plus_y_up(tmp_path):
    ref = stack()
    normal_png = mapio.write_maps(tmp_path / "m.png", ref)[0]
    inp = oiio.ImageInput.open(str(normal_png))
    rgb = inp.read_image(0, 0, 0, 3, "float").transpose(2, 0, 1)
    inp.close()
    assert np.abs(rgb - (ref.normals + 1) / 2).max() <= TOL[16]
    # the left column is tilted up the image: n_y > 0, stored green > 0.5, same rows (no flip)
    assert ref.normals[1, :, 0].min() > 0.3 and rgb[1, :, 0].min() > 0.65
    assert mapio.read_maps(normal_png).normals[1, :, 0].min() > 0.3
    assert all(png_colour_chunks(p) == set() for p in mapio.write_maps(tmp_path / "m.png", ref))  # data, not colour


def test_read_maps_normalises(tmp_path):
    ref = stack()
    slightly_long = MapStack(ref.normals * 1.01, ref.roughness, ref.specular)
    (path,) = mapio.write_maps(tmp_path / "m.exr", slightly_long)
    norm = np.linalg.norm(mapio.read_maps(path).normals, axis=0)
    assert np.abs(norm - 1).max() < 1e-5


def test_check_same_size(tmp_path):
    scan = io.read_scan(io.write_scan(tmp_path / "s.png", ramp(20, 28)))
    mapio.check_same_size(scan, stack(20, 28), source="m1")
    with pytest.raises(BadMaps, match=r"m1: scan s.png is 28x20 but its maps are 16x20"):
        mapio.check_same_size(scan, stack(20, 16), source="m1")
