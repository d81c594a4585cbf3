"""Exceptions a user can cause.  The CLI turns each into one line and `exit_code`."""


class UmatError(Exception):
    """Base for problems with the user's input or environment (not bugs)."""

    exit_code = 2


class UnreadableImage(UmatError):
    """An image file is missing, truncated, of an unknown format, or has the wrong channels."""


class ImageTooLarge(UnreadableImage):
    """An image has more pixels than the configured limit (decompression-bomb guard)."""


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
