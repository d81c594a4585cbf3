"""U-Net discriminator (Schönfeld et al. 2020) with CBAM attention, conditioned on the scan.

    cat(scan (B,3,H,W), maps (B,5,H,W)) ─ encoder ─┬─ mean-pool ─ linear ─> D_enc logits (B,)
                                                   └─ decoder (with skips) ─> D_dec logits (B,1,H,W)

Blocks are BigGAN-style residual blocks (LeakyReLU 0.2, no normalisation, spectral norm on
every weight when `spectral`), each followed by CBAM.  Having no batch statistics, a batch of
real, fake and CutMix samples may go through in one call.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from umat_al.model.blocks import CBAM, pad_to_multiple


class DBlock(nn.Module):
    """Residual block (LeakyReLU, 3×3 conv, twice; 1×1 skip), then CBAM; ×0.5 (avg pool) if `down`."""

    def __init__(self, c_in: int, c_out: int, *, down: bool, reduction: int = 8):
        super().__init__()
        self.body = nn.Sequential(nn.LeakyReLU(0.2), nn.Conv2d(c_in, c_out, 3, padding=1),
                                  nn.LeakyReLU(0.2), nn.Conv2d(c_out, c_out, 3, padding=1))
        self.skip = nn.Conv2d(c_in, c_out, 1)
        self.attend = CBAM(c_out, reduction=reduction)
        self.down = down

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.attend(self.skip(x) + self.body(x))
        return F.avg_pool2d(h, 2) if self.down else h


class UNetDiscriminator(nn.Module):
    """(scan (B,3,H,W), maps (B,5,H,W)) -> (encoder logits (B,), decoder logits (B,1,H,W)); any H, W.

    Encoder: `len(widths) - 1` downsampling DBlocks; decoder: as many ×2 nearest upsamplings,
    each concatenated with the encoder feature of that resolution and passed through a DBlock.
    `config` holds the keyword arguments that rebuild it.
    """

    def __init__(self, *, in_channels: int = 8, widths: tuple[int, ...] = (32, 64, 128, 256),
                 reduction: int = 8, spectral: bool = True):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) < 2:
            raise ValueError(f"UNetDiscriminator: need >= 2 widths, got {widths}")
        self.config: dict[str, Any] = dict(in_channels=in_channels, widths=list(widths), reduction=reduction,
                                           spectral=spectral)
        self.in_channels = in_channels
        self.multiple = 2 ** (len(widths) - 1)
        self.stem = DBlock(in_channels, widths[0], down=False, reduction=reduction)
        self.downs = nn.ModuleList(DBlock(a, b, down=True, reduction=reduction) for a, b in zip(widths, widths[1:]))
        self.to_enc = nn.Linear(widths[-1], 1)
        pairs = list(zip(widths, widths[1:]))[::-1]
        self.ups = nn.ModuleList(DBlock(b + a, a, down=False, reduction=reduction) for a, b in pairs)
        self.to_dec = nn.Conv2d(widths[0], 1, 1)
        if spectral:
            for module in list(self.modules()):
                if isinstance(module, (nn.Conv2d, nn.Linear)):
                    spectral_norm(module)

    def forward(self, scan: torch.Tensor, maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if scan.ndim != 4 or maps.ndim != 4 or scan.shape[0] != maps.shape[0] or scan.shape[-2:] != maps.shape[-2:] \
                or scan.shape[1] + maps.shape[1] != self.in_channels:
            raise ValueError(f"UNetDiscriminator expects scan (B,C,H,W) and maps (B,C',H,W) with C+C' = "
                             f"{self.in_channels}; got {tuple(scan.shape)} and {tuple(maps.shape)}")
        height, width = scan.shape[-2:]
        h = self.stem(pad_to_multiple(torch.cat([scan, maps], dim=1), self.multiple))
        skips = []
        for down in self.downs:
            skips.append(h)
            h = down(h)
        enc = self.to_enc(F.leaky_relu(h, 0.2).mean(dim=(-2, -1))).squeeze(1)
        for up, skip in zip(self.ups, reversed(skips)):
            h = up(torch.cat([F.interpolate(h, scale_factor=2.0, mode="nearest"), skip], dim=1))
        return enc, self.to_dec(F.leaky_relu(h, 0.2))[..., :height, :width]
