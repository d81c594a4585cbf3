"""What every command shares: the --db/--store options, the consoles (umat_al.cli._console: every
string printed as text) and the error-to-exit-code mapping, a refused write included (its line
also copied into the --log-file: umat_al.cli._logging)."""

from __future__ import annotations

import errno
import functools
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Iterator, Optional

import typer

from catalog.errors import CatalogError
from umat_al.cli._console import console, err_console, labelled  # noqa: F401 (the commands print through them)
from umat_al.cli._logging import record_error
from umat_al.errors import UmatError
from umat_al.sizes import PRESETS

#: sysexits EX_IOERR: a file could not be written (README, "Exit codes").
EXIT_WRITE = 74


def listed(names) -> str:
    """'a, b or c': the choices a help text offers, from their registry."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def budget_text(budgets) -> str:
    """(10.0, 20.0) -> '10,20': budgets as --budgets takes them."""
    return ",".join(f"{b:g}" for b in budgets)


PRESET_HELP = f"Model size: {listed(PRESETS)}."

DbOption = Annotated[
    Optional[str],
    typer.Option("--db", envvar="UMAT_AL_DB",
                 help="SQLite file path, or a URL: postgresql://USER@HOST/DB (default: ./umat-al.db)."),
]
StoreOption = Annotated[
    Optional[str],
    typer.Option("--store", envvar="UMAT_AL_STORE",
                 help="File store directory (default: the one `umat-al init` recorded)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")]

#: The errors with which a disk refuses a write, and what to do about each.
WRITE_ERRNOS = {errno.ENOSPC: "free some space on that disk",
                errno.EDQUOT: "free some of the quota on that disk",
                errno.EFBIG: "raise the file-size limit (`ulimit -f`)",
                errno.EROFS: "make that file system writable (it is mounted read-only)",
                errno.EIO: "check the disk (`dmesg` says more)"}
#: Refusals that are a write's only where a command writes (`writes_into`): elsewhere a read may be
#: what was refused.
PERMISSION_ERRNOS = {errno.EACCES: "get write access to that folder", errno.EPERM: "get write access to that folder"}
_RUST_OS_ERROR = re.compile(r"\(os error (\d+)\)")  # how safetensors' writer names the errno


class WriteRefused(UmatError):
    """The disk refused a write (full, over quota or the file-size limit, read-only, failing)."""

    exit_code = EXIT_WRITE


@contextmanager
def writes_into(folder: Path) -> Iterator[None]:
    """Name `folder` in the one line of a write the disk refuses inside the block, where the
    error itself names no file (a full disk during `write()`, a safetensors writer)."""
    try:
        yield
    except Exception as e:
        failed = write_failure(e, permissions=True)
        if failed is None:
            raise
        code, filename = failed
        raise WriteRefused(_write_failed_line(code, filename or f"a file in {folder}")) from e


def write_failure(error: BaseException | None, *, permissions: bool = False) -> tuple[int, str | None] | None:
    """(errno, the file where known) of a write the disk refused; None for any other error.

    An OSError of WRITE_ERRNOS (and PERMISSION_ERRNOS with `permissions`), or safetensors'
    SafetensorError, which names the errno only in its text ("I/O error: File too large (os error 27)")."""
    refusals = WRITE_ERRNOS | PERMISSION_ERRNOS if permissions else WRITE_ERRNOS
    if isinstance(error, OSError) and error.errno in refusals:
        return error.errno, error.filename
    if type(error).__name__ == "SafetensorError":
        found = _RUST_OS_ERROR.search(str(error))
        if found and int(found[1]) in WRITE_ERRNOS:
            return int(found[1]), None
    return None


def _write_failed_line(code: int, filename: str | None) -> str:
    return (f"{filename or 'a file'}: {os.strerror(code).lower()}; nothing was kept of what was being written: "
            f"{WRITE_ERRNOS.get(code) or PERMISSION_ERRNOS[code]} and run it again")


def _fail(message: str, exit_code: int) -> typer.Exit:
    """Print the one `error: …` line (copied into the --log-file, stamped) and return the Exit to raise."""
    err_console.print(labelled("error:", "red", message), soft_wrap=True)
    record_error(message)
    return typer.Exit(exit_code)


def user_errors(fn):
    """Turn library errors, and writes the disk refused, into one red line on stderr and the
    error's exit code (a disk's refusal: EXIT_WRITE, also where a library error stems from one).

    The message is printed as text, never as rich markup: it quotes file names and codes,
    and a hostile one (`[bold]…`) must not restyle or hide what is said."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (UmatError, CatalogError) as e:
            code = EXIT_WRITE if write_failure(e.__cause__ or e.__context__) else e.exit_code
            raise _fail(str(e), code) from None
        except Exception as e:
            failed = write_failure(e)
            if failed is None:
                raise
            raise _fail(_write_failed_line(*failed), EXIT_WRITE) from None

    return wrapper
