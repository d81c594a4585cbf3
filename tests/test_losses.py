"""The generator and discriminator losses."""

import math

import pytest
import torch
from torch import nn

from umat_al.errors import UmatError
from umat_al.losses import (LossConfig, StyleLoss, adversarial_loss, cutmix_mask, discriminator_loss,
                            focal_frequency_loss, generator_loss, l1_per_map, render_loss)
from umat_al.metrics import l_brdf
from umat_al.model import build_discriminator


def maps(b=2, h=32, w=32, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(b, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    return torch.cat([n / n.norm(dim=1, keepdim=True), torch.rand(b, 2, h, w, generator=g)], dim=1)


def scan(b=2, h=32, w=32) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(9))


class Constant(nn.Module):
    """A 'discriminator' answering the same logit everywhere."""

    def __init__(self, logit: float):
        super().__init__()
        self.logit = logit

    def forward(self, scan, maps):
        return maps.new_full((maps.shape[0],), self.logit), maps.new_full((maps.shape[0], 1, *maps.shape[-2:]),
                                                                          self.logit)


class PixelLinear(nn.Module):
    """A discriminator whose decoder is linear per pixel: CutMix-consistent by construction."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(8, 1, 1)

    def forward(self, scan, maps):
        dec = self.conv(torch.cat([scan, maps], dim=1))
        return dec.mean(dim=(1, 2, 3)), dec


def test_identical_maps_cost_nothing():
    m = maps()
    total, terms = generator_loss(m, m.clone(), config=LossConfig(adv=0))
    assert float(total) == pytest.approx(0.0, abs=1e-6)
    assert set(terms) == {"l1_normals", "l1_roughness", "l1_specular", "style", "freq", "total"}
    assert all(float(v) == pytest.approx(0.0, abs=1e-6) for v in terms.values())


def test_l1_per_map_reads_the_right_channels():
    a, b = maps(), maps()
    b[:, 3] = a[:, 3] + 0.25
    b[:, :3], b[:, 4] = a[:, :3], a[:, 4]
    assert {k: round(float(v), 6) for k, v in l1_per_map(b, a).items()} == \
        {"normals": 0.0, "roughness": 0.25, "specular": 0.0}


def test_total_is_the_weighted_sum_of_the_terms():
    config = LossConfig(normals=2.0, roughness=0.5, specular=3.0, adv=0.1, style=0.7, freq=4.0)
    total, terms = generator_loss(maps(seed=1), maps(seed=2), scan=scan(), discriminator=build_discriminator("tiny"),
                                  config=config, generator=torch.Generator().manual_seed(0))
    weights = {"l1_normals": 2.0, "l1_roughness": 0.5, "l1_specular": 3.0, "adv": 0.1, "style": 0.7, "freq": 4.0}
    assert float(total.detach()) == pytest.approx(sum(w * float(terms[k]) for k, w in weights.items()), rel=1e-5)
    assert all(float(terms[k]) > 0 for k in weights)


@pytest.mark.parametrize("weight, term", [("normals", "l1_normals"), ("roughness", "l1_roughness"),
                                          ("specular", "l1_specular"), ("adv", "adv"), ("style", "style"),
                                          ("freq", "freq")])
def test_a_zero_weight_removes_its_term(weight, term):
    pred, target, disc = maps(seed=1), maps(seed=2), build_discriminator("tiny")
    full_total, full = generator_loss(pred, target, scan=scan(), discriminator=disc,
                                      generator=torch.Generator().manual_seed(0))
    total, terms = generator_loss(pred, target, scan=scan(), discriminator=disc,
                                  config=LossConfig(**{weight: 0.0}), generator=torch.Generator().manual_seed(0))
    assert term in full and term not in terms
    removed = float((full_total - total).detach())
    assert removed == pytest.approx(getattr(LossConfig(), weight) * float(full[term]), rel=1e-4)


def test_adversarial_term_needs_a_discriminator():
    with pytest.raises(ValueError, match="adv"):
        generator_loss(maps(), maps(seed=1))


def test_generator_loss_gradients_reach_the_prediction():
    pred = maps(seed=1).requires_grad_(True)
    total, _ = generator_loss(pred, maps(seed=2), scan=scan(), discriminator=build_discriminator("tiny"))
    total.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


@pytest.mark.parametrize("only", ["style", "freq", "adv"])
def test_each_auxiliary_term_alone_has_gradients(only):
    config = LossConfig(normals=0, roughness=0, specular=0, adv=0, style=0, freq=0)
    config = LossConfig(**{**config.__dict__, only: 1.0})
    pred = maps(seed=1).requires_grad_(True)
    total, terms = generator_loss(pred, maps(seed=2), scan=scan(), discriminator=build_discriminator("tiny"),
                                  config=config)
    total.backward()
    assert set(terms) == {only, "total"} and pred.grad.abs().sum() > 0


def test_render_loss_is_the_l_brdf_metric():
    pred, target = maps(b=2, seed=1), maps(b=2, seed=2)
    metric = sum(l_brdf(target[i], pred[i]) for i in range(2)) / 2
    assert metric < float(render_loss(pred, target)) < metric + 0.1
    rougher = target.clone()
    rougher[:, 3] = (rougher[:, 3] + 0.3).clamp(max=1.0)
    assert float(render_loss(rougher, target)) > float(render_loss(target, target)) + 0.02


def test_render_loss_has_finite_gradients_where_prediction_and_target_agree():
    target = maps(seed=2)
    pred = target.clone().requires_grad_(True)
    assert float(render_loss(pred, target).detach()) == pytest.approx(0.1, abs=1e-4)
    render_loss(pred, target).backward()
    assert torch.isfinite(pred.grad).all()


def test_render_term_is_off_in_the_papers_weights_and_added_when_weighted():
    pred, target = maps(seed=1), maps(seed=2)
    assert "render" not in generator_loss(pred, target, config=LossConfig(adv=0))[1]
    total, terms = generator_loss(pred, target, config=LossConfig(adv=0, style=0, freq=0, render=2.0))
    assert float(total) == pytest.approx(sum(float(terms[f"l1_{m}"]) for m in ("normals", "roughness", "specular"))
                                         + 2.0 * float(render_loss(pred, target)), rel=1e-5)


def test_render_term_on_a_drawn_subset_of_pairs():
    from umat_al.render import LIGHT_VIEW_PAIRS

    pred, target = maps(seed=1), maps(seed=2)
    config = LossConfig(normals=0, roughness=0, specular=0, adv=0, style=0, freq=0, render=1.0, render_pairs=5)
    draws = [float(generator_loss(pred, target, config=config, generator=torch.Generator().manual_seed(s))[0])
             for s in (0, 0, 1)]
    assert draws[0] == draws[1] != draws[2]  # the loss generator draws the pairs
    g = torch.Generator().manual_seed(0)
    pairs = LIGHT_VIEW_PAIRS[torch.randperm(len(LIGHT_VIEW_PAIRS), generator=g)[:5]]
    assert draws[0] == pytest.approx(float(render_loss(pred, target, pairs=pairs)), rel=1e-6)
    with pytest.raises(UmatError, match="render_pairs"):
        LossConfig(render_pairs=51)


def test_adversarial_loss_is_non_saturating():
    fooled, caught = (float(adversarial_loss(Constant(v), scan(), maps())) for v in (5.0, -5.0))
    assert fooled < 0.02 and caught == pytest.approx(2 * math.log1p(math.exp(5.0)), rel=1e-5)


def test_discriminator_loss_without_cutmix_has_encoder_and_decoder_terms():
    fake = maps(seed=1).requires_grad_(True)
    disc = build_discriminator("tiny")
    total, terms = discriminator_loss(disc, scan(), maps(), fake, config=LossConfig(cutmix_prob=0))
    assert set(terms) == {"enc", "dec", "total"}
    total.backward()
    assert fake.grad is None  # fake maps are detached: D's step never trains G
    assert all(p.grad is not None for p in disc.parameters())


def test_discriminator_loss_of_a_blind_discriminator_is_4_log_2():
    _, terms = discriminator_loss(Constant(0.0), scan(), maps(), maps(seed=1), config=LossConfig(cutmix_prob=0))
    assert float(terms["total"]) == pytest.approx(4 * math.log(2), rel=1e-6)


def test_cutmix_adds_its_terms_and_consistency():
    disc = build_discriminator("tiny")
    total, terms = discriminator_loss(disc, scan(), maps(), maps(seed=1), config=LossConfig(cutmix_prob=1.0),
                                      generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"enc", "dec", "cutmix", "cons", "total"} and float(terms["cons"]) > 0
    assert float(total.detach()) == pytest.approx(sum(float(terms[k]) for k in ("enc", "dec", "cutmix", "cons")),
                                                 rel=1e-5)
    _, no_cons = discriminator_loss(disc, scan(), maps(), maps(seed=1), config=LossConfig(cutmix_prob=1.0, cons=0),
                                    generator=torch.Generator().manual_seed(0))
    assert "cons" not in no_cons and "cutmix" in no_cons


class Recording(PixelLinear):
    """A PixelLinear discriminator that records the batch sizes it is shown."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, scan, maps):
        self.seen.append(maps.shape[0])
        return super().forward(scan, maps)


def test_d_batch_shows_the_discriminator_only_the_first_elements():
    disc = Recording()
    discriminator_loss(disc, scan(b=4), maps(b=4), maps(b=4, seed=1), config=LossConfig(cutmix_prob=0, d_batch=1))
    assert disc.seen == [2]  # one real and one fake, in one call
    pred = maps(b=4, seed=1).requires_grad_(True)
    only_adv = LossConfig(normals=0, roughness=0, specular=0, style=0, freq=0, d_batch=1)
    total, _ = generator_loss(pred, maps(b=4), scan=scan(b=4), discriminator=disc, config=only_adv)
    total.backward()
    assert disc.seen[-1] == 1
    assert pred.grad[0].abs().sum() > 0 and pred.grad[1:].abs().sum() == 0


def test_consistency_is_zero_for_a_pixelwise_linear_decoder():
    _, terms = discriminator_loss(PixelLinear(), scan(), maps(), maps(seed=1), config=LossConfig(cutmix_prob=1.0),
                                  generator=torch.Generator().manual_seed(3))
    assert float(terms["cons"]) == pytest.approx(0.0, abs=1e-10)


def test_cutmix_masks_are_seeded_binary_boxes_of_either_polarity():
    a = cutmix_mask(64, 32, 48, generator=torch.Generator().manual_seed(0))
    b = cutmix_mask(64, 32, 48, generator=torch.Generator().manual_seed(0))
    assert a.shape == (64, 1, 32, 48) and torch.equal(a, b)
    assert set(a.unique().tolist()) <= {0.0, 1.0}
    real_fraction = a.mean(dim=(1, 2, 3))
    assert 0.3 < float(real_fraction.mean()) < 0.7 and real_fraction.std() > 0.1


def test_style_stand_in_is_deterministic_across_constructions():
    before = torch.random.get_rng_state()
    one, two, other = StyleLoss(seed=0), StyleLoss(seed=0), StyleLoss(seed=1)
    assert torch.equal(torch.random.get_rng_state(), before)  # no global RNG consumed
    assert list(one.parameters()) == []  # nothing an optimiser could move
    for p, q in zip(one.buffers(), two.buffers()):
        assert torch.equal(p, q)
    assert not all(torch.equal(p, q) for p, q in zip(one.buffers(), other.buffers()))
    a, b = maps(seed=1), maps(seed=2)
    values = [float(s(a, b, generator=torch.Generator().manual_seed(5))) for s in (one, two)]
    assert values[0] == values[1] > 0


def test_style_loss_prefers_the_same_texture_shifted_over_another_texture():
    h = torch.arange(64).float()
    stripes = torch.sin(h * 1.1).expand(64, 64)  # vertical stripes
    m = maps(1, 64, 64)
    m[:, 3] = 0.5 + 0.4 * stripes
    shifted, rotated = m.roll(7, dims=-1), m.transpose(-1, -2)
    m[:, :3] = shifted[:, :3] = rotated[:, :3] = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    style = StyleLoss(seed=0)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731 - same channels in both calls
    assert float(style(shifted, m, generator=g())) < float(style(rotated, m, generator=g()))


def test_focal_frequency_loss_focuses_on_the_hardest_frequencies():
    target = maps(1, 64, 64)
    rows = torch.arange(64).float().view(-1, 1).expand(64, 64)
    tone = 0.1 * torch.sin(rows * 2 * math.pi / 4)  # a fine weave period the prediction misses
    noise = torch.randn(64, 64, generator=torch.Generator().manual_seed(0))
    noise = noise * tone.pow(2).mean().sqrt() / noise.pow(2).mean().sqrt()  # same energy (same MSE)
    fine = focal_frequency_loss(target + tone, target)
    spread = focal_frequency_loss(target + noise, target)
    assert fine > 1.5 * spread > 0  # white noise: about half, since its weights average |ΔF| / max|ΔF| < 1


def test_focal_frequency_loss_of_a_single_frequency_is_its_mse():
    target = maps(1, 32, 32)
    for period in (32, 8, 2):  # a coarse, a medium and the finest pattern, same amplitude
        error = 0.2 * torch.cos(torch.arange(32).float() * 2 * math.pi / period).expand(32, 32)
        assert float(focal_frequency_loss(target + error, target)) == pytest.approx(float(error.pow(2).mean()),
                                                                                  rel=1e-4)


@pytest.mark.parametrize("bad", [dict(adv=-1.0), dict(freq=float("nan")), dict(cutmix_prob=1.5), dict(d_batch=-1),
                                 dict(d_batch=2.5)])
def test_loss_config_rejects_bad_weights(bad):
    with pytest.raises(UmatError):
        LossConfig(**bad)
