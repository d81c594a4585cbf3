"""The network's building blocks, each one idea.

Shape letters used throughout: B batch, C channels, H/W height/width, N tokens, D token width,
P pixels inside one MobileViT patch (patch²).  Every block maps (B,C,H,W) to (B,C',H,W) unless
its docstring says otherwise.  No block has dropout: only the generator's MLP heads do
(umat_al.model.generator.Head), so everything here is deterministic in train and eval mode.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm with the largest group count <= `groups` that divides `channels`."""
    g = max(d for d in range(1, min(groups, channels) + 1) if channels % d == 0)
    return nn.GroupNorm(g, channels)


class ResBlock(nn.Module):
    """Pre-activation residual block: (GroupNorm, SiLU, 3×3 conv) twice, plus a 1×1 skip when C changes."""

    def __init__(self, c_in: int, c_out: int | None = None, *, groups: int = 8):
        super().__init__()
        c_out = c_out or c_in
        self.body = nn.Sequential(
            group_norm(c_in, groups), nn.SiLU(), nn.Conv2d(c_in, c_out, 3, padding=1),
            group_norm(c_out, groups), nn.SiLU(), nn.Conv2d(c_out, c_out, 3, padding=1),
        )
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.body(x)


class LinearAttention(nn.Module):
    """Self-attention of linear cost in the number of pixels (Linformer-style, Wang et al. 2020).

    Every pixel is a query; keys and values are the feature map average-pooled to a fixed
    `tokens`×`tokens` grid, so the cost is O(H·W·tokens²) and any H, W works (Linformer's learned
    length projection needs a fixed length; adaptive pooling is its size-free form).  Residual.
    """

    def __init__(self, dim: int, *, heads: int = 4, dim_head: int = 32, tokens: int = 8, groups: int = 8):
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.norm = group_norm(dim, groups)
        self.pool = nn.AdaptiveAvgPool2d(tokens)
        self.to_q = nn.Conv2d(dim, inner, 1, bias=False)
        self.to_kv = nn.Conv2d(dim, 2 * inner, 1, bias=False)  # 1×1 and bias-free: commutes with pooling
        self.to_out = nn.Conv2d(inner, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        q = rearrange(self.to_q(h), "b (n d) y x -> b n (y x) d", n=self.heads)
        k, v = rearrange(self.to_kv(self.pool(h)), "b (two n d) y x -> two b n (y x) d", two=2, n=self.heads)
        out = F.scaled_dot_product_attention(q, k, v)
        return x + self.to_out(rearrange(out, "b n (y x) d -> b (n d) y x", y=x.shape[-2]))


class Attention(nn.Module):
    """Multi-head softmax attention over tokens: (B,N,D) -> (B,N,D)."""

    def __init__(self, dim: int, *, heads: int = 4, dim_head: int = 32):
        super().__init__()
        self.heads = heads
        self.to_qkv = nn.Linear(dim, 3 * heads * dim_head, bias=False)
        self.to_out = nn.Linear(heads * dim_head, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = rearrange(self.to_qkv(x), "b t (three n d) -> three b n t d", three=3, n=self.heads)
        out = F.scaled_dot_product_attention(q, k, v)  # flash/memory-efficient kernels: O(N) memory
        return self.to_out(rearrange(out, "b n t d -> b t (n d)"))


class Transformer(nn.Module):
    """Pre-norm transformer encoder (attention + SiLU MLP, residual), no dropout: (B,N,D) -> (B,N,D)."""

    def __init__(self, dim: int, *, depth: int = 2, heads: int = 4, dim_head: int = 32, mlp_mult: int = 2):
        super().__init__()
        self.layers = nn.ModuleList(
            nn.ModuleList([
                nn.Sequential(nn.LayerNorm(dim), Attention(dim, heads=heads, dim_head=dim_head)),
                nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, mlp_mult * dim), nn.SiLU(),
                              nn.Linear(mlp_mult * dim, dim)),
            ])
            for _ in range(depth)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for attend, feed_forward in self.layers:
            x = x + attend(x)
            x = x + feed_forward(x)
        return x


class MobileViTBlock(nn.Module):
    """MobileViT block (Mehta & Rastegari 2022) for the bottleneck: global context at low cost.

    Local 3×3 conv and 1×1 projection to `inner_dim`, unfold into `patch`×`patch` patches, a
    transformer across the patches for each of the P = patch² positions, fold back, project to
    C, fuse with the input by a 3×3 conv over the concatenation; residual.  H, W must be
    multiples of `patch` (the generator pads its input so they are).
    """

    def __init__(self, dim: int, *, inner_dim: int = 96, depth: int = 2, patch: int = 2, heads: int = 4,
                 dim_head: int = 32, mlp_mult: int = 2, groups: int = 8):
        super().__init__()
        self.patch = patch
        self.local = nn.Sequential(group_norm(dim, groups), nn.SiLU(), nn.Conv2d(dim, dim, 3, padding=1),
                                   nn.Conv2d(dim, inner_dim, 1))
        self.transformer = Transformer(inner_dim, depth=depth, heads=heads, dim_head=dim_head, mlp_mult=mlp_mult)
        self.to_dim = nn.Conv2d(inner_dim, dim, 1)
        self.fuse = nn.Sequential(group_norm(2 * dim, groups), nn.SiLU(), nn.Conv2d(2 * dim, dim, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        y = rearrange(self.local(x), "b d (h ph) (w pw) -> (b ph pw) (h w) d", ph=self.patch, pw=self.patch)
        y = self.transformer(y)
        y = rearrange(y, "(b ph pw) (h w) d -> b d (h ph) (w pw)", ph=self.patch, pw=self.patch, h=h, w=w)
        return x + self.fuse(torch.cat([x, self.to_dim(y)], dim=1))


class CBAM(nn.Module):
    """Convolutional Block Attention Module (Woo et al. 2018): channel gate, then spatial gate."""

    def __init__(self, dim: int, *, reduction: int = 8, kernel: int = 7):
        super().__init__()
        hidden = max(dim // reduction, 4)
        self.channel_mlp = nn.Sequential(nn.Conv2d(dim, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, dim, 1))
        self.spatial = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = self.channel_mlp(x.mean((-2, -1), keepdim=True)) + self.channel_mlp(x.amax((-2, -1), keepdim=True))
        x = x * torch.sigmoid(gate)
        pooled = torch.cat([x.mean(1, keepdim=True), x.amax(1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.spatial(pooled))


def pad_to_multiple(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """Pad (B,C,H,W) at the bottom/right up to multiples of `multiple`.

    Reflect padding where the image is large enough for it (pad < size), replicate otherwise.
    Crop back with `y[..., :H, :W]`.
    """
    height, width = x.shape[-2:]
    ph, pw = -height % multiple, -width % multiple
    if ph == 0 and pw == 0:
        return x
    mode = "reflect" if ph < height and pw < width else "replicate"
    return F.pad(x, (0, pw, 0, ph), mode=mode)
