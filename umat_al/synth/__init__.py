"""Synthetic textiles: seeded procedural height fields for the 14 families, their SVBRDF maps,
albedo and simulated flatbed scans, and libraries of them on disk (DESIGN.md, "Synthetic textiles").

    from umat_al.synth import FAMILIES, generate_material, write_library
"""

from umat_al.synth.heightfields import FAMILIES
from umat_al.synth.library import write_library
from umat_al.synth.materials import SynthMaterial, generate_material

__all__ = ["FAMILIES", "SynthMaterial", "generate_material", "write_library"]
