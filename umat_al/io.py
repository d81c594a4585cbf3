"""Image files in and out: scans (RGB) and previews (OpenImageIO), the OIIO plumbing `mapio` shares,
and the atomic writer that every file the product writes goes through.

Arrays are channel first, float32: a scan's `rgb` is (3,H,W) LINEAR RGB in [0,1] whatever the file
held.  Every file the product writes goes through `atomic` (or `atomic_dir` for a folder): a
temp name in the target's folder, then `os.replace`, with the mode an ordinary open() gives.

Colour rule (how the file's numbers become linear light):

1. An explicit linear tag wins: OIIO reports a linear `oiio:ColorSpace` (PNG gAMA 1.0, EXR
   attribute), or the file has the EXIF 2.3 Gamma tag = 1.0 (TIFF/JPEG, which have no linear tag
   OIIO reads back; `write_scan(..., srgb=False)` writes it, with EXIF ColorSpace "uncalibrated").
2. A file tagged sRGB (`oiio:ColorSpace`; TIFF/JPEG EXIF ColorSpace = 1, PNG sRGB chunk; every JPEG)
   is decoded with the sRGB curve.  A PNG counts as tagged only if it has an sRGB, gAMA, iCCP or
   cICP chunk (OIIO claims sRGB for every PNG, so the chunks are read here).
3. Untagged: 8-bit -> sRGB curve; 16-bit, half and float -> linear as stored.
Any other encoding (e.g. gamma 2.2) is refused with UnreadableImage rather than guessed.  ICC
profiles are not interpreted: a 16-bit TIFF with only an ICC profile counts as untagged (linear).

What each format gives back (what `write_scan` writes, and how `read_scan` reads it):

| format  | bits (Scan.bit_depth)   | colour tags read            | PPI tags, unit as OIIO reports |
| ------- | ----------------------- | --------------------------- | ------------------------------ |
| TIFF    | 8, 16 (32 float read)   | EXIF ColorSpace / Gamma     | X/YResolution, "in" or "cm"    |
| PNG     | 8, 16                   | sRGB / gAMA chunks          | pHYs, "inch" (stored per metre)|
| JPEG    | 8                       | always sRGB unless Gamma=1  | JFIF density, "in" or "cm"     |
| OpenEXR | 16 (half), 32 (float)   | oiio:ColorSpace attribute   | XResolution attribute, "in"    |

PPI: "in"/"inch" as is, "cm" times 2.54; no unit, "none" or no XResolution -> None.  X is used.
Channels: 1 (grayscale) and 2 are refused; RGBA drops alpha (colour as stored, not premultiplied);
EXR scans need R, G, B channels.
Float scans must be finite and in [0,1].  TIFF/JPEG Orientation tags are not applied.
A file of several images (TIFF pages, EXR parts) is refused, and pixels are read in display space
(an EXR's data window cropped to its display window, or refused): `umat_al.image_layout`.

Decompression bombs are refused from the header, before any pixel is decoded: more than
`UMAT_AL_MAX_PIXELS` pixels (default 32768²), or more than `UMAT_AL_MAX_BYTES` bytes once decoded
(width × height × channels × 4, the float32 the readers produce; default 4 GiB, a 1000-PPI A4 scan
is 1.2 GB), since a small file can claim a huge image (a 2.6 MB PNG of 30000² pixels).

Map stacks on disk are `umat_al.mapio`.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import OpenImageIO as oiio

from umat_al.errors import ImageTooLarge, UmatError, UnreadableImage, UnwritableImage
from umat_al.image_layout import check_single_image, in_display_window

DEFAULT_MAX_PIXELS: int = 32768 * 32768
MAX_PIXELS_ENV = "UMAT_AL_MAX_PIXELS"
DEFAULT_MAX_BYTES: int = 4 << 30
MAX_BYTES_ENV = "UMAT_AL_MAX_BYTES"
#: Bytes per channel of a decoded image: the readers hand back float32 (or narrower) arrays.
DECODED_CHANNEL_BYTES = 4
#: The longest OIIO error text quoted in a message (libtiff can say one line per strip).
MAX_ERROR_CHARS = 300

FORMATS = {".tif": "tiff", ".tiff": "tiff", ".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".exr": "openexr"}
_BITS = {"tiff": (8, 16), "png": (8, 16), "jpeg": (8,), "openexr": (16, 32)}
_BITS_OF_TYPE = {"uint8": 8, "int8": 8, "uint16": 16, "int16": 16, "half": 16, "uint32": 32, "int32": 32,
                 "float": 32, "double": 64}
_PNG_COLOUR_CHUNKS = (b"sRGB", b"gAMA", b"iCCP", b"cICP")


@dataclass(frozen=True, eq=False)
class Scan:
    """A flatbed scan: rgb (3,H,W) float32 linear in [0,1], and what the file said about itself."""

    rgb: np.ndarray
    ppi: float | None
    bit_depth: int
    color_space: str
    channels: int
    format: str
    path: Path

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return tuple(self.rgb.shape[1:])


# -- colour ---------------------------------------------------------------------------------------

def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB decoding curve (IEC 61966-2-1), elementwise, float32."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB encoding curve, elementwise, float32 (inputs clipped to >= 0)."""
    x = np.maximum(np.asarray(x, dtype=np.float32), 0.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


@lru_cache(maxsize=2)
def _srgb_table(bits: int) -> np.ndarray:
    """Linear value of every code of a `bits`-bit sRGB file."""
    return srgb_to_linear(np.arange(1 << bits, dtype=np.float64) / ((1 << bits) - 1))


@lru_cache(maxsize=1)
def _colour_config() -> oiio.ColorConfig:
    return oiio.ColorConfig()


def _classify(name: str) -> str | None:
    """'srgb', 'linear', or None for a colour space we do not decode."""
    cfg = _colour_config()
    if cfg.equivalent(name, "srgb_rec709_scene") or cfg.equivalent(name, "srgb_rec709_display"):
        return "srgb"
    if cfg.equivalent(name, "lin_rec709_scene") or name.lower() in ("linear", "scene_linear"):
        return "linear"
    return None


def _png_colour_tagged(path: Path) -> bool:
    """True if the PNG has a chunk that states its encoding (reads chunk headers up to IDAT)."""
    with open(path, "rb") as f:
        f.seek(8)
        while len(head := f.read(8)) == 8:
            length, kind = struct.unpack(">I4s", head)
            if kind in _PNG_COLOUR_CHUNKS:
                return True
            if kind in (b"IDAT", b"IEND"):
                return False
            f.seek(length + 4, os.SEEK_CUR)
    return False


def _encoding(spec: oiio.ImageSpec, fmt: str, bits: int, path: Path) -> str:
    if abs(spec.get_float_attribute("Exif:Gamma", 0.0) - 1.0) < 1e-3:
        return "linear"
    name = spec.get_string_attribute("oiio:ColorSpace", "")
    if fmt == "png" and not _png_colour_tagged(path):
        name = ""
    if name:
        kind = _classify(name)
        if kind is None:
            raise UnreadableImage(f"{path}: encoded in colour space {name!r}; UMat-AL reads sRGB or linear "
                                  f"RGB (convert it, e.g. oiiotool {path.name} --colorconvert {name!r} "
                                  f"lin_rec709_scene -o out.exr)")
        return kind
    return "srgb" if bits == 8 else "linear"


def _ppi(spec: oiio.ImageSpec) -> float | None:
    x = spec.get_float_attribute("XResolution", 0.0)
    unit = spec.get_string_attribute("ResolutionUnit", "").lower()
    if not np.isfinite(x) or x <= 0:
        return None
    if unit in ("in", "inch", "inches"):
        return float(x)
    if unit in ("cm", "centimeter", "centimeters"):
        return float(x) * 2.54
    return None


# -- reading --------------------------------------------------------------------------------------

def _limit(given: int | None, env: str, default: int, unit: str) -> int:
    if given is not None:
        return int(given)
    value = os.environ.get(env, "").strip()
    if not value:
        return default
    try:
        return int(value)
    except ValueError:
        raise UmatError(f"{env}={value!r} is not a whole number of {unit}") from None


def pixel_limit(max_pixels: int | None) -> int:
    """The most pixels an image may have: `max_pixels`, else $UMAT_AL_MAX_PIXELS, else 32768²."""
    return _limit(max_pixels, MAX_PIXELS_ENV, DEFAULT_MAX_PIXELS, "pixels")


def byte_limit(max_bytes: int | None = None) -> int:
    """The most bytes an image may take decoded: `max_bytes`, else $UMAT_AL_MAX_BYTES, else 4 GiB."""
    return _limit(max_bytes, MAX_BYTES_ENV, DEFAULT_MAX_BYTES, "bytes")


def _one_line(message: str, *, limit: int = MAX_ERROR_CHARS) -> str:
    """OIIO's errors as one short line for the CLI: each kind of line once (lines that differ only in
    their numbers, like libtiff's one per strip, are one kind, with a count), at most `limit` characters."""
    kinds: dict[str, list] = {}
    for line in message.splitlines():
        if line := line.strip():
            kinds.setdefault(re.sub(r"\d+", "#", line), [line, 0])[1] += 1
    text = "; ".join(first if n == 1 else f"{first} (and {n - 1} more like it)" for first, n in kinds.values())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _gb(n: int) -> str:
    return f"{n / 1e9:.3g} GB"


def _check_file(path: Path) -> None:
    if not path.exists():
        raise UnreadableImage(f"{path}: no such file")
    if path.is_dir():
        raise UnreadableImage(f"{path}: is a directory, expected an image file")
    if path.stat().st_size == 0:
        raise UnreadableImage(f"{path}: file is empty (0 bytes)")


#: The first bytes of each format read here (TIFF: either byte order, BigTIFF too).
_SIGNATURES = {"OpenEXR": (b"\x76\x2f\x31\x01",), "PNG": (b"\x89PNG\r\n\x1a\n",), "JPEG": (b"\xff\xd8\xff",),
               "TIFF": (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")}


def _why_unreadable(path: Path, error: str) -> str:
    """Why OIIO could not open `path`, without quoting the file: its readers put a file's first
    bytes in their errors (`magic 0x746F6F72…`), which for a link to /etc/passwd is its content.
    A file that starts like none of the formats is named as such; OIIO's own words are kept only
    for one that does (a damaged image, whose bytes are an image's)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        return e.strerror or type(e).__name__
    fmt = next((name for name, sigs in _SIGNATURES.items() if head.startswith(sigs)), None)
    if fmt is None:
        return "not an OpenEXR, PNG, TIFF or JPEG file"
    return f"a damaged {fmt} file: {_one_line(error) or 'unknown error'}"


@contextmanager
def opened(path: Path, limit: int) -> Iterator[oiio.ImageInput]:
    """Open `path` with OIIO, refusing it from the header alone if it has more than `limit` pixels
    or would take more than `byte_limit()` bytes decoded."""
    _check_file(path)
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # colour as stored, not multiplied by alpha
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise UnreadableImage(f"{path}: not a readable image ({_why_unreadable(path, oiio.geterror())})")
    try:
        spec = inp.spec()
        if spec.width * spec.height > limit:
            raise ImageTooLarge(f"{path}: {spec.width}x{spec.height} = {spec.width * spec.height} pixels is over "
                                f"the limit of {limit} (raise it with {MAX_PIXELS_ENV} or max_pixels=)")
        decoded, most = spec.width * spec.height * spec.nchannels * DECODED_CHANNEL_BYTES, byte_limit()
        if decoded > most:
            raise ImageTooLarge(f"{path}: {spec.width}x{spec.height} pixels x {spec.nchannels} channels would take "
                                f"{_gb(decoded)} decoded, over the limit of {_gb(most)}; refused before "
                                f"decoding (raise it with {MAX_BYTES_ENV}=BYTES)")
        check_single_image(inp, path)
        yield inp
    finally:
        inp.close()


def pixels(inp: oiio.ImageInput, path: Path, kind: str = "float") -> np.ndarray:
    """All channels as (H,W,C) in display space (`image_layout.in_display_window`): float32
    (integer types scaled to [0,1]), or `kind` ("uint8"...)."""
    spec = inp.spec()
    px = inp.read_image(0, 0, 0, spec.nchannels, kind)
    if px is None or inp.has_error:
        why = _one_line(inp.geterror() or oiio.geterror()) or "no pixel data"
        raise UnreadableImage(f"{path}: pixel data is truncated or corrupt ({why})")
    return in_display_window(np.asarray(px).reshape(spec.height, spec.width, spec.nchannels), spec, path)


def _format(inp: oiio.ImageInput, path: Path) -> str:
    fmt = inp.format_name()
    if fmt not in _BITS:
        raise UnreadableImage(f"{path}: {fmt} images are not supported; use TIFF, PNG, JPEG or OpenEXR")
    return fmt


def _rgb_channels(spec: oiio.ImageSpec, fmt: str, path: Path) -> list[int]:
    n, names = spec.nchannels, list(spec.channelnames)
    if n == 1:
        raise UnreadableImage(f"{path}: 1 channel (grayscale), expected RGB (3); convert it to RGB")
    if fmt == "openexr":
        if not all(c in names for c in "RGB"):
            hint = "; it looks like a map stack (read it as measurements)" if "normal.X" in names else ""
            raise UnreadableImage(f"{path}: channels {', '.join(names)}; expected R, G, B{hint}")
        return [names.index(c) for c in "RGB"]
    if n not in (3, 4):
        raise UnreadableImage(f"{path}: {n} channels, expected RGB (3) or RGBA (4)")
    return [0, 1, 2]


def _check_float_values(arr: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        raise UnreadableImage(f"{path}: {what} has {int(bad.sum())} NaN/Inf values")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0.0 or hi > 1.0:
        raise UnreadableImage(f"{path}: {what} values span [{lo:.4g}, {hi:.4g}], expected [0, 1]; "
                              f"scale or clip it")


def read_scan(path: str | os.PathLike, *, max_pixels: int | None = None) -> Scan:
    """Read a TIFF/PNG/JPEG/EXR scan as linear RGB (see the module's colour rule)."""
    path = Path(path)
    with opened(path, pixel_limit(max_pixels)) as inp:
        spec = inp.spec()
        fmt = _format(inp, path)
        chans = _rgb_channels(spec, fmt, path)
        native = str(spec.format)
        bits = _BITS_OF_TYPE.get(native, 32)
        encoding = _encoding(spec, fmt, bits, path)
        by_table = encoding == "srgb" and native in ("uint8", "uint16")  # 8/16-bit sRGB: a lookup, fast
        if by_table:
            rgb = _srgb_table(bits)[pixels(inp, path, native)[..., chans].transpose(2, 0, 1)]
        else:
            rgb = np.ascontiguousarray(pixels(inp, path)[..., chans].transpose(2, 0, 1), dtype=np.float32)
    if native in ("half", "float", "double"):
        _check_float_values(rgb, path, "scan")
    if encoding == "srgb" and not by_table:
        rgb = srgb_to_linear(rgb)
    return Scan(rgb=rgb, ppi=_ppi(spec), bit_depth=bits, color_space=encoding, channels=spec.nchannels,
                format=fmt, path=path)


# -- writing --------------------------------------------------------------------------------------

def _format_for(path: Path, allowed: tuple[str, ...] = tuple(FORMATS)) -> str:
    suffix = path.suffix.lower()
    if suffix not in allowed:
        raise ValueError(f"{path}: unknown image extension {path.suffix!r}; use one of {', '.join(allowed)}")
    return FORMATS[suffix]


def _check_array(arr: np.ndarray, channels: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[0] not in channels:
        raise ValueError(f"{what} has shape {arr.shape}, expected ({' or '.join(map(str, channels))}, H, W)")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} has {int((~np.isfinite(arr)).sum())} NaN/Inf values")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"{what} spans [{lo:.4g}, {hi:.4g}], expected [0, 1]")
    return arr


def quantise(arr: np.ndarray, bits: int, fmt: str) -> np.ndarray:
    """(C,H,W) float in [0,1] -> (H,W,C) in the file's pixel type."""
    hwc = np.ascontiguousarray(arr.transpose(1, 2, 0))
    if fmt == "openexr":
        return hwc.astype(np.float16 if bits == 16 else np.float32)
    top = (1 << bits) - 1
    return np.round(hwc * top).astype(np.uint8 if bits == 8 else np.uint16)


# -- atomic files: the one writer of every file the product makes --------------------------------

def _umask() -> int:
    """The process's umask, read from /proc where Linux has it (setting it back is not thread-safe)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o777)  # a thread creating a file meanwhile gets too few permissions, never too many
    os.umask(mask)
    return mask


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(path: Path) -> None:
    """fsync a file, or every file and folder under a folder (the folders after what they hold)."""
    if path.is_dir():
        for folder, _, names in os.walk(path, topdown=False):
            for name in names:
                if not os.path.islink(os.path.join(folder, name)):
                    _fsync(Path(folder, name))
            _fsync(Path(folder))
    else:
        _fsync(path)


def _publish(tmp: Path, path: Path, mode: int, *, fsync: bool) -> None:
    """Give `tmp` the umask's share of `mode`, rename it to `path`; with fsync, durably."""
    os.chmod(tmp, mode & ~_umask())
    if fsync:
        _fsync_tree(tmp)
    os.replace(tmp, path)
    if fsync:
        _fsync(path.parent)


def atomic(path: str | os.PathLike, write: Callable[[str], None], *, fsync: bool = False) -> Path:
    """Make `path` by `write(temp_name)`: a temp file in the same folder, then renamed into place.

    A reader sees the old file or the whole new one, never part of one, and any error removes the
    temp file and leaves `path` as it was.  The file gets the mode an ordinary open() gives a new
    file, 0666 & ~umask (not mkstemp's 0600), so whoever may read the rest of a run may read it.
    With `fsync`, the bytes are on disk before the rename, and the rename when this returns.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        _publish(Path(tmp), path, 0o666, fsync=fsync)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> Path:
    """`atomic` for bytes already in memory (JSON, HTML, CSV, a pointer file)."""
    return atomic(path, lambda tmp: Path(tmp).write_bytes(data), fsync=fsync)


def stage_dir(path: str | os.PathLike) -> Path:
    """A new, empty temp folder beside `path`, to fill and then hand to `publish_dir`."""
    path = Path(path)
    return Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))


def publish_dir(tmp: Path, path: str | os.PathLike, *, fsync: bool = False) -> Path:
    """Rename the filled folder `tmp` (from `stage_dir`) to `path`, with mkdir's mode (0777 & ~umask).

    `path` must not exist, or be empty.  With `fsync`, everything under `tmp` is on disk before the
    rename, and the rename when this returns.
    """
    _publish(tmp, Path(path), 0o777, fsync=fsync)
    return Path(path)


@contextmanager
def atomic_dir(path: str | os.PathLike, *, fsync: bool = False) -> Iterator[Path]:
    """A folder filled under a temp name (yielded) that becomes `path` when the block succeeds.

    For a folder whose files only make sense together (a checkpoint); if the block raises, the
    temp folder is removed and `path` is untouched.  The folder gets mkdir's mode; write the files
    in it with `atomic` too where a library picks its own mode (safetensors makes 0600 files).
    """
    tmp = stage_dir(path)
    try:
        yield tmp
        publish_dir(tmp, path, fsync=fsync)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_image(path: Path, write: Callable[[str], None]) -> Path:
    """`atomic` for an image file: a missing folder or a refused write is UnwritableImage."""
    if not path.parent.is_dir():
        raise UnwritableImage(f"{path}: directory {path.parent} does not exist")
    try:
        return atomic(path, write)
    except OSError as e:
        raise UnwritableImage(f"{path}: cannot write a file in {path.parent} ({e.strerror or e})") from None


def write_oiio(path: Path, fmt: str, spec: oiio.ImageSpec, pixels: np.ndarray) -> Path:
    def write(tmp: str) -> None:
        out = oiio.ImageOutput.create(fmt)
        if out is None or not out.open(tmp, spec) or not out.write_image(pixels) or not out.close():
            why = (out.geterror() if out is not None else "") or oiio.geterror()
            raise UnwritableImage(f"{path}: could not write {fmt} ({_one_line(why)})")

    return atomic_image(path, write)


#: The colour space of data (maps, σ): OIIO's PNG writer then writes no sRGB/gAMA chunk; without
#: it, it tags every PNG sRGB, and outside tools (Blender, glTF viewers) would decode a normal map.
DATA_COLORSPACE = "raw"


def oiio_spec(arr: np.ndarray, fmt: str, bits: int, *, data: bool = False) -> oiio.ImageSpec:
    """The spec of a (C,H,W) array; `data`: not colour (maps, σ), tagged as such."""
    c, h, w = arr.shape
    pixel = {(8, False): "uint8", (16, False): "uint16", (16, True): "half", (32, True): "float"}
    spec = oiio.ImageSpec(w, h, c, pixel[bits, fmt == "openexr"])
    if data:
        spec.attribute("oiio:ColorSpace", DATA_COLORSPACE)
    return spec


def write_scan(path: str | os.PathLike, rgb: np.ndarray, *, bits: int = 16, ppi: float | None = 1000.0,
               srgb: bool = False, datetime: str | None = None) -> Path:
    """Write a (3,H,W) linear RGB array in [0,1]; the extension picks the format (table above).

    `datetime` ("YYYY:MM:DD HH:MM:SS") is the file's DateTime tag; OIIO stamps the current time
    when it is None, so pass a fixed one where identical inputs must give identical bytes.
    """
    path = Path(path)
    fmt = _format_for(path)
    rgb = _check_array(rgb, (3,), "rgb")
    if bits not in _BITS[fmt]:
        raise ValueError(f"{path}: {fmt} holds {' or '.join(map(str, _BITS[fmt]))} bits per channel, "
                         f"not {bits}; pass bits={_BITS[fmt][0]}")
    spec = oiio_spec(rgb, fmt, bits)
    if srgb:
        spec.attribute("oiio:ColorSpace", "srgb_rec709_scene")
    else:
        spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
        if fmt in ("tiff", "jpeg"):
            spec.attribute("Exif:Gamma", 1.0)
            spec.attribute("Exif:ColorSpace", 0xFFFF)
    if ppi is not None:
        if not ppi > 0:
            raise ValueError(f"{path}: ppi must be positive, got {ppi}")
        spec.attribute("XResolution", float(ppi))
        spec.attribute("YResolution", float(ppi))
        spec.attribute("ResolutionUnit", "in")
    if datetime is not None:
        spec.attribute("DateTime", datetime)
    if fmt == "jpeg":
        spec.attribute("Compression", "jpeg:95")
    return write_oiio(path, fmt, spec, quantise(linear_to_srgb(rgb) if srgb else rgb, bits, fmt))


def write_preview(path: str | os.PathLike, arr: np.ndarray, *, srgb: bool = True) -> Path:
    """An 8-bit PNG of a (3,H,W) or (1,H,W) array in [0,1] (clipped; NaN -> 0); sRGB-encoded and
    tagged so if srgb, else data (no colour chunk)."""
    path = Path(path)
    _format_for(path, (".png",))
    arr = np.asarray(arr, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[0] not in (1, 3):
        raise ValueError(f"preview array has shape {arr.shape}, expected (3, H, W) or (1, H, W)")
    arr = np.clip(np.nan_to_num(arr, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    spec = oiio_spec(arr, "png", 8, data=not srgb)
    if srgb:
        arr = linear_to_srgb(arr)
        spec.attribute("oiio:ColorSpace", "srgb_rec709_scene")
    return write_oiio(path, "png", spec, quantise(arr, 8, "png"))


# -- map stacks -----------------------------------------------------------------------------------
