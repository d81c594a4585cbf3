"""The SVBRDF map stack: normals, roughness, specular of one material.

Shapes (channel first, like torch): normals (3,H,W), unit, tangent space, OpenGL +Y (up the
image), z >= 0; roughness (1,H,W) and specular (1,H,W) in [0,1].  Arrays are float32 numpy.

The network, the renderer and the metrics use one 5-channel layout, in this order:
CHANNELS = (n_x, n_y, n_z, roughness, specular).  `MapStack.to_tensor` / `from_tensor`
convert between the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umat_al.errors import BadMaps

CHANNELS = ("normal.X", "normal.Y", "normal.Z", "roughness.Y", "specular.Y")
MAP_NAMES = ("normal", "roughness", "specular")

#: |n| may differ from 1 by this much before a stack is rejected (8-bit encoding loses ~0.7%).
UNIT_TOLERANCE = 0.02
#: n_z may dip this far below 0 (quantisation) before the normal counts as pointing inward.
INWARD_TOLERANCE = 0.02


@dataclass(frozen=True, eq=False)
class MapStack:
    normals: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return tuple(self.normals.shape[1:])

    def validate(self, source: str = "maps") -> "MapStack":
        """Raise BadMaps naming `source` if the stack breaks an invariant; return self."""
        for name, arr, ch in (("normals", self.normals, 3), ("roughness", self.roughness, 1),
                              ("specular", self.specular, 1)):
            if arr.ndim != 3 or arr.shape[0] != ch:
                raise BadMaps(f"{source}: {name} has shape {arr.shape}, expected ({ch}, H, W)")
            if arr.shape[1:] != self.normals.shape[1:]:
                raise BadMaps(f"{source}: {name} is {arr.shape[2]}x{arr.shape[1]}, normals are "
                              f"{self.normals.shape[2]}x{self.normals.shape[1]}")
            bad = ~np.isfinite(arr)
            if bad.any():
                raise BadMaps(f"{source}: {name} has {int(bad.sum())} NaN/Inf values")
        for name, arr in (("roughness", self.roughness), ("specular", self.specular)):
            lo, hi = float(arr.min()), float(arr.max())
            if lo < 0.0 or hi > 1.0:
                raise BadMaps(f"{source}: {name} spans [{lo:.4g}, {hi:.4g}], expected [0, 1]")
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
        """Normals rescaled to exactly unit length and z clamped to >= 0 (after validation)."""
        n = self.normals.astype(np.float32).copy()
        n[2] = np.maximum(n[2], 0.0)
        n /= np.maximum(np.sqrt((n**2).sum(axis=0, keepdims=True)), 1e-8)
        return MapStack(n, self.roughness.astype(np.float32), self.specular.astype(np.float32))

    def to_array(self) -> np.ndarray:
        """(5,H,W) float32 in CHANNELS order."""
        return np.concatenate([self.normals, self.roughness, self.specular], axis=0).astype(np.float32)

    @classmethod
    def from_array(cls, arr: np.ndarray) -> "MapStack":
        if arr.ndim != 3 or arr.shape[0] != 5:
            raise BadMaps(f"map array has shape {arr.shape}, expected (5, H, W)")
        arr = np.asarray(arr, dtype=np.float32)
        return cls(arr[0:3].copy(), arr[3:4].copy(), arr[4:5].copy())

    def to_tensor(self):
        """(5,H,W) torch.float32 in CHANNELS order."""
        import torch

        return torch.from_numpy(self.to_array())

    @classmethod
    def from_tensor(cls, t) -> "MapStack":
        return cls.from_array(t.detach().float().cpu().numpy())
