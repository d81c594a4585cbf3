"""The named model sizes, as data: what `umat_al.model.presets` builds, readable without torch
(the CLI lists the names in its help without paying for torch's import).  Their sizes and why:
`umat_al.model.presets`."""

from __future__ import annotations

from typing import Any

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "tiny": {
        "generator": dict(widths=(8, 16, 32), attn_heads=1, attn_dim_head=8, attn_tokens=4, vit_dim=32,
                          vit_depth=1, vit_heads=1, vit_dim_head=16, head_hidden=16),
        "discriminator": dict(widths=(8, 16, 32)),
    },
    "base": {
        "generator": dict(widths=(16, 32, 64, 128, 192), attn_heads=2, attn_dim_head=16, attn_tokens=8, vit_dim=64,
                          vit_depth=1, vit_heads=2, vit_dim_head=32, head_hidden=16, shared_decoder=True),
        "discriminator": dict(widths=(8, 16, 32, 64)),
    },
    "small": {
        "generator": dict(widths=(16, 32, 64, 128, 176), attn_heads=2, attn_dim_head=16, vit_dim=128,
                          vit_depth=2, vit_heads=4, vit_dim_head=32, head_hidden=32),
        "discriminator": dict(widths=(16, 32, 64, 128)),
    },
    "paper": {
        "generator": dict(widths=(32, 64, 128, 192), attn_heads=4, attn_dim_head=32, vit_dim=96, vit_depth=2,
                          vit_heads=4, vit_dim_head=24, head_hidden=64),
        "discriminator": dict(widths=(32, 64, 128, 256)),
    },
}
