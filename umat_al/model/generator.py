"""The generator G(X) -> M: one shared encoder, one decoder and one MLP head per map.

    scan X (B,3,H,W) ─ Encoder ─┬─ Decoder_normals   ─ Head ─ normalise ─┐
      (linear RGB, [0,1])       ├─ Decoder_roughness ─ Head ─ sigmoid   ─┼─ (B,5,H,W)
                                └─ Decoder_specular  ─ Head ─ sigmoid   ─┘   (n_x,n_y,n_z,rough,spec)

`trunk` runs the encoder and the three decoders (deterministic: no dropout anywhere in it);
`heads` applies the three pixel-wise MLPs, whose hidden layers have dropout p = `p_drop`,
active iff `sample=True`.  MC Dropout (umat_al.uncertainty) runs `trunk` once and `heads`
N times.  `forward(x) = heads(trunk(x), sample=self.training)`: in train mode it is ordinary
dropout training, in eval mode it is the deterministic prediction.  With `head_count` K > 1
each map has K independently initialised heads (`HeadEnsemble`): a sample is one of them, drawn
per batch element, the prediction their mean; K = 1 is the paper's.  With `shared_decoder` one
decoder feeds all three heads (a third of the decoders' cost; the paper has one per map).
With `decoder_drop` p > 0 the decoders' last (full-resolution) level has dropout p on its input
too: `trunk` stops before that level and `heads` runs it, so an MC sample also varies the
features the MLPs read (the issue's "dropout in the decoders' last blocks"; head-only, p = 0, is
the paper's and the default).

Normals leave as (x, y, softplus(z)) / |·|: unit length and z > 0 by construction, smooth
everywhere (an abs() would have a kink at z = 0, a clamp would have no gradient below it).
With `height_normals` the normals' head predicts a height field h (px) instead, and the normals
are its surface's, (-dh/dx, dh/drow, 1) / |·| (`normals_from_height`): a physical surface's
normals are the gradient of its height, so n_x and n_y are tied together through h.  That
matters under a flatbed's lamp, which lights along +Y: shading shows how a normal leans up or
down the image, and says almost nothing of its x-component, which the head must otherwise guess.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from umat_al.maps import MAPS
from umat_al.model.blocks import LinearAttention, MobileViTBlock, ResBlock, pad_to_multiple
from umat_al.uncertainty import gather_pixels


class Encoder(nn.Module):
    """(B,3,H,W) -> skips [(B,widths[i],H/2^i,W/2^i) for i < L] and bottleneck (B,widths[L],H/2^L,W/2^L).

    Each level: `blocks` ResBlocks, a LinearAttention (its output is the skip), a stride-2 conv.
    The bottleneck: ResBlock, MobileViTBlock, ResBlock.  L = len(widths) - 1.
    """

    def __init__(self, *, in_channels: int, widths: tuple[int, ...], blocks: int, groups: int,
                 attn_heads: int, attn_dim_head: int, attn_tokens: int, vit: dict[str, int], attention: bool = True):
        super().__init__()
        self.stem = nn.Conv2d(in_channels, widths[0], 3, padding=1)
        self.levels = nn.ModuleList(
            nn.Sequential(*[ResBlock(w, groups=groups) for _ in range(blocks)],
                          *[LinearAttention(w, heads=attn_heads, dim_head=attn_dim_head, tokens=attn_tokens,
                                            groups=groups)] * attention)
            for w in widths[:-1]
        )
        self.downs = nn.ModuleList(nn.Conv2d(a, b, 3, stride=2, padding=1) for a, b in zip(widths, widths[1:]))
        w = widths[-1]
        self.bottleneck = nn.Sequential(ResBlock(w, groups=groups),
                                        MobileViTBlock(w, groups=groups, **vit) if attention else nn.Identity(),
                                        ResBlock(w, groups=groups))

    def forward(self, x: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        h = self.stem(x)
        skips = []
        for level, down in zip(self.levels, self.downs):
            h = level(h)
            skips.append(h)
            h = down(h)
        return skips, self.bottleneck(h)


class Decoder(nn.Module):
    """Bottleneck + skips -> (B,widths[0],H,W): per level a transposed-conv ×2 upsampling, the skip
    concatenated, `blocks` ResBlocks."""

    def __init__(self, *, widths: tuple[int, ...], blocks: int, groups: int):
        super().__init__()
        pairs = list(zip(widths, widths[1:]))[::-1]  # (w_i, w_{i+1}), deepest first
        self.ups = nn.ModuleList(nn.ConvTranspose2d(b, a, 2, stride=2) for a, b in pairs)
        self.levels = nn.ModuleList(
            nn.Sequential(ResBlock(2 * a, a, groups=groups), *[ResBlock(a, groups=groups) for _ in range(blocks - 1)])
            for a, _ in pairs
        )

    def forward(self, skips: list[torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        return self.levels[-1](self.before_last(skips, h))

    def before_last(self, skips: list[torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        """The last (full-resolution) level's input: the upsampled features with the first skip."""
        for up, level, skip in zip(self.ups[:-1], self.levels[:-1], reversed(skips[1:])):
            h = level(torch.cat([up(h), skip], dim=1))
        return torch.cat([self.ups[-1](h), skips[0]], dim=1)


