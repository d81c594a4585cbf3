"""Named sizes of the generator and discriminator.

- ``tiny``: for tests (~0.12 M generator parameters; a 64² step takes well under a second on a CPU).
- ``base``: the anchor plain U-Net's shape in the paper's architecture (five levels at 16-192
  channels, 3.9 M generator parameters, one decoder shared by the three MLP heads, so the
  full-resolution level stays cheap: ~1.5x a tiny step on one thread).  Measured against the
  plain U-Net anchor in docs/learning.md ("Matching the plain U-Net").
- ``small``: CPU experiments (~5.3 M generator parameters, five levels starting narrow at 16
  channels so the full-resolution decoders stay cheap).
- ``paper``: the paper's model size.  Table 5 of the paper gives UMat's "Model Size (MB)" as
  22.6, the weights needed at inference, i.e. the generator; at 4 bytes per float32 that is
  22.6e6 / 4 ≈ 5.65 M parameters, and this preset has 5.645 M (22.58 MB).  The paper's exact
  layer widths are in its supplementary material, which we do not have; these are ours.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from umat_al.errors import UnknownPreset
from umat_al.model.discriminator import UNetDiscriminator
from umat_al.model.generator import Generator
from umat_al.sizes import PRESETS

__all__ = ["PRESETS", "build_discriminator", "build_generator", "describe", "parameter_count"]


def _preset(name: str, part: str) -> dict[str, Any]:
    if name not in PRESETS:
        raise UnknownPreset(f"unknown model preset {name!r}; known presets: {', '.join(PRESETS)}")
    return dict(PRESETS[name][part])


def build_generator(preset: str = "small", **overrides: Any) -> Generator:
    """A freshly initialised generator of the named size; `overrides` replace single settings (p_drop=0.1)."""
    return Generator(**{**_preset(preset, "generator"), **overrides})


def build_discriminator(preset: str = "small", **overrides: Any) -> UNetDiscriminator:
    """A freshly initialised U-Net discriminator of the named size."""
    return UNetDiscriminator(**{**_preset(preset, "discriminator"), **overrides})


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def describe(model: nn.Module) -> str:
    """E.g. 'Generator: 5,645,317 parameters, 22.58 MB of float32 weights (1 MB = 10^6 bytes)'."""
    params = list(model.parameters())
    size = sum(p.numel() * p.element_size() for p in params) / 1e6
    dtypes = "/".join(sorted({str(p.dtype).removeprefix("torch.") for p in params})) or "no"
    return f"{type(model).__name__}: {parameter_count(model):,} parameters, {size:.2f} MB of {dtypes} weights " \
           f"(1 MB = 10^6 bytes)"
