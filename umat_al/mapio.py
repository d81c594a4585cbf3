"""Map stacks on disk: one EXR, or three per-map image files.

Map stacks (`read_maps`/`write_maps`): one EXR with channels normal.X/.Y/.Z, roughness.Y,
specular.Y; or three files STEM_normal, STEM_roughness, STEM_specular (.png/.tif/.tiff, 16-bit,
normals stored rgb = (n+1)/2, +Y up the image).  Colour tags of map files are ignored: they are data.
`read_maps` also reads 8-bit per-map files (8-bit exported textures); an import of measurements
refuses them (`check_sixteen_bit`), since the README promises 16 bits.

Reading validates and normalises the stack (`MapStack.validate`, `.normalised`) and names the
file in every error; writing is atomic, like every write of `umat_al.io`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR

from umat_al.errors import BadMaps, UnreadableImage, UnwritableImage
from umat_al.image_layout import sample_bits
from umat_al.io import FORMATS, Scan, atomic_image, oiio_spec, opened, pixel_limit, pixels, quantise, write_oiio
from umat_al.maps import CHANNELS, MAP_TAGS, MAPS, MapStack

_MAP_SUFFIXES = (".png", ".tif", ".tiff")
#: The fewest bits a sample of a measured per-map file keeps (`check_sixteen_bit`).
SIXTEEN = 16


def _stem_of(path: Path) -> str:
    stem = path.stem
    for tag in MAP_TAGS:
        if stem.endswith(f"_{tag}"):
            return stem[: -len(tag) - 1]
    return stem


def _map_paths(path: Path) -> list[Path]:
    """Where write_maps puts the per-map files for `path` (STEM.png or STEM_normal.png...)."""
    stem = _stem_of(path)
    return [path.with_name(f"{stem}_{tag}{path.suffix}") for tag in MAP_TAGS]


def map_files(path: str | os.PathLike, *, within: str | os.PathLike | None = None) -> list[Path]:
    """The file(s) holding the stack at `path`: the EXR itself, or the three per-map siblings.

    With `within` (a folder), each of them must lie inside it once links are followed, or BadMaps
    names the one that leads outside: a sibling's link is as much a way out as the named file's."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        found = [path]
    elif suffix not in _MAP_SUFFIXES:
        raise BadMaps(f"{path}: map stacks are .exr files or per-map .png/.tif/.tiff files, not {path.suffix!r}")
    else:
        found = []
        for want in _map_paths(path):
            tries = [want] + [want.with_suffix(s) for s in _MAP_SUFFIXES if s != want.suffix.lower()]
            hit = next((p for p in tries if p.is_file()), None)
            if hit is None:
                raise BadMaps(f"{path}: missing {want.name} beside it (looked for "
                              f"{', '.join(p.name for p in tries)} in {path.parent})")
            found.append(hit)
    if within is not None:
        root = Path(within).resolve()
        for f in found:
            if not f.resolve().is_relative_to(root):
                raise BadMaps(f"{f}: links outside the folder {within}, where its maps must stay")
    return found


def check_sixteen_bit(files: list[Path], *, max_pixels: int | None = None) -> None:
    """BadMaps naming the first per-map file that keeps fewer than 16 bits a sample (an 8-bit or
    palette PNG), with the precision it loses; an EXR (half or float) passes.  Reads headers only."""
    limit = pixel_limit(max_pixels)
    for path in files:
        if path.suffix.lower() == ".exr":
            continue
        with opened(path, limit) as inp:
            bits, kind = sample_bits(inp.spec(), inp.format_name(), path)
        if bits < SIXTEEN:
            raise BadMaps(f"{path}: {kind}, but per-map files are 16-bit: {bits} bits keep {1 << bits} levels "
                          f"(steps of {1 / ((1 << bits) - 1):.2g} in roughness and specular, against "
                          f"{1 / 65535:.1g} at 16 bits); save it as a 16-bit PNG or TIFF, or the stack as one EXR")


