"""The networks: the generator G(X) -> M and the U-Net discriminator, and their named sizes."""

from umat_al.model.discriminator import UNetDiscriminator
from umat_al.model.generator import Generator
from umat_al.model.presets import PRESETS, build_discriminator, build_generator, describe, parameter_count

__all__ = ["PRESETS", "Generator", "UNetDiscriminator", "build_discriminator", "build_generator",
           "describe", "parameter_count"]