class Head(nn.Module):
    """Pixel-wise MLP (1×1 convs): (B,C,H,W) -> (B,out,H,W) raw values.

    Dropout with probability `p_drop` after every hidden layer, applied iff `sample` (through
    F.dropout, so module.train()/eval() does not change it).
    """

    def __init__(self, dim: int, out: int, *, hidden: int = 64, layers: int = 2, p_drop: float = 0.2):
        super().__init__()
        widths = [dim] + [hidden] * layers
        self.hidden = nn.ModuleList(nn.Conv2d(a, b, 1) for a, b in zip(widths, widths[1:]))
        self.to_out = nn.Conv2d(widths[-1], out, 1)
        self.p_drop = p_drop

    def forward(self, h: torch.Tensor, *, sample: bool = False) -> torch.Tensor:
        for layer in self.hidden:
            h = F.dropout(F.silu(layer(h)), self.p_drop, training=sample)
        return self.to_out(h)


class HeadEnsemble(nn.Module):
    """`count` independently initialised Heads of one map.  Sampling (`sample=True`) gives each
    batch element one head, drawn at random, with its dropout: in training every head learns from
    its own share of the batches; under MC Dropout the samples also spread over the heads, so σ
    holds where they disagree.  The deterministic prediction is the heads' mean."""

    def __init__(self, count: int, *args: Any, **kwargs: Any):
        super().__init__()
        self.members = nn.ModuleList(Head(*args, **kwargs) for _ in range(count))

    def forward(self, h: torch.Tensor, *, sample: bool = False) -> torch.Tensor:
        outs = torch.stack([head(h, sample=sample) for head in self.members])  # (K,B,out,H,W)
        if not sample:
            return outs.mean(0)
        pick = torch.randint(len(self.members), (h.shape[0],), device=h.device)
        return outs[pick, torch.arange(h.shape[0], device=h.device)]


def normals_from_height(height: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) height in px -> unit normals (B,3,H,W) of that surface, by central differences
    (one-sided at the border, as numpy.gradient): (-dh/dcol, dh/drow, 1) / |·|, +Y up the image."""
    d_row, d_col = torch.gradient(height[:, 0], dim=(-2, -1))
    n = torch.stack([-d_col, d_row, torch.ones_like(d_row)], dim=1)
    return n / n.norm(dim=1, keepdim=True)


def to_normals(raw: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) raw -> unit normals with z > 0: (x, y, softplus(z)) / |·|."""
    n = torch.cat([raw[:, :2], F.softplus(raw[:, 2:3])], dim=1)
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)


