"""What an image file holds besides its pixel values, checked before they are trusted.

- How many images: a TIFF may hold several pages and an OpenEXR several parts; OIIO opens the
  first and says nothing of the rest, so a file of more than one is refused, each image listed,
  rather than read from a page the user may not have meant.
- Where the pixels sit: an OpenEXR's data window may be offset from its display window (the
  frame the image is aligned in).  Pixels are read in display space: cropped to the display
  window where the data covers it, else the file is refused (the pixels would be misaligned).
- How many bits a sample keeps: the file's own depth (a palette PNG's samples are 8-bit
  palette entries, whatever the index depth), for the readers that require 16 bits.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from umat_al.errors import UnreadableImage

#: How many of a multi-image file's images a message lists.
LISTED = 4
#: The images of a multi-image file, by format.
_KIND = {"tiff": "TIFF pages", "openexr": "OpenEXR parts"}
_BITS_OF_TYPE = {"uint8": 8, "int8": 8, "uint16": 16, "int16": 16, "half": 16, "uint32": 32, "int32": 32,
                 "float": 32, "double": 64}
_PNG_PALETTE = 3


def _describe(spec: oiio.ImageSpec, number: int) -> str:
    name = spec.get_string_attribute("oiio:subimagename", "")
    chans = ", ".join(spec.channelnames)
    label = f"{number} {name!r}" if name else str(number)
    return f"{label}: {spec.width}x{spec.height}, {spec.nchannels} channel{'s' * (spec.nchannels != 1)} ({chans})"


def _seek(inp: oiio.ImageInput, subimage: int) -> bool:
    """Go to `subimage`; False where there is none (and the reader's error that leaves is cleared,
    or the pixel read after it would count as failed)."""
    if inp.seek_subimage(subimage, 0):
        return True
    inp.geterror()
    return False


def check_single_image(inp: oiio.ImageInput, path: Path) -> None:
    """UnreadableImage listing the images of a file that holds more than one (TIFF pages, EXR parts)."""
    if not _seek(inp, 1):
        _seek(inp, 0)
        return
    images, n = [], 0
    while _seek(inp, n):
        if n < LISTED:
            images.append(_describe(inp.spec(), n + 1))
        n += 1
    _seek(inp, 0)
    more = f"; and {n - LISTED} more" if n > LISTED else ""
    kind = _KIND.get(inp.format_name(), "images")
    raise UnreadableImage(f"{path}: holds {n} images ({kind}) — {'; '.join(images)}{more}; UMat-AL reads a file "
                          f"of one image: save the one you mean as a file of its own")


def _windows(spec: oiio.ImageSpec) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """(data window, display window) as (x, y, width, height); a format without a display window
    has it equal to the data window."""
    data = (spec.x, spec.y, spec.width, spec.height)
    if spec.full_width <= 0 or spec.full_height <= 0:
        return data, data
    return data, (spec.full_x, spec.full_y, spec.full_width, spec.full_height)


def _box(x: int, y: int, w: int, h: int) -> str:
    return f"({x},{y})-({x + w - 1},{y + h - 1})"


def in_display_window(px: np.ndarray, spec: oiio.ImageSpec, path: Path) -> np.ndarray:
    """(H,W,C) pixels of the data window → those of the display window: cropped where the data
    covers it; UnreadableImage where it does not (the image would be shifted against the scan)."""
    data, full = _windows(spec)
    if data == full:
        return px
    (x, y, w, h), (fx, fy, fw, fh) = data, full
    left, top = fx - x, fy - y
    if left < 0 or top < 0 or left + fw > w or top + fh > h:
        raise UnreadableImage(
            f"{path}: its data window {_box(*data)} does not cover its display window {_box(*full)}, so its "
            f"pixels would be misaligned by ({x - fx}, {y - fy}) pixels; crop or extend it to the display "
            f"window (oiiotool {path.name} --croptofull -o fixed{path.suffix})")
    return px[top:top + fh, left:left + fw]


def _png_ihdr(path: Path) -> tuple[int, int] | None:
    """(bit depth, colour type) from a PNG's IHDR chunk; None if it cannot be read."""
    try:
        with open(path, "rb") as f:
            head = f.read(29)
    except OSError:
        return None
    if len(head) < 29 or head[12:16] != b"IHDR":
        return None
    depth, colour = struct.unpack(">BB", head[24:26])
    return depth, colour


def sample_bits(spec: oiio.ImageSpec, fmt: str, path: Path) -> tuple[int, str]:
    """(bits a sample keeps, the file's kind in words: "8-bit palette PNG", "16-bit TIFF"…)."""
    native = str(spec.format)
    bits = _BITS_OF_TYPE.get(native, 32)
    stored = spec.get_int_attribute("oiio:BitsPerSample", 0)
    if 0 < stored < bits:
        bits = stored
    name = {"png": "PNG", "tiff": "TIFF", "openexr": "OpenEXR", "jpeg": "JPEG"}.get(fmt, fmt)
    if fmt == "png" and (_png_ihdr(path) or (0, 0))[1] == _PNG_PALETTE:
        return 8, "8-bit palette PNG"
    kind = {"half": "half-float", "float": "32-bit float", "double": "64-bit float"}.get(native, f"{bits}-bit")
    return bits, f"{kind} {name}"
