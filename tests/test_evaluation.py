"""One evaluation: `umat-al evaluate` and a round summarise the same rows into the same keys, and a
round's evaluation reads each scan once."""

import numpy as np
import pytest
import torch

from pipelines import evaluation
from umat_al import io
from umat_al.data import read_library
from umat_al.evaluation import embed_scan, evaluate_pairs, material_row, summarise
from umat_al.metric_names import SKILL_LABELS, TABLE2_KEYS, TRIVIAL_KEYS
from umat_al.model import build_generator

HOW = dict(samples=3, tile=64, overlap=16, seed=2)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_generator("tiny").eval()


@pytest.fixture(scope="module")
def pairs(library):
    return read_library(library)


def test_evaluate_and_a_round_give_the_same_summary(model, pairs):
    test, trivial = pairs[:4], (0.4, 0.3)
    cli = evaluate_pairs(model, test, trivial=trivial, **HOW)
    rnd = evaluation.test_metrics(model, [(p.code, p.family, p.scan, p.maps) for p in test], [], trivial=trivial, **HOW)
    assert cli["test"] == rnd["test"] and cli["sparsification"] == rnd["sparsification"]
    keys = set(cli["test"])
    assert set(TABLE2_KEYS) | {f"trivial_{k}" for k in TRIVIAL_KEYS} | {f"skill_{k}" for k in SKILL_LABELS} <= keys
    assert cli["test"]["l_brdf"] == pytest.approx(np.mean([r["l_brdf"] for r in cli["per_material"]]))
    assert cli["test"]["skill_l_brdf"] == pytest.approx(1 - cli["test"]["l_brdf"] / cli["test"]["trivial_l_brdf"])
    assert cli["trivial_levels"] == {"roughness": 0.4, "specular": 0.3}


def test_the_maps_can_be_measured_in_other_tiles_than_sigma(model, pairs):
    """A round measures σ in one tile and the maps in the training crop's (maps_tiles): the row's
    accuracy is the deterministic prediction's in those tiles, its σ_BRDF the σ tile's."""
    from umat_al.infer import predict_tiled
    from umat_al.mapio import read_maps
    from umat_al.metrics import table2

    p = pairs[0]
    plain = material_row(model, p.code, p.family, p.scan, p.maps, samples=3, tile=64, overlap=16, seed=2)
    split = material_row(model, p.code, p.family, p.scan, p.maps, samples=3, tile=64, overlap=16, seed=2,
                         maps_tiles=(32, 8))
    assert split["sigma_brdf"] == plain["sigma_brdf"]
    maps = predict_tiled(model, io.read_scan(p.scan).rgb, tile=32, overlap=8).maps
    gt = torch.from_numpy(np.ascontiguousarray(read_maps(p.maps).normalised().to_array()))
    expected = table2(gt, torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32)))
    assert split["angular_deg"] == pytest.approx(expected["angular_deg"]) != plain["angular_deg"]
    assert split["l_brdf"] == pytest.approx(expected["l_brdf"])


def test_without_a_trivial_predictor_its_keys_are_none():
    rows = [{"code": c, "family": "satin", **{k: float(i) for k in TABLE2_KEYS},
             **{f"trivial_{k}": None for k in TABLE2_KEYS}, "artifact": i == 0, "sigma_brdf": -float(i)}
            for i, c in enumerate("ABC")]
    summary, _ = summarise(rows)
    assert summary["l_brdf"] == 1.0 and summary["artifact_rate"] == pytest.approx(1 / 3)
    assert all(summary[f"trivial_{k}"] is None for k in TRIVIAL_KEYS)
    assert all(summary[f"skill_{k}"] is None for k in SKILL_LABELS)


def test_a_round_reads_each_scan_once_and_embeds_every_one(model, pairs, monkeypatch):
    test, pool = pairs[:3], pairs[3:7]
    everyone = [(p.code, p.family, "test", p.scan) for p in test] + [(p.code, p.family, "pool", p.scan) for p in pool]
    read, real = [], io.read_scan

    def counting(path, *a, **k):
        read.append(str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(io, "read_scan", counting)
    out = evaluation.test_metrics(model, [(p.code, p.family, p.scan, p.maps) for p in test], everyone, **HOW)
    assert sorted(read) == sorted(str(p.scan) for p in test + pool)
    # The same map as embedding every scan afresh.
    monkeypatch.setattr(io, "read_scan", real)
    vecs = {p.code: embed_scan(model, real(p.scan).rgb, side=HOW["tile"]) for p in test + pool}
    again = evaluation.embedding(model, everyone, side=HOW["tile"])
    assert out["embedding"] == again
    assert again == evaluation.embedding(model, everyone, side=HOW["tile"], known=vecs)
    assert [pt["code"] for pt in out["embedding"]["points"]] == [c for c, *_ in everyone]


def test_scoring_records_the_embedding_from_sigmas_own_encoder_pass(model, pairs):
    """A scan of one tile gets exactly its `embed_scan`; a tiled one the mean over its tiles; both
    without a second encoder pass."""
    from umat_al.evaluation import recorded_embeddings
    from umat_al.infer import predict_tiled

    rgb = io.read_scan(pairs[0].scan).rgb  # 64²
    u = evaluation.uncertainty(model, pairs[0].scan, samples=3, tile=64, overlap=16, seed=2, map_side=16, pixels=256)
    assert u.embedding == pytest.approx(embed_scan(model, rgb, side=64).tolist(), rel=1e-5, abs=1e-7)
    assert len(u.embedding) == model.embed_dim
    big = np.concatenate([rgb, rgb[:, :, ::-1]], axis=2)  # 64×128: two tiles of 64
    calls = []
    counting = model.encoder.register_forward_pre_hook(lambda m, i: calls.append(1))
    try:
        with recorded_embeddings(model) as seen:
            predict_tiled(model, big, tile=64, overlap=0, samples=3, seed=2, pixels=512)
        assert len(seen) == len(calls) == 2  # one encoder pass per tile, none added
        tiles = [embed_scan(model, np.ascontiguousarray(big[:, :, c:c + 64]), side=64) for c in (0, 64)]
        assert np.allclose(np.mean(seen, axis=0), np.mean(tiles, axis=0), rtol=1e-5, atol=1e-7)
    finally:
        counting.remove()
    embed_scan(model, rgb, side=64)
    assert len(seen) == 2  # closed, it records nothing more
    assert evaluation.stored_embedding(np.array([0.5, np.nan])) is None
    assert evaluation.stored_embedding(np.array([0.123456789])) == [0.1234568]


def test_round_zero_embeds_with_an_untrained_generator_of_the_campaign_seed(pairs):
    scans = [p.scan for p in pairs[:3]]
    state = torch.random.get_rng_state()
    a = evaluation.untrained_embeddings("tiny", {}, seed=1, scans=scans, side=64)
    assert torch.equal(state, torch.random.get_rng_state())  # the global RNG untouched
    b = evaluation.untrained_embeddings("tiny", {}, seed=1, scans=scans, side=64)
    c = evaluation.untrained_embeddings("tiny", {}, seed=2, scans=scans, side=64)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not np.allclose(a[0], c[0])
    torch.manual_seed(1)
    fresh = build_generator("tiny").eval()  # as umat_al.train builds round 1's, after manual_seed(seed)
    assert np.allclose(a[0], embed_scan(fresh, io.read_scan(scans[0]).rgb, side=64))