def _read_map_file(path: Path, channels: int, limit: int) -> np.ndarray:
    """One per-map file as (channels,H,W) float32 in [0,1], colour tags ignored."""
    with opened(path, limit) as inp:
        px = pixels(inp, path)
    n = px.shape[2]
    if channels == 3:
        if n not in (3, 4):
            raise BadMaps(f"{path}: {n} channel(s), expected RGB-encoded normals (3)")
        out = px[..., :3]
    else:
        gray = n == 1 or (n in (3, 4) and np.array_equal(px[..., 0], px[..., 1])
                          and np.array_equal(px[..., 0], px[..., 2]))
        if not gray:
            raise BadMaps(f"{path}: {n} channels that differ, expected one gray channel")
        out = px[..., :1]
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def _read_maps_exr(path: Path, limit: int) -> MapStack:
    with opened(path, limit) as inp:
        if inp.format_name() != "openexr":
            raise UnreadableImage(f"{path}: is a {inp.format_name()} file, not OpenEXR")
        names = list(inp.spec().channelnames)
        missing = [c for c in CHANNELS if c not in names]
        if missing:
            raise BadMaps(f"{path}: missing channel(s) {', '.join(missing)} (has {', '.join(names)}); "
                          f"a map EXR holds {', '.join(CHANNELS)}")
        px = pixels(inp, path)
    return MapStack.from_array(np.stack([px[..., names.index(c)] for c in CHANNELS]))


def read_maps(path: str | os.PathLike, *, max_pixels: int | None = None,
              within: str | os.PathLike | None = None) -> MapStack:
    """Read, validate and normalise a map stack (EXR, or any one of its per-map files); with
    `within`, none of its files is read unless all lie inside that folder (`map_files`)."""
    path = Path(path)
    limit = pixel_limit(max_pixels)
    files = map_files(path, within=within)
    if path.suffix.lower() == ".exr":
        return _read_maps_exr(path, limit).validate(str(path)).normalised()
    arrays = [_read_map_file(f, m.channels, limit) for f, m in zip(files, MAPS)]
    for f, arr in zip(files[1:], arrays[1:]):
        if arr.shape[1:] != arrays[0].shape[1:]:
            raise BadMaps(f"{f}: is {arr.shape[2]}x{arr.shape[1]} but {files[0].name} is "
                          f"{arrays[0].shape[2]}x{arrays[0].shape[1]}")
    source = ", ".join(str(f) for f in files)
    decoded = {m.name: m.decode(arr) for m, arr in zip(MAPS, arrays)}
    return MapStack(**decoded).validate(source).normalised()


def write_maps(path: str | os.PathLike, stack: MapStack, *, half: bool = False) -> list[Path]:
    """Write a stack as one EXR (float32, or half) or three 16-bit per-map files; return the paths."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix != ".exr" and suffix not in _MAP_SUFFIXES:
        raise ValueError(f"{path}: map stacks are written as .exr, .png, .tif or .tiff, not {path.suffix!r}")
    stack.validate(str(path))
    if suffix == ".exr":
        arr = stack.to_array().astype(np.float16 if half else np.float32)
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}

        def write(tmp: str) -> None:
            channels = {name: np.ascontiguousarray(arr[i]) for i, name in enumerate(CHANNELS)}
            try:
                OpenEXR.File(dict(header), channels).write(tmp)
            except (RuntimeError, ValueError, OSError) as e:
                raise UnwritableImage(f"{path}: could not write OpenEXR ({e})") from None

        return [atomic_image(path, write)]
    fmt = FORMATS[suffix]
    written = []
    for target, (m, arr) in zip(_map_paths(path), stack.arrays()):
        arr = m.encode(arr)
        written.append(write_oiio(target, fmt, oiio_spec(arr, fmt, 16, data=True), quantise(arr, 16, fmt)))
    return written


def check_same_size(scan: Scan, stack: MapStack, *, source: str) -> None:
    """Raise BadMaps naming `source` unless the scan and its maps have the same (H, W)."""
    if scan.size != stack.size:
        (sh, sw), (mh, mw) = scan.size, stack.size
        raise BadMaps(f"{source}: scan {scan.path.name} is {sw}x{sh} but its maps are {mw}x{mh}; "
                      f"maps must be aligned to the scan pixel for pixel")
