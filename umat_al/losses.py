"""The training losses of the paper's §3.2, each a small function, and the two totals.

Maps are (B,5,H,W) in umat_al.maps.CHANNELS order; scans (B,3,H,W).  The discriminator is
umat_al.model.UNetDiscriminator: (scan, maps) -> (encoder logits (B,), decoder logits (B,1,H,W)).

    L_G = Σ_i λ_i L1_i + λ_render L_render + λ_adv L_adv + λ_style L_style + λ_freq L_freq
    L_D = L_Denc + L_Ddec + λ_cons L_cons                      (Schönfeld et al. 2020)

Adversarial terms use the non-saturating logistic loss (softplus of logits).  Style: the paper
uses LPIPS on 3 of the 5 channels; LPIPS needs downloaded backbone weights, so here the offline
stand-in is a Gram-matrix (texture) loss on the features of a frozen random conv network built
from a fixed seed (random-filter texture statistics, Ustyuzhaninov et al. 2017) - never a
download.  L_render is the paper's rendered accuracy L_BRDF (Eq. 3, `umat_al.metrics.l_brdf`) as a
loss: what the maps are judged by, under the same light-view pairs (off in the paper's weights).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from umat_al.errors import UmatError
from umat_al.maps import MAPS, N_CHANNELS, SLICES
from umat_al.render import LIGHT_VIEW_PAIRS, brdf_grey, light_cosine



@dataclass(frozen=True)
class LossConfig:
    """Every weight of L_G and L_D; a weight of 0 switches its term off (and skips computing it).

    The paper's weights are in its supplementary material, which we do not have.  These defaults
    put each weighted auxiliary term within an order of magnitude of the pixel L1 terms at the
    start of training (measured with the tiny preset on synthetic maps).  Out-of-range
    settings raise UmatError (they come from the user's command line).
    `render_pairs` > 0 evaluates L_render on that many of the light-view pairs, drawn afresh each
    step (0: all 50): the term's cost is ~1× an L1 step with all of them.
    `d_batch` > 0 shows the discriminator only the first `d_batch` elements of a batch, in its
    own step and in L_adv (0: all): the D's cost shrinks with it, the other terms keep the batch.
    `cutmix_prob` is the chance that a discriminator step also trains on a CutMix of real and
    fake maps (Schönfeld et al. anneal it from 0 to 0.5; a trainer may pass its own).  The
    ablation's "U-Net D. without regularisation" is cons=0, cutmix_prob=0.
    """

    normals: float = 1.0
    roughness: float = 1.0
    specular: float = 1.0
    render: float = 0.0
    render_pairs: int = 0
    d_batch: int = 0
    adv: float = 0.05
    style: float = 1.0
    freq: float = 1.0
    cons: float = 1.0
    cutmix_prob: float = 0.5
    freq_alpha: float = 1.0
    style_seed: int = 0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name not in ("style_seed", "render_pairs", "d_batch") and not value >= 0:
                raise UmatError(f"LossConfig.{f.name} = {value}: weights must be >= 0")
        if not 0 <= self.render_pairs <= len(LIGHT_VIEW_PAIRS) or self.render_pairs != int(self.render_pairs):
            raise UmatError(f"LossConfig.render_pairs = {self.render_pairs}: expected a count from 0 (all) to "
                            f"{len(LIGHT_VIEW_PAIRS)}")
        if not (self.d_batch >= 0 and self.d_batch == int(self.d_batch)):
            raise UmatError(f"LossConfig.d_batch = {self.d_batch}: expected a count of batch elements (0: all)")
        if self.cutmix_prob > 1:
            raise UmatError(f"LossConfig.cutmix_prob = {self.cutmix_prob}: a probability, expected <= 1")


def _rng_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


def l1_per_map(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean absolute error of each map: {'normals', 'roughness', 'specular'} -> scalar."""
    return {name: (pred[:, sl] - target[:, sl]).abs().mean() for name, sl in SLICES.items()}


#: Inside L_render's cube root: |x|^(2/3) has an infinite slope at 0, (x² + ε)^(1/3) a bounded one
#: (ε^(-1/6) = 10).  The value measured in docs/learning.md.
RENDER_EPS = 1e-6


_NRM, _RGH, _SPC = SLICES["normals"], SLICES["roughness"], SLICES["specular"]
#: Each channel mapped to [-1, 1] for the style features: unit vectors are already, [0, 1] maps are 2x - 1.
_STYLE_SCALE = tuple(s for m in MAPS for s in [1.0 if m.vector else 2.0] * m.channels)
_STYLE_SHIFT = tuple(s for m in MAPS for s in [0.0 if m.vector else 1.0] * m.channels)


def render_loss(pred: torch.Tensor, target: torch.Tensor, *, pairs: torch.Tensor = LIGHT_VIEW_PAIRS) -> torch.Tensor:
    """Eq. (3) of the paper on (B,5,H,W) stacks, differentiable: the mean over pixels of
    sqrt(mean over the light-view pairs of cbrt(cos²θ_l (f(target) − f(pred))² + ε)), f the BRDF
    with the metrics' grey albedo: `umat_al.metrics.l_brdf` plus at most ε^(1/6) = 0.1 (what identical
    maps cost), with bounded gradients where the two agree."""
    light, view = pairs[:, 0].to(pred), pairs[:, 1].to(pred)
    fp, ft = (brdf_grey(m[:, _NRM], m[:, _RGH], m[:, _SPC], light, view) for m in (pred, target))
    cos2 = light_cosine(light).square()[None, :, None, None]
    per_pixel = (cos2 * (ft - fp).square() + RENDER_EPS).pow(1.0 / 3.0).mean(1).sqrt()
    return per_pixel.mean()


def focal_frequency_loss(pred: torch.Tensor, target: torch.Tensor, *, alpha: float = 1.0) -> torch.Tensor:
    """Focal frequency loss (Jiang et al. 2021) of (B,C,H,W) tensors, averaged over channels.

    Per channel: orthonormal 2-D FFT, squared spectral distance d = |F(pred) - F(target)|²,
    weighted by w = |ΔF|^alpha normalised to [0,1] by its maximum within each (sample, channel)
    and detached, so the loss focuses on the frequencies that are hardest right now.
    """
    diff = torch.fft.fft2(pred.float(), norm="ortho") - torch.fft.fft2(target.float(), norm="ortho")
    dist = diff.real**2 + diff.imag**2
    with torch.no_grad():
        weight = dist.sqrt() ** alpha
        weight = (weight / weight.amax(dim=(-2, -1), keepdim=True)).nan_to_num(0.0).clamp(0.0, 1.0)
    return (weight * dist).mean()


class RandomFeatures(nn.Module):
    """A fixed conv net with weights drawn from a seed: (B,3,H,W) -> features at 3 scales.

    He-normal 3×3 convs (reflect padding) with ReLU, halved by average pooling between stages.
    The weights are non-persistent buffers drawn from a private torch.Generator seeded with
    `seed`: two constructions are identical, nothing is trainable, checkpoints do not carry
    them, and the global RNG is untouched.
    """

    def __init__(self, *, seed: int = 0, widths: tuple[int, ...] = (32, 64, 128)):
        super().__init__()
        rng = torch.Generator().manual_seed(seed)
        c_in = 3
        for i, w in enumerate(widths):
            weight = torch.randn(w, c_in, 3, 3, generator=rng) * (2.0 / (9 * c_in)) ** 0.5
            self.register_buffer(f"weight{i}", weight, persistent=False)
            c_in = w
        self.depth = len(widths)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for i in range(self.depth):
            x = F.avg_pool2d(x, 2) if i else x
            x = F.relu(F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), getattr(self, f"weight{i}")))
            feats.append(x)
        return feats


