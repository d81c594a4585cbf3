"""Synthetic textiles: seeded procedural height fields for the 14 families, their SVBRDF maps,
albedo and simulated flatbed scans, and libraries of them on disk, balanced or mixed like a lab's
archive (DESIGN.md, "Synthetic textiles").

    from umat_al.synth import FAMILIES, generate_material, write_library
"""

from umat_al.synth.heightfields import FAMILIES
from umat_al.synth.library import write_library
from umat_al.synth.materials import SynthMaterial, generate_material
from umat_al.synth.mix import MIXES, family_counts

__all__ = ["FAMILIES", "MIXES", "SynthMaterial", "family_counts", "generate_material", "write_library"]
