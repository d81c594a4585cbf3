"""The generator, the discriminator, their blocks and presets."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from umat_al.errors import UmatError, UnknownPreset
from umat_al.model import PRESETS, Generator, build_discriminator, build_generator, describe, parameter_count
from umat_al.model.blocks import CBAM, LinearAttention, MobileViTBlock, pad_to_multiple
from umat_al.model.generator import normals_from_height
from umat_al.synth.materials import normals_from_height as synth_normals


@pytest.fixture
def tiny() -> Generator:
    torch.manual_seed(0)
    return build_generator("tiny").eval()


def scans(b=2, h=70, w=90, seed=0):
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("size", [(70, 90), (64, 64), (33, 17), (3, 5)])
def test_generator_keeps_any_input_size(tiny, size):
    with torch.no_grad():
        out = tiny(scans(2, *size))
    assert out.shape == (2, 5, *size)


def test_generator_outputs_are_valid_maps(tiny):
    with torch.no_grad():
        out = tiny(scans() * 4 - 2)  # out-of-range input still gives valid maps
    normals, rest = out[:, :3], out[:, 3:]
    assert torch.allclose(normals.norm(dim=1), torch.ones(()), atol=1e-5)
    assert (normals[:, 2] >= 0).all()
    assert (rest > 0).all() and (rest < 1).all()


def test_trunk_then_heads_is_forward_in_eval(tiny):
    x = scans()
    with torch.no_grad():
        feats = tiny.trunk(x)
        assert len(feats) == 3 and all(f.shape[-2:] == x.shape[-2:] for f in feats)
        assert torch.equal(tiny.heads(feats), tiny(x))


def test_heads_sample_only_when_asked(tiny):
    with torch.no_grad():
        feats = tiny.trunk(scans())
        tiny.train()  # module mode must not matter for heads()
        assert torch.equal(tiny.heads(feats, sample=False), tiny.heads(feats, sample=False))
        a, b = tiny.heads(feats, sample=True), tiny.heads(feats, sample=True)
    assert not torch.equal(a, b)
    assert torch.allclose(a[:, :3].norm(dim=1), torch.ones(()), atol=1e-5)  # samples are valid maps too


def test_shared_decoder_feeds_every_head_from_one_decoder():
    torch.manual_seed(0)
    shared, separate = build_generator("tiny", shared_decoder=True), build_generator("tiny")
    assert len(shared.decoders) == 1 and len(separate.decoders) == 3
    assert parameter_count(separate) - parameter_count(shared) == 2 * parameter_count(separate.decoders[0])
    with torch.no_grad():
        feats = shared.eval().trunk(scans())
        assert len(feats) == 3 and feats[0] is feats[1] is feats[2]
        clone = Generator(**json.loads(json.dumps(shared.config)))
        clone.load_state_dict(shared.state_dict())
        assert torch.equal(clone.eval()(scans()), shared(scans()))


def test_without_attention_the_generator_is_a_plain_residual_u_net():
    from umat_al.model.blocks import LinearAttention, MobileViTBlock

    torch.manual_seed(0)
    plain, paper = build_generator("tiny", attention=False), build_generator("tiny")
    kinds = lambda g: {type(m) for m in g.modules()}  # noqa: E731
    assert not kinds(plain) & {LinearAttention, MobileViTBlock} and {LinearAttention, MobileViTBlock} <= kinds(paper)
    with torch.no_grad():
        out = plain.eval()(scans())
        assert out.shape == (2, 5, 70, 90) and torch.allclose(out[:, :3].norm(dim=1), torch.ones(()), atol=1e-5)
        clone = Generator(**json.loads(json.dumps(plain.config)))
        clone.load_state_dict(plain.state_dict())
        assert torch.equal(clone.eval()(scans()), out)


def test_head_ensemble_predicts_the_mean_and_samples_one_head_per_element():
    torch.manual_seed(0)
    g = build_generator("tiny", head_count=3, p_drop=0.0).eval()
    with torch.no_grad():
        feats = g.trunk(scans(4))
        ensemble = g.mlps[1]  # roughness
        members = torch.stack([head(feats[1]) for head in ensemble.members])
        assert not torch.allclose(members[0], members[1])  # initialised independently
        torch.testing.assert_close(ensemble(feats[1]), members.mean(0))
        draws = torch.stack([ensemble(feats[1], sample=True) for _ in range(20)])  # (20,B,1,H,W)
    # without dropout each drawn element is exactly one of the three heads' outputs
    hits = (draws[:, :, None] == members.transpose(0, 1)[None]).flatten(3).all(-1)  # (20,B,3)
    assert (hits.sum(-1) == 1).all() and hits.any(dim=(0, 1)).all()


def test_head_ensemble_spreads_mc_samples_without_dropout():
    from umat_al.uncertainty import EPS, mc_predict

    torch.manual_seed(0)
    single, many = (build_generator("tiny", head_count=k, p_drop=0.0).eval() for k in (1, 3))
    x = scans(1, 32, 32)[0]
    assert mc_predict(single, x, samples=6, seed=0).sigma_brdf == pytest.approx(torch.log(torch.tensor(EPS)).item())
    assert mc_predict(many, x, samples=6, seed=0).sigma_brdf > -10


def test_forward_uses_dropout_in_train_mode_only(tiny):
    x = scans()
    with torch.no_grad():
        assert torch.equal(tiny.eval()(x), tiny(x))
        assert not torch.equal(tiny.train()(x), tiny(x))


def test_dropout_lives_only_in_the_heads(tiny, monkeypatch):
    assert not [m for m in tiny.modules() if isinstance(m, nn.modules.dropout._DropoutNd)]
    calls = []
    real = F.dropout
    monkeypatch.setattr(F, "dropout", lambda *a, **k: calls.append(k.get("training")) or real(*a, **k))
    tiny.train()
    x = scans()
    with torch.no_grad():
        feats = tiny.trunk(x)
        assert calls == []
        assert all(torch.equal(a, b) for a, b in zip(feats, tiny.trunk(x)))  # deterministic in train mode
        tiny.heads(feats, sample=True)
    assert calls and all(calls)


def test_embed_is_a_pooled_bottleneck_vector(tiny):
    with torch.no_grad():
        e = tiny.embed(scans(3, 40, 48))
    assert e.shape == (3, tiny.embed_dim) and torch.isfinite(e).all()


def test_config_rebuilds_the_same_network(tiny):
    clone = Generator(**json.loads(json.dumps(tiny.config))).eval()
    clone.load_state_dict(tiny.state_dict())
    x = scans()
    with torch.no_grad():
        assert torch.equal(clone(x), tiny(x))
    assert clone.p_drop == tiny.p_drop == 0.2


def test_every_generator_weight_gets_a_gradient(tiny):
    tiny.train()
    tiny(scans(1, 32, 32)).square().mean().backward()
    missing = [n for n, p in tiny.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_normals_from_height_are_the_synthetic_surfaces_normals():
    rng = np.random.default_rng(0)
    height = (3 * rng.random((31, 40))).astype(np.float32)
    ours = normals_from_height(torch.from_numpy(height)[None, None])[0].numpy()
    np.testing.assert_allclose(ours, synth_normals(height), atol=1e-6)
    rows, cols = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    ramp = normals_from_height((0.5 * cols - 0.25 * rows)[None, None])[0]  # rises right, falls down
    expected = torch.tensor([-0.5, -0.25, 1.0]) / torch.tensor([-0.5, -0.25, 1.0]).norm()
    assert torch.allclose(ramp, expected[:, None, None].expand(3, 8, 8), atol=1e-6)


def test_height_normals_head_predicts_one_height_channel_and_valid_normals():
    torch.manual_seed(0)
    g = build_generator("tiny", height_normals=True).eval()
    first = g.mlps[0].to_out
    assert first.out_channels == 1 and g.mlps[1].to_out.out_channels == 1
    x = scans()
    with torch.no_grad():
        out = g(x)
        feats = g.trunk(x)
        raw = g.mlps[0](feats[0])
    assert out.shape == (2, 5, *x.shape[-2:])
    assert torch.allclose(out[:, :3].norm(dim=1), torch.ones(()), atol=1e-5) and (out[:, 2] > 0).all()
    assert torch.allclose(out[:, :3], normals_from_height(raw), atol=1e-6)
    clone = Generator(**json.loads(json.dumps(g.config))).eval()
    clone.load_state_dict(g.state_dict())
    with torch.no_grad():
        assert torch.equal(clone(x), out)


@pytest.mark.parametrize("shared_decoder", [False, True])
def test_decoder_drop_samples_the_decoders_last_level(shared_decoder):
    """With decoder_drop the heads run the decoders' last level: eval forward is trunk then heads,
    the trunk stays deterministic, and samples differ even with no dropout left in the MLPs."""
    torch.manual_seed(0)
    g = build_generator("tiny", decoder_drop=0.2, p_drop=0.0, shared_decoder=shared_decoder).eval()
    assert g.heads_read_full_image and not build_generator("tiny").heads_read_full_image
    x = scans()
    with torch.no_grad():
        feats = g.trunk(x)
        assert len(feats) == len(g.decoders)
        assert all(f.shape == (2, 2 * g.config["widths"][0], *x.shape[-2:]) for f in feats)
        out = g(x)
        assert torch.equal(g.heads(feats), out) and torch.equal(g.heads(feats), g.heads(feats))
        a, b = g.heads(feats, sample=True), g.heads(feats, sample=True)
        clone = Generator(**json.loads(json.dumps(g.config))).eval()
        clone.load_state_dict(g.state_dict())
        assert torch.equal(clone(x), out)
    assert not torch.equal(a, b)
    assert torch.allclose(a[:, :3].norm(dim=1), torch.ones(()), atol=1e-5)


def test_decoder_drop_out_of_range_is_refused():
    with pytest.raises(ValueError, match="decoder_drop=1.0"):
        build_generator("tiny", decoder_drop=1.0)


@pytest.mark.parametrize("options", [{}, {"height_normals": True}, {"decoder_drop": 0.2}])
def test_heads_at_gives_the_full_heads_at_those_pixels(options):
    torch.manual_seed(0)
    g = build_generator("tiny", **options).eval()
    x = scans(1, 37, 29)
    index = torch.tensor([[0, 28, 36 * 29], [37 * 29 - 1, 5 * 29 + 7, 20 * 29 + 28]])  # corners, edges, inside
    with torch.no_grad():
        feats = g.trunk(x)
        full = g.heads(feats).flatten(-2)[..., index.reshape(-1)].reshape(1, 5, *index.shape)
        assert torch.allclose(g.heads_at(feats, index), full, atol=1e-6)
        sampled = g.heads_at([f.expand(3, *f.shape[1:]) for f in feats], index, sample=True)
    assert sampled.shape == (3, 5, *index.shape) and not torch.equal(sampled[0], sampled[1])
    assert torch.allclose(sampled[:, :3].norm(dim=1), torch.ones(()), atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 1, 64, 64), (2, 3, 64), (3, 64, 64)])
def test_generator_rejects_bad_shapes(tiny, shape):
    with pytest.raises(ValueError, match="expects scans"):
        tiny(torch.rand(shape))


@pytest.mark.parametrize("size", [(70, 90), (64, 64)])
def test_discriminator_shapes(size):
    disc = build_discriminator("tiny")
    scan, maps = torch.rand(2, 3, *size), torch.rand(2, 5, *size, requires_grad=True)
    enc, dec = disc(scan, maps)
    assert enc.shape == (2,) and dec.shape == (2, 1, *size)
    (enc.sum() + dec.sum()).backward()
    assert maps.grad.abs().sum() > 0


def test_discriminator_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="UNetDiscriminator expects"):
        build_discriminator("tiny")(torch.rand(1, 3, 32, 32), torch.rand(1, 5, 32, 30))


def test_linear_attention_is_global_and_size_free():
    torch.manual_seed(0)
    attn = LinearAttention(8, heads=2, dim_head=4, tokens=4, groups=4)
    for size in [(1, 1), (13, 29), (64, 64)]:
        assert attn(torch.rand(1, 8, *size)).shape == (1, 8, *size)
    x = torch.rand(1, 8, 32, 32)
    y = x.clone()
    y[..., 0, 0] += 5.0
    assert not torch.allclose(attn(x)[..., -1, -1], attn(y)[..., -1, -1])  # a far pixel sees the change


def test_mobilevit_and_cbam_keep_shapes():
    torch.manual_seed(0)
    assert MobileViTBlock(16, inner_dim=24, depth=1, patch=2, heads=2, dim_head=8)(torch.rand(2, 16, 6, 10)).shape \
        == (2, 16, 6, 10)
    assert CBAM(16)(torch.rand(2, 16, 7, 9)).shape == (2, 16, 7, 9)


@pytest.mark.parametrize("size", [(70, 90), (2, 3)])
def test_pad_to_multiple_pads_and_crops_back(size):
    x = torch.rand(1, 2, *size)
    y = pad_to_multiple(x, 16)
    assert y.shape[-2] % 16 == 0 and y.shape[-1] % 16 == 0
    assert torch.equal(y[..., : size[0], : size[1]], x)


@pytest.mark.parametrize("preset, low, high", [("tiny", 10_000, 500_000), ("small", 4.5e6, 5.5e6),
                                               ("paper", 5.5e6, 5.8e6)])
def test_preset_sizes(preset, low, high):
    g = build_generator(preset)
    assert low <= parameter_count(g) <= high
    assert "MB" in describe(g) and f"{parameter_count(g):,}" in describe(g)
    assert parameter_count(build_discriminator(preset)) > 0


def test_paper_preset_matches_the_papers_22_6_mb():
    size_mb = parameter_count(build_generator("paper")) * 4 / 1e6
    assert abs(size_mb - 22.6) / 22.6 < 0.02


def test_preset_overrides_apply():
    g = build_generator("tiny", p_drop=0.1, head_hidden=8)
    assert g.p_drop == 0.1 and g.config["head_hidden"] == 8


@pytest.mark.parametrize("build", [build_generator, build_discriminator])
def test_unknown_preset_lists_the_known_ones(build):
    with pytest.raises(UnknownPreset) as info:
        build("huge")
    assert isinstance(info.value, UmatError)
    assert "huge" in str(info.value) and all(name in str(info.value) for name in PRESETS)


@pytest.mark.slow
def test_tiny_generator_overfits_one_material():
    torch.manual_seed(0)
    h, w = 64, 64
    rows, cols = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    height = 0.6 * torch.sin(cols * 0.5) * torch.cos(rows * 0.3)
    d_row, d_col = torch.gradient(height)
    n = torch.stack([-d_col, d_row, torch.ones_like(height)])
    target = torch.cat([n / n.norm(dim=0), (0.5 + 0.3 * torch.sin(cols * 0.5))[None],
                        (0.3 + 0.2 * (height > 0).float())[None]])[None]
    scan = (0.4 + 0.5 * height.sigmoid()).expand(1, 3, h, w).contiguous()
    model = build_generator("tiny")
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def l1() -> float:
        model.eval()
        with torch.no_grad():
            return float((model(scan) - target).abs().mean())

    start = l1()
    model.train()
    for _ in range(120):
        opt.zero_grad()
        (model(scan) - target).abs().mean().backward()
        opt.step()
    assert l1() < start / 10