def gram(feat: torch.Tensor) -> torch.Tensor:
    """(B,C,H,W) -> (B,C,C) Gram matrix averaged over pixels."""
    f = feat.flatten(2)
    return f @ f.transpose(1, 2) / f.shape[-1]


class StyleLoss(nn.Module):
    """Gram-matrix loss on random features of 3 channels sampled from the 5 (same for pred and target).

    Channels are first brought to a common range [-1, 1] (normals already are; roughness and
    specular as 2v - 1).  The loss is the mean absolute Gram difference, summed over the scales.
    """

    def __init__(self, *, seed: int = 0):
        super().__init__()
        self.features = RandomFeatures(seed=seed)

    def forward(self, pred: torch.Tensor, target: torch.Tensor, *,
                generator: torch.Generator | None = None) -> torch.Tensor:
        channels = torch.randperm(pred.shape[1], generator=generator, device=_rng_device(generator))[:3]
        channels = channels.to(pred.device)
        scale = torch.tensor(_STYLE_SCALE, device=pred.device).view(1, N_CHANNELS, 1, 1)
        shift = torch.tensor(_STYLE_SHIFT, device=pred.device).view(1, N_CHANNELS, 1, 1)
        p, t = ((m * scale - shift).index_select(1, channels) for m in (pred, target))
        return sum((gram(a) - gram(b)).abs().mean() for a, b in zip(self.features(p), self.features(t)))


