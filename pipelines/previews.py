"""Previews of a round's picks, rendered by Mitsuba 3 (umat_al.preview): what the round's model
predicts for each pick, beside its measurement where it has one, in the round report's picks
table.  Optional: without Mitsuba (`pip install -e '.[render]'`) nothing is rendered and the
report says so.  Called by pipelines.jobs when a round writes its picks' thumbnails."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from umat_al import io, mapio, preview
from umat_al.errors import BadCheckpoint
from umat_al.export import Swatch, write_textures
from umat_al.infer import predict_tiled
from umat_al.maps import MapStack

#: The picks' previews (umat_al.preview): panels this many px a side at this many samples per
#: pixel, of a centre crop of the scan one campaign tile across (one pass of the model).
PREVIEW_SIDE = 128
PREVIEW_SPP = 8


def render_previews(picks: list[tuple[str, Path, Path | None, Path]], *, load_model: Callable[[], Any], tile: int,
                    overlap: int, log: Callable[[str], None], who: str) -> None:
    """For each (code, scan, measured maps or None, preview path) without its preview file: the
    material as the round's model (`load_model()`) predicts it, rendered by Mitsuba, beside its
    measurement where it has one.  Nothing where Mitsuba is not installed (the report says how to
    install it); a preview that Mitsuba fails to render is a `warning:` line and no file, never a
    failed round."""
    todo = [(code, scan, maps, path) for code, scan, maps, path in picks if not path.is_file()]
    if not todo or preview.version() is None:
        return
    try:
        model = load_model()
    except BadCheckpoint as e:
        log(f"warning: {who}: no previews of the picks: {e}")
        return
    t0, made = time.perf_counter(), 0
    for code, scan, maps, path in todo:
        swatches = _preview_swatches(model, code, scan, maps, tile=tile, overlap=overlap)
        try:
            _render_preview(path, swatches)
            made += 1
        except Exception as e:  # Mitsuba's errors have no class of their own: the pick stands without it
            log(f"warning: {who}: no preview of {code}: Mitsuba failed "
                f"({type(e).__name__}: {' '.join(str(e).split())[:300]})")
    if made:
        took = time.perf_counter() - t0
        log(f"{who}: rendered {made} preview(s) of the picks with Mitsuba {preview.version()} "
            f"in {took:.1f} s ({took / made:.2f} s each)")


def _centre(height: int, width: int, side: int) -> tuple[slice, slice]:
    """The rows and columns of the centred crop at most `side` px on each side."""
    h, w = min(height, side), min(width, side)
    top, left = (height - h) // 2, (width - w) // 2
    return slice(top, top + h), slice(left, left + w)


def _preview_swatches(model, code: str, scan: Path, maps: Path | None, *, tile: int, overlap: int) -> list:
    """[("predicted", Swatch), ("measured", Swatch)?] of the centre crop of the scan, one tile across:
    the preview shows a patch of the texture at about a texel per pixel, and a 4096² scan must not
    cost a whole tiled prediction."""
    image = io.read_scan(scan)
    rows, cols = _centre(*image.rgb.shape[1:], tile)
    rgb = image.rgb[:, rows, cols]
    predicted = MapStack.from_array(predict_tiled(model, rgb, tile=tile, overlap=overlap, samples=0).maps)
    out = [("predicted", Swatch(code, rgb, predicted.normalised(), image.ppi, {"kind": "predicted"}))]
    if maps is not None:
        measured = MapStack.from_array(mapio.read_maps(maps).to_array()[:, rows, cols])
        out.append(("measured", Swatch(code, rgb, measured, image.ppi, {"kind": "measured"})))
    return out


def _render_preview(path: Path, swatches: list) -> Path:
    """`path`: each (label, swatch) rendered by Mitsuba from its textures (written to a temp folder),
    side by side, labelled (`umat_al.preview.write_preview`, atomic)."""
    with tempfile.TemporaryDirectory(prefix="umat-al-preview-") as tmp:
        panels = []
        for label, swatch in swatches:
            write_textures(Path(tmp) / label, swatch)
            panels.append(preview.render(Path(tmp) / label, swatch.code, size=PREVIEW_SIDE, spp=PREVIEW_SPP))
    path.parent.mkdir(parents=True, exist_ok=True)
    return preview.write_preview(path, panels, [label for label, _ in swatches])
