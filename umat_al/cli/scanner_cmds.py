"""scanner_cmds"""

from umat_al.cli import app  # noqa: F401
