"""The content-addressed file store: every file is named by the sha256 of its bytes.

Layout: `root/ab/cdef…` (first two hex digits, then the other 62).  A write goes to a temp
file under `root/.tmp/` (same filesystem), is fsync'ed, made read-only, then linked into its
final name; if that name exists the bytes are already stored and the write is a no-op.
Read-only means the read bits an ordinary open() would give (0444 & ~umask), so the store is
as readable as the rest of a run (`umat_al.io.atomic` follows the same rule).
Files are streamed in 1 MiB chunks, so a scan of hundreds of MB never sits in memory.

Staging (`stage_file` / `stage_bytes`, then `publish` or `discard`) is the two-step form that
`Catalog.transaction` uses to publish files only when its database work is ready to commit.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

from catalog.errors import StoreCorrupt

CHUNK = 1 << 20
TEMP_DIR = ".tmp"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_HEX2 = re.compile(r"^[0-9a-f]{2}$")
_HEX62 = re.compile(r"^[0-9a-f]{62}$")


@dataclass(frozen=True)
class Staged:
    """Bytes written and fsync'ed under the store's temp dir, not yet visible under their hash."""

    sha256: str
    temp: Path


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # platforms that cannot open a directory (Windows) have no dir fsync
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _new_temp(folder: Path) -> tuple[int, Path]:
    """A new file in `folder`, open for writing, with open()'s mode (0666 & ~umask), not mkstemp's 0600."""
    while True:
        temp = folder / f"put-{secrets.token_hex(8)}"
        try:
            return os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666), temp
        except FileExistsError:
            continue


class Store:
    """Files named by their sha256 under `root`; nothing stored is ever overwritten."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    def path(self, sha: str) -> Path:
        """Where the file with hash `sha` lives (whether or not it is there)."""
        if not isinstance(sha, str) or not _HEX64.match(sha):
            raise ValueError(f"not a sha256 hex digest (64 lower-case hex digits): {sha!r}")
        return self.root / sha[:2] / sha[2:]

    def has(self, sha: str) -> bool:
        return self.path(sha).is_file()

    def put_file(self, path: str | os.PathLike[str]) -> str:
        """Store the file at `path`; return its sha256.  Storing the same bytes again is a no-op."""
        staged = self.stage_file(path)
        self.publish(staged)
        return staged.sha256

    def put_bytes(self, data: bytes) -> str:
        """Store `data`; return its sha256."""
        staged = self.stage_bytes(data)
        self.publish(staged)
        return staged.sha256

    def read(self, sha: str) -> bytes:
        """The bytes stored under `sha`; StoreCorrupt if missing or if they do not hash to `sha`."""
        path = self.path(sha)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise StoreCorrupt(f"{path}: missing from the store (sha256 {sha})") from None
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha:
            raise StoreCorrupt(f"{path}: content hashes to {actual}, not {sha}; the file is corrupt")
        return data

    def verify(self, sha: str) -> None:
        """Stream the file under `sha` and check its hash; StoreCorrupt if missing or wrong."""
        path = self.path(sha)
        try:
            with path.open("rb") as f:
                actual = _hash_stream(f)
        except FileNotFoundError:
            raise StoreCorrupt(f"{path}: missing from the store (sha256 {sha})") from None
        if actual != sha:
            raise StoreCorrupt(f"{path}: content hashes to {actual}, not {sha}; the file is corrupt")

    def hashes(self) -> Iterator[str]:
        """Every hash stored, in sorted order (temp files and foreign names are skipped)."""
        if not self.root.is_dir():
            return
        for top in sorted(p for p in self.root.iterdir() if p.is_dir() and _HEX2.match(p.name)):
            for f in sorted(top.iterdir()):
                if f.is_file() and _HEX62.match(f.name):
                    yield top.name + f.name

    def temp_files(self) -> list[Path]:
        """Temp files left by writes that are in progress or were interrupted."""
        tmp = self.root / TEMP_DIR
        return sorted(p for p in tmp.iterdir() if p.is_file()) if tmp.is_dir() else []

    # -- staging: write now, make visible later ------------------------------------------

    def stage_file(self, path: str | os.PathLike[str]) -> Staged:
        """Copy `path` into a temp file of the store, hashing as it streams."""
        with open(path, "rb") as src:
            return self._stage(src)

    def stage_bytes(self, data: bytes) -> Staged:
        return self._stage(io.BytesIO(data))

    def publish(self, staged: Staged) -> bool:
        """Give the staged bytes their hash name; True if this call added them to the store.

        False when the hash was already stored (the temp copy is dropped).  The temp file is
        gone afterwards either way.
        """
        dest = self.path(staged.sha256)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(staged.temp, dest)  # atomic "create if absent": exactly one writer wins
            added = True
        except FileExistsError:
            added = False
        except OSError:  # filesystem without hard links: rename instead
            added = not dest.exists()
            if added:
                os.replace(staged.temp, dest)
        staged.temp.unlink(missing_ok=True)
        if added:
            _fsync_dir(dest.parent)
        return added

    def discard(self, staged: Staged) -> None:
        """Drop a staged temp file that will not be published."""
        staged.temp.unlink(missing_ok=True)

    def unpublish(self, sha: str) -> None:
        """Remove a file this process just published (a transaction's rollback; nothing else)."""
        self.path(sha).unlink(missing_ok=True)

    def _stage(self, src: BinaryIO) -> Staged:
        tmp_dir = self.root / TEMP_DIR
        tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, temp = _new_temp(tmp_dir)
        try:
            digest = hashlib.sha256()
            with os.fdopen(fd, "wb") as out:
                while chunk := src.read(CHUNK):
                    digest.update(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            os.chmod(temp, stat.S_IMODE(temp.stat().st_mode) & 0o444)  # read-only, as readable as umask allows
        except BaseException:
            temp.unlink(missing_ok=True)
            raise
        return Staged(digest.hexdigest(), temp)


def _hash_stream(f: BinaryIO) -> str:
    digest = hashlib.sha256()
    while chunk := f.read(CHUNK):
        digest.update(chunk)
    return digest.hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The sha256 of the file at `path` (streamed), i.e. the name it has or would have here."""
    with open(path, "rb") as f:
        return _hash_stream(f)
