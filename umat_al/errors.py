"""Exceptions a user can cause.  The CLI turns each into one line and `exit_code`."""


class UmatError(Exception):
    """Base for problems with the user's input or environment (not bugs)."""

    exit_code = 2


class UnreadableImage(UmatError):
    """An image file is missing, truncated, of an unknown format, or has the wrong channels."""


class ImageTooLarge(UnreadableImage):
    """An image has more pixels, or would take more bytes decoded, than the configured limits (decompression bombs)."""


class BadMaps(UmatError):
    """A map stack is invalid: NaN/Inf, non-unit or inward normals, values outside [0,1], size mismatch."""


class BadManifest(UmatError):
    """A manifest CSV is malformed or one of its rows is invalid."""


class BadCheckpoint(UmatError):
    """A model checkpoint is missing, corrupt, or of an unknown configuration."""


class UnknownStrategy(UmatError):
    """An active-learning strategy name that is not registered."""


class ScannerError(UmatError):
    """USB scanner discovery failed in a way the user can fix (no backend, no permission)."""


class UnwritableImage(UmatError):
    """An image file could not be written (missing directory, no permission, disk full)."""


class UnknownPreset(UmatError):
    """A model preset name that is not defined in umat_al.model.presets.PRESETS."""


class UnknownFamily(UmatError):
    """A material family that is not one of the 14 (umat_al.synth.FAMILIES)."""


class OutputNotEmpty(UmatError):
    """An output folder already holds files this command did not write (nothing was overwritten)."""


class RunConflict(UmatError):
    """A training run directory holds a different run, or a run that needs --resume to continue."""
