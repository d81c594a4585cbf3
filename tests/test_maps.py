"""The map registry (umat_al.maps.MAPS): the stacked layout, the files and the catalog's columns
all follow it, and no other module spells a map's catalog column."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from catalog.models import Measurement, Score
from pipelines.map_columns import measurement_columns, measurement_hashes, score_columns, score_sigmas
from umat_al import mapio
from umat_al.maps import CHANNELS, MAP_BY_NAME, MAP_TAGS, MAPS, N_CHANNELS, SLICES, MapStack
from umat_al.model import build_generator
from umat_al.strategies import STRATEGIES

ROOT = Path(__file__).resolve().parents[1]


def test_the_slices_tile_the_stacked_layout_in_registry_order():
    starts = [SLICES[m.name].start for m in MAPS]
    stops = [SLICES[m.name].stop for m in MAPS]
    assert starts[0] == 0 and stops[-1] == N_CHANNELS == len(CHANNELS) == sum(m.channels for m in MAPS)
    assert starts[1:] == stops[:-1]
    assert CHANNELS == ("normal.X", "normal.Y", "normal.Z", "roughness.Y", "specular.Y")


def test_a_stack_round_trips_through_the_layout(rng=np.random.default_rng(0)):
    arr = rng.random((N_CHANNELS, 4, 6)).astype(np.float32)
    stack = MapStack.from_array(arr)
    for m, part in stack.arrays():
        assert part.shape == (m.channels, 4, 6)
        np.testing.assert_array_equal(part, arr[SLICES[m.name]])
    np.testing.assert_array_equal(stack.to_array(), arr)


def test_the_generator_has_one_head_per_map_and_outputs_the_layout():
    g = build_generator("tiny")
    assert len(g.mlps) == len(MAPS)
    out = g.eval()(torch.rand(1, 3, 32, 32))
    assert out.shape == (1, N_CHANNELS, 32, 32)
    for m in MAPS:
        part = out[0, SLICES[m.name]]
        if m.vector:
            torch.testing.assert_close(part.norm(dim=0), torch.ones(32, 32))
        else:
            assert 0 <= float(part.min().detach()) and float(part.max().detach()) <= 1


def test_per_map_files_are_named_by_the_tags(tmp_path):
    stack = MapStack.from_array(np.concatenate([np.stack([np.zeros((8, 8)), np.zeros((8, 8)), np.ones((8, 8))]),
                                                np.full((2, 8, 8), 0.5)]).astype(np.float32))
    written = mapio.write_maps(tmp_path / "M1.png", stack)
    assert [p.name for p in written] == [f"M1_{t}.png" for t in MAP_TAGS]
    np.testing.assert_allclose(mapio.read_maps(written[1]).to_array(), stack.to_array(), atol=1e-4)


def test_the_catalog_has_every_maps_columns():
    for m in MAPS:
        assert m.score_column in Score.__table__.columns, m
        assert m.file_column in Measurement.__table__.columns, m
    score = Score(sigma_brdf=-3.0, **score_columns({"normals": 0.1, "roughness": 0.2, "specular": 0.3}))
    assert score.sigma_rough == 0.2 and score_sigmas(score) == {"normals": 0.1, "roughness": 0.2, "specular": 0.3}
    row = Measurement(**measurement_columns(["a" * 64, "b" * 64, "c" * 64]))
    assert row.roughness_sha256 == "b" * 64 and measurement_hashes(row) == ("a" * 64, "b" * 64, "c" * 64)
    with pytest.raises(ValueError):
        measurement_columns(["a" * 64, "b" * 64])


def test_every_per_map_strategy_ranks_by_its_maps_sigma():
    for m in MAPS:
        assert STRATEGIES[m.score_column].map == m.name


def test_only_the_registry_and_the_catalog_spell_the_maps_columns():
    """A new map is one registry entry (and the catalog's migration): the pipelines and the
    science read the column names from MAPS instead of spelling them."""
    columns = [c for m in MAPS for c in (m.score_column, m.file_column)]
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, columns)) + r")\b")
    allowed = {Path("umat_al/maps.py"), Path("catalog/models.py"), Path("catalog/fsck.py")}
    offenders = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] not in ("umat_al", "pipelines") or rel in allowed:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line) and not line.lstrip().startswith("#"):
                offenders.append(f"{rel}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_each_map_encodes_into_the_unit_range_and_back():
    rng = np.random.default_rng(0)
    for m in MAPS:
        arr = rng.uniform(-1.0 if m.vector else 0.0, 1.0, (m.channels, 4, 4))
        encoded = m.encode(arr)
        assert encoded.min() >= 0.0 and encoded.max() <= 1.0
        assert np.allclose(m.decode(encoded), arr)
    assert np.array_equal(MAP_BY_NAME["normals"].encode(np.array([-1.0, 0.0, 1.0])), [0.0, 0.5, 1.0])
