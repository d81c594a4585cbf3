"""The SVBRDF map stack: normals, roughness, specular of one material, and the map registry.

Shapes (channel first, like torch): normals (3,H,W), unit, tangent space, OpenGL +Y (up the
image), z >= 0; roughness (1,H,W) and specular (1,H,W) in [0,1].  Arrays are float32 numpy.

`MAPS` is the one registry of the maps: every module that needs a map's name, channel count,
channel slice, file tag or catalog column reads it here.  The network, the renderer and the
metrics use one stacked layout, the maps in registry order: CHANNELS = (n_x, n_y, n_z,
roughness, specular).  `MapStack.to_tensor` / `from_tensor` convert between the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umat_al.errors import BadMaps


@dataclass(frozen=True)
class MapKind:
    """One map of the stack.

    name:  the one spelling in code: the `MapStack` field, the key of per-map losses and σ.
    channels: 3 for a unit vector map (normals), 1 for a scalar map in [0, 1].
    tag:   files and EXR channels: STEM_{tag}.png, `{tag}.X` (vector) or `{tag}.Y` (scalar).
    score_column: the catalog's column (`scores` table) holding the map's mean σ, and the name
        of the strategy that ranks by it (the paper's σ_normals, σ_rough, σ_spec baselines).
    file_column: the catalog's column (`measurements` table) holding the map file's sha256.
    """

    name: str
    channels: int
    tag: str
    score_column: str
    file_column: str

    @property
    def vector(self) -> bool:
        return self.channels == 3

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(f"{self.tag}.{c}" for c in ("XYZ" if self.vector else "Y"))

    def encode(self, arr: np.ndarray) -> np.ndarray:
        """The map as an image in [0, 1] (8/16-bit files, textures, previews): a unit vector map
        as (n + 1) / 2, clipped; a scalar map as it is."""
        return np.clip((arr + 1.0) / 2.0, 0.0, 1.0) if self.vector else arr

    def decode(self, arr: np.ndarray) -> np.ndarray:
        """`encode` undone: a vector map's 2v − 1, a scalar map as it is."""
        return 2.0 * arr - 1.0 if self.vector else arr


MAPS = (
    MapKind("normals", 3, "normal", "sigma_normals", "normals_sha256"),
    MapKind("roughness", 1, "roughness", "sigma_rough", "roughness_sha256"),
    MapKind("specular", 1, "specular", "sigma_spec", "specular_sha256"),
)
MAP_BY_NAME = {m.name: m for m in MAPS}


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for m in MAPS:
        out[m.name] = slice(start, start + m.channels)
        start += m.channels
    return out


#: Where each map sits in the stacked layout: {"normals": slice(0, 3), "roughness": slice(3, 4), …}.
SLICES = _slices()
CHANNELS = tuple(c for m in MAPS for c in m.channel_names)
N_CHANNELS = len(CHANNELS)
#: The maps' file tags, in registry order (STEM_normal.png, STEM_roughness.png, …).
MAP_TAGS = tuple(m.tag for m in MAPS)

#: |n| may differ from 1 by this much before a stack is rejected (8-bit encoding loses ~0.7%).
UNIT_TOLERANCE = 0.02
#: n_z may dip this far below 0 (quantisation) before the normal counts as pointing inward.
INWARD_TOLERANCE = 0.02


def _unit(arr: np.ndarray) -> np.ndarray:
    n = arr.astype(np.float32).copy()
    n[2] = np.maximum(n[2], 0.0)
    return n / np.maximum(np.sqrt((n**2).sum(axis=0, keepdims=True)), 1e-8)


@dataclass(frozen=True, eq=False)
class MapStack:
    normals: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return tuple(self.normals.shape[1:])

    def arrays(self) -> tuple[tuple[MapKind, np.ndarray], ...]:
        """(map, array) per map, in registry order."""
        return tuple((m, getattr(self, m.name)) for m in MAPS)

    def validate(self, source: str = "maps") -> "MapStack":
        """Raise BadMaps naming `source` if the stack breaks an invariant; return self."""
        for m, arr in self.arrays():
            if arr.ndim != 3 or arr.shape[0] != m.channels:
                raise BadMaps(f"{source}: {m.name} has shape {arr.shape}, expected ({m.channels}, H, W)")
            if arr.shape[1:] != self.normals.shape[1:]:
                raise BadMaps(f"{source}: {m.name} is {arr.shape[2]}x{arr.shape[1]}, normals are "
                              f"{self.normals.shape[2]}x{self.normals.shape[1]}")
            bad = ~np.isfinite(arr)
            if bad.any():
                raise BadMaps(f"{source}: {m.name} has {int(bad.sum())} NaN/Inf values")
        for m, arr in self.arrays():
            if m.vector:
                continue
            lo, hi = float(arr.min()), float(arr.max())
            if lo < 0.0 or hi > 1.0:
                raise BadMaps(f"{source}: {m.name} spans [{lo:.4g}, {hi:.4g}], expected [0, 1]")
        norm = np.sqrt((self.normals.astype(np.float64) ** 2).sum(axis=0))
        worst = float(np.abs(norm - 1.0).max())
        if worst > UNIT_TOLERANCE:
            raise BadMaps(f"{source}: normals are not unit vectors (|n| off by up to {worst:.3g}, "
                          f"tolerance {UNIT_TOLERANCE}); is the file encoded (n+1)/2?")
        zmin = float(self.normals[2].min())
        if zmin < -INWARD_TOLERANCE:
            raise BadMaps(f"{source}: {int((self.normals[2] < -INWARD_TOLERANCE).sum())} normals "
                          f"point into the surface (min n_z = {zmin:.3g}); expected tangent-space +Z out")
        return self

    def normalised(self) -> "MapStack":
        """Vector maps rescaled to exactly unit length with z clamped to >= 0 (after validation)."""
        return MapStack(**{m.name: _unit(arr) if m.vector else arr.astype(np.float32) for m, arr in self.arrays()})

    def to_array(self) -> np.ndarray:
        """(5,H,W) float32 in CHANNELS order."""
        return np.concatenate([arr for _, arr in self.arrays()], axis=0).astype(np.float32)

    @classmethod
    def from_array(cls, arr: np.ndarray) -> "MapStack":
        if arr.ndim != 3 or arr.shape[0] != N_CHANNELS:
            raise BadMaps(f"map array has shape {arr.shape}, expected ({N_CHANNELS}, H, W)")
        arr = np.asarray(arr, dtype=np.float32)
        return cls(**{name: arr[sl].copy() for name, sl in SLICES.items()})

    def to_tensor(self):
        """(5,H,W) torch.float32 in CHANNELS order."""
        import torch

        return torch.from_numpy(self.to_array())

    @classmethod
    def from_tensor(cls, t) -> "MapStack":
        return cls.from_array(t.detach().float().cpu().numpy())