@functools.lru_cache(maxsize=8)
def _style_loss(seed: int, device: str) -> StyleLoss:
    return StyleLoss(seed=seed).to(device)


def cutmix_mask(batch: int, height: int, width: int, *, generator: torch.Generator | None = None,
                device: torch.device | str = "cpu") -> torch.Tensor:
    """(B,1,H,W) binary masks, 1 where the mix takes the real maps: a box of area fraction ~ U(0,1)
    at a uniform centre (clipped to the image), inverted in half the samples."""
    draw = torch.rand(batch, 4, generator=generator, device=_rng_device(generator)).cpu()
    side = (1.0 - draw[:, 0]).sqrt()  # CutMix: box sides sqrt(1 - lam) of the image, lam ~ U(0,1)
    cy, cx = draw[:, 1] * height, draw[:, 2] * width
    rows, cols = torch.arange(height).view(1, -1, 1), torch.arange(width).view(1, 1, -1)
    inside = ((rows - cy.view(-1, 1, 1)).abs() < side.view(-1, 1, 1) * height / 2) \
        & ((cols - cx.view(-1, 1, 1)).abs() < side.view(-1, 1, 1) * width / 2)
    flip = (draw[:, 3] < 0.5).view(-1, 1, 1)
    return (inside ^ flip).float().unsqueeze(1).to(device)