class Generator(nn.Module):
    """Residual U-Net with linear self-attention, a MobileViT bottleneck and one decoder + MLP per map.

    Input: linear RGB scans (B,3,H,W) in [0,1], any H, W (padded by reflection to a multiple of
    `multiple` and cropped back).  Output: (B,5,H,W) in umat_al.maps.CHANNELS order.
    `config` holds the keyword arguments that rebuild the same architecture: Generator(**g.config).
    """

    def __init__(self, *, in_channels: int = 3, widths: tuple[int, ...] = (16, 32, 64, 128), blocks: int = 1,
                 groups: int = 8, attn_heads: int = 2, attn_dim_head: int = 16, attn_tokens: int = 8,
                 vit_dim: int = 64, vit_depth: int = 2, vit_heads: int = 2, vit_dim_head: int = 32,
                 vit_patch: int = 2, head_hidden: int = 32, head_layers: int = 2, p_drop: float = 0.2,
                 head_count: int = 1, shared_decoder: bool = False, attention: bool = True,
                 height_normals: bool = False, decoder_drop: float = 0.0):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) < 2 or blocks < 1 or not 0.0 <= p_drop < 1.0 or head_count < 1 or not 0.0 <= decoder_drop < 1.0:
            raise ValueError(f"Generator: need >= 2 widths, blocks >= 1, 0 <= p_drop < 1, head_count >= 1, "
                             f"0 <= decoder_drop < 1; got widths={widths}, blocks={blocks}, p_drop={p_drop}, "
                             f"head_count={head_count}, decoder_drop={decoder_drop}")
        self.config: dict[str, Any] = dict(
            in_channels=in_channels, widths=list(widths), blocks=blocks, groups=groups, attn_heads=attn_heads,
            attn_dim_head=attn_dim_head, attn_tokens=attn_tokens, vit_dim=vit_dim, vit_depth=vit_depth,
            vit_heads=vit_heads, vit_dim_head=vit_dim_head, vit_patch=vit_patch, head_hidden=head_hidden,
            head_layers=head_layers, p_drop=p_drop, head_count=head_count, shared_decoder=shared_decoder,
            attention=attention, height_normals=bool(height_normals), decoder_drop=float(decoder_drop))
        self.height_normals = bool(height_normals)
        self.decoder_drop = float(decoder_drop)
        self.p_drop = p_drop
        self.in_channels = in_channels
        self.multiple = 2 ** (len(widths) - 1) * vit_patch
        vit = dict(inner_dim=vit_dim, depth=vit_depth, patch=vit_patch, heads=vit_heads, dim_head=vit_dim_head)
        self.encoder = Encoder(in_channels=in_channels, widths=widths, blocks=blocks, groups=groups,
                               attn_heads=attn_heads, attn_dim_head=attn_dim_head, attn_tokens=attn_tokens, vit=vit,
                               attention=attention)
        self.decoders = nn.ModuleList(Decoder(widths=widths, blocks=blocks, groups=groups)
                                      for _ in MAPS[:1 if shared_decoder else None])
        head = dict(hidden=head_hidden, layers=head_layers, p_drop=p_drop)
        outs = [1 if m.vector and self.height_normals else m.channels for m in MAPS]
        self.mlps = nn.ModuleList(Head(widths[0], out, **head) if head_count == 1 else
                                  HeadEnsemble(head_count, widths[0], out, **head) for out in outs)

    @property
    def embed_dim(self) -> int:
        return self.config["widths"][-1]

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"Generator expects scans of shape (B,{self.in_channels},H,W), got {tuple(x.shape)}")

    @property
    def heads_read_full_image(self) -> bool:
        """True iff `heads_at` runs convolutions over the whole image before it gathers its pixels
        (`decoder_drop`): MC Dropout sizes its chunks of samples by the full image then."""
        return self.decoder_drop > 0

    def trunk(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Scan (B,3,H,W) -> deterministic features [normals, roughness, specular], each (B,widths[0],H,W).
        With `decoder_drop` the features stop before the decoders' last level, one per decoder,
        each (B,2·widths[0],H,W), cropped to the scan: `heads` runs that level, with dropout on its
        input when sampling."""
        self._check(x)
        height, width = x.shape[-2:]
        skips, h = self.encoder(pad_to_multiple(x, self.multiple))
        if self.decoder_drop:
            return [decoder.before_last(skips, h)[..., :height, :width] for decoder in self.decoders]
        feats = [decoder(skips, h)[..., :height, :width] for decoder in self.decoders]
        return feats * len(MAPS) if len(feats) == 1 else feats

    def _features(self, feats: list[torch.Tensor], sample: bool) -> list[torch.Tensor]:
        """The MLPs' inputs, one per map: the trunk's features, or with `decoder_drop` the decoders'
        last levels run on them, dropout on their input iff `sample` (one mask per decoder)."""
        if not self.decoder_drop:
            return feats
        out = [decoder.levels[-1](F.dropout(f, self.decoder_drop, training=sample))
               for decoder, f in zip(self.decoders, feats)]
        return out * len(MAPS) if len(out) == 1 else out

    def _finish(self, vector: bool, raw: torch.Tensor) -> torch.Tensor:
        if not vector:
            return torch.sigmoid(raw)
        return normals_from_height(raw) if self.height_normals else to_normals(raw)

    def heads(self, feats: list[torch.Tensor], *, sample: bool = False) -> torch.Tensor:
        """Trunk features -> maps (B,5,H,W); dropout in the MLPs (and the decoders' last level, with
        `decoder_drop`) iff `sample`."""
        feats = self._features(feats, sample)
        return torch.cat([self._finish(m.vector, head(f, sample=sample))
                          for m, head, f in zip(MAPS, self.mlps, feats)], dim=1)

    def heads_at(self, feats: list[torch.Tensor], index: torch.Tensor, *, sample: bool = False) -> torch.Tensor:
        """The maps (B,5,gh,gw) at the flat pixel `index` (gh,gw) of full-size trunk features, as
        `heads(feats)` gives them there, the heads run on those pixels only (MC Dropout's grid).
        A height-field normal is its four neighbours' height differences: the normals' head runs
        on those neighbours, differenced as `normals_from_height` does (one-sided at the border).
        With `decoder_drop` the decoders' last level runs on the whole image first."""
        feats = self._features(feats, sample)
        height, width = feats[0].shape[-2:]
        outs = []
        for m, head, f in zip(MAPS, self.mlps, feats):
            if not (m.vector and self.height_normals):
                outs.append(self._finish(m.vector, head(gather_pixels(f, index), sample=sample)))
                continue
            rows, cols = index // width, index % width
            up, down = (rows + 1).clamp(max=height - 1), (rows - 1).clamp(min=0)
            right, left = (cols + 1).clamp(max=width - 1), (cols - 1).clamp(min=0)
            stencil = torch.cat([up * width + cols, down * width + cols, rows * width + right, rows * width + left])
            h = head(gather_pixels(f, stencil), sample=sample).unflatten(-2, (4, index.shape[0]))[:, 0]  # (B,4,gh,gw)
            d_row = (h[:, 0] - h[:, 1]) / (up - down).clamp_min(1)
            d_col = (h[:, 2] - h[:, 3]) / (right - left).clamp_min(1)
            n = torch.stack([-d_col, d_row, torch.ones_like(d_row)], dim=1)
            outs.append(n / n.norm(dim=1, keepdim=True))
        return torch.cat(outs, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Maps (B,5,H,W); dropout active in train mode (regular dropout training), off in eval mode."""
        return self.heads(self.trunk(x), sample=self.training)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Global-average-pooled bottleneck features (B, widths[-1]): the material's embedding."""
        self._check(x)
        _, h = self.encoder(pad_to_multiple(x, self.multiple))
        return h.mean(dim=(-2, -1))