def adversarial_loss(discriminator: nn.Module, scan: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """Non-saturating generator loss, encoder + decoder: -log D_enc(G(X)) - mean_xy log D_dec(G(X))."""
    enc, dec = discriminator(scan, fake)
    return F.softplus(-enc).mean() + F.softplus(-dec).mean()


def generator_loss(pred: torch.Tensor, target: torch.Tensor, *, scan: torch.Tensor | None = None,
                   discriminator: nn.Module | None = None, config: LossConfig = LossConfig(),
                   style: StyleLoss | None = None, generator: torch.Generator | None = None,
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_G of predicted maps against the measured ones -> (total, terms).

    `terms` holds each computed term unweighted (detached scalars, for logging) and 'total';
    terms with weight 0 are neither computed nor listed.  `scan` and `discriminator` are needed
    iff config.adv > 0; `style` defaults to a cached StyleLoss(seed=config.style_seed);
    `generator` draws the style loss's channels.
    """
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != 5:
        raise ValueError(f"generator_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} must both be "
                         f"(B,5,H,W)")
    raw: dict[str, torch.Tensor] = {}
    weights: dict[str, float] = {}
    for name, value in l1_per_map(pred, target).items():
        if getattr(config, name) > 0:
            raw[f"l1_{name}"], weights[f"l1_{name}"] = value, getattr(config, name)
    if config.render > 0:
        pairs = LIGHT_VIEW_PAIRS
        if config.render_pairs:
            pairs = pairs[torch.randperm(len(pairs), generator=generator, device=_rng_device(generator))[:config.render_pairs]
                          .to(pairs.device)]
        raw["render"], weights["render"] = render_loss(pred, target, pairs=pairs), config.render
    if config.adv > 0:
        if discriminator is None or scan is None:
            raise ValueError("generator_loss: config.adv > 0 needs `discriminator` and `scan` (or set adv=0)")
        n = config.d_batch or len(pred)
        raw["adv"], weights["adv"] = adversarial_loss(discriminator, scan[:n], pred[:n]), config.adv
    if config.style > 0:
        style = style if style is not None else _style_loss(config.style_seed, str(pred.device))
        raw["style"], weights["style"] = style(pred, target, generator=generator), config.style
    if config.freq > 0:
        raw["freq"], weights["freq"] = focal_frequency_loss(pred, target, alpha=config.freq_alpha), config.freq
    total = sum((weights[k] * v for k, v in raw.items()), pred.new_zeros(()))
    return total, {**{k: v.detach() for k, v in raw.items()}, "total": total.detach()}


def discriminator_loss(discriminator: nn.Module, scan: torch.Tensor, real: torch.Tensor, fake: torch.Tensor, *,
                       config: LossConfig = LossConfig(), generator: torch.Generator | None = None,
                       ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_D = L_Denc + L_Ddec (+ CutMix terms) + λ_cons L_cons -> (total, terms); `fake` is detached here.

    With probability config.cutmix_prob (drawn from `generator`) the batch also holds
    mix = M·real + (1-M)·fake (M from cutmix_mask; the scan is shared): the encoder must call
    it fake, the decoder must output M per pixel, and, if cons > 0, the decoder's logits on the
    mix must match the same mix of its logits on real and fake (mean squared difference).
    """
    fake = fake.detach()
    if not real.shape == fake.shape or scan.shape[0] != real.shape[0]:
        raise ValueError(f"discriminator_loss: real {tuple(real.shape)} and fake {tuple(fake.shape)} must match, "
                         f"with scan {tuple(scan.shape)} of the same batch")
    if config.d_batch:
        scan, real, fake = scan[:config.d_batch], real[:config.d_batch], fake[:config.d_batch]
    b, _, h, w = real.shape
    mix = None
    draw = float(torch.rand((), generator=generator, device=_rng_device(generator)))
    if config.cutmix_prob > 0 and draw < config.cutmix_prob:
        mask = cutmix_mask(b, h, w, generator=generator, device=real.device)
        mix = mask * real + (1 - mask) * fake
    batches = [real, fake] + ([mix] if mix is not None else [])
    enc, dec = discriminator(scan.repeat(len(batches), 1, 1, 1), torch.cat(batches))
    enc, dec = enc.split(b), dec.split(b)
    terms = {"enc": F.softplus(-enc[0]).mean() + F.softplus(enc[1]).mean(),
             "dec": F.softplus(-dec[0]).mean() + F.softplus(dec[1]).mean()}
    total = terms["enc"] + terms["dec"]
    if mix is not None:
        per_pixel = mask * F.softplus(-dec[2]) + (1 - mask) * F.softplus(dec[2])  # target M per pixel
        terms["cutmix"] = F.softplus(enc[2]).mean() + per_pixel.mean()
        total = total + terms["cutmix"]
        if config.cons > 0:
            terms["cons"] = (dec[2] - (mask * dec[0] + (1 - mask) * dec[1])).pow(2).mean()
            total = total + config.cons * terms["cons"]
    return total, {**{k: v.detach() for k, v in terms.items()}, "total": total.detach()}
