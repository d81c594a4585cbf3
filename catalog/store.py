"""The content-addressed file store: every file is named by the sha256 of its bytes.

Layout: `root/ab/cdef…` (first two hex digits, then the other 62).  A write goes to a temp
file under `root/.tmp/` (same filesystem), is fsync'ed, made read-only, then linked into its
final name; if that name exists the bytes are already stored and the write is a no-op.
Read-only means the read bits an ordinary open() would give (0444 & ~umask), so the store is
as readable as the rest of a run (`umat_al.io.atomic` follows the same rule).
Files are streamed in 1 MiB chunks, so a scan of hundreds of MB never sits in memory.

Staging (`stage_file` / `stage_bytes`, then `publish` or `discard`) is the two-step form that
`Catalog.transaction` uses to publish files only when its database work is ready to commit.

Temp files of a killed writer: each Store writes its temp files as `.tmp/put-TOKEN-…` and holds an
flock on `.tmp/TOKEN.lock` while any of them exists (a fresh TOKEN each time), so a file whose
writer's lock is free was left by a write that died (kill -9, power cut).  The first write of each
Store removes those (`sweep`), and so does `umat-al fsck --repair`; a live import's files, whose
lock is held, are never touched.  A temp file without a lock file (older versions, file systems
without flock) is left alone until it is `UNOWNED_AFTER_S` old.

A write that fails (disk full, quota, read-only, I/O error) raises `StoreWriteFailed` naming the
file being written, and leaves no temp file behind.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import re
import secrets
import stat
import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

from catalog.errors import StoreCorrupt, StoreWriteFailed

try:
    import fcntl
except ImportError:  # Windows: no flock; temp files are judged by their age alone
    fcntl = None  # type: ignore[assignment]

CHUNK = 1 << 20
TEMP_DIR = ".tmp"
TEMP_PREFIX = "put-"
LOCK_SUFFIX = ".lock"
#: A temp file that no writer's lock file claims is left over once it is this old (seconds).
UNOWNED_AFTER_S = 24 * 3600
_FULL = (errno.ENOSPC, errno.EDQUOT)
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


def _new_temp(folder: Path, token: str) -> tuple[int, Path]:
    """A new file in `folder`, open for writing, with open()'s mode (0666 & ~umask), not mkstemp's 0600."""
    while True:
        temp = folder / f"{TEMP_PREFIX}{token}-{secrets.token_hex(8)}"
        try:
            return os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666), temp
        except FileExistsError:
            continue


def _write_failed(e: OSError, path: Path, doing: str) -> StoreWriteFailed:
    """One line: the file being written, what went wrong ("no space left on device"), what it was for."""
    why = e.strerror or str(e)
    why = why[0].lower() + why[1:] if why[1:2].islower() else why
    hint = "; free some space on that disk and try again" if e.errno in _FULL else ""
    return StoreWriteFailed(f"{path}: {why} ({doing}){hint}")


def _take_lock(folder: Path) -> tuple[str, int | None]:
    """A fresh writer token and the fd of `folder/TOKEN.lock`, flock'ed (None where flock is unavailable)."""
    while True:
        token = secrets.token_hex(8)
        lock = folder / f"{token}{LOCK_SUFFIX}"
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        if fcntl is None:
            os.close(fd)
            lock.unlink(missing_ok=True)
            return token, None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.fstat(fd).st_ino == os.stat(lock).st_ino:
                return token, fd
        except (BlockingIOError, FileNotFoundError):  # a sweep took it for a dead writer's: take another
            pass
        except OSError:  # a file system without flock: no lock file, the age rule applies
            os.close(fd)
            lock.unlink(missing_ok=True)
            return token, None
        os.close(fd)


@contextmanager
def _if_free(lock: Path) -> Iterator[bool]:
    """Hold `lock` for the block if no live writer holds it: True then (its writer is dead), else False."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except FileNotFoundError:  # released meanwhile: its writer is done with its files
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            free = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except OSError:  # held (BlockingIOError), gone, or flock unsupported: leave it alone
            free = False
        yield free
    finally:
        os.close(fd)


def _token_of(temp: Path) -> str | None:
    """The writer token in `put-TOKEN-RANDOM` (None for a name without one)."""
    parts = temp.name[len(TEMP_PREFIX):].split("-")
    return parts[0] if len(parts) == 2 else None


class Store:
    """Files named by their sha256 under `root`; nothing stored is ever overwritten."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self._mutex = threading.Lock()
        self._token: str | None = None  # this store's writer token while it has temp files
        self._lock_fd: int | None = None
        self._pending: set[Path] = set()
        self._swept = False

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
        """Temp files of writes that are in progress or were interrupted (not the writers' lock files)."""
        tmp = self.root / TEMP_DIR
        if not tmp.is_dir():
            return []
        return sorted(p for p in tmp.iterdir() if p.is_file() and p.name.startswith(TEMP_PREFIX))

    def sweep(self, *, dry_run: bool = False) -> list[Path]:
        """Remove the temp files that no live write holds (a killed import's or round's), with their
        writers' lock files; return the temp files removed (with `dry_run`: that would be removed)."""
        tmp = self.root / TEMP_DIR
        if not tmp.is_dir():
            return []
        by_token: dict[str | None, list[Path]] = defaultdict(list)
        for temp in self.temp_files():
            by_token[_token_of(temp)].append(temp)
        locks = {p.name[: -len(LOCK_SUFFIX)]: p for p in tmp.glob(f"*{LOCK_SUFFIX}") if p.is_file()}
        stale: list[Path] = []
        for token in sorted(set(by_token) | set(locks), key=str):
            files, lock = by_token.get(token, []), locks.get(token or "")
            if lock is None:  # no writer claims them: judged by age
                old = time.time() - UNOWNED_AFTER_S
                stale += _removed([p for p in files if _mtime(p) < old], dry_run)
            elif fcntl is not None:
                with _if_free(lock) as free:
                    if free:
                        stale += _removed(files, dry_run)
                        _removed([lock], dry_run)
        return sorted(stale)

    # -- staging: write now, make visible later ------------------------------------------

    def stage_file(self, path: str | os.PathLike[str]) -> Staged:
        """Copy `path` into a temp file of the store, hashing as it streams."""
        with open(path, "rb") as src:
            return self._stage(src, f"storing {path}")

    def stage_bytes(self, data: bytes) -> Staged:
        return self._stage(io.BytesIO(data), f"storing {len(data)} bytes")

    def publish(self, staged: Staged) -> bool:
        """Give the staged bytes their hash name; True if this call added them to the store.

        False when the hash was already stored (the temp copy is dropped).  The temp file is
        gone afterwards either way.
        """
        dest = self.path(staged.sha256)
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(staged.temp, dest)  # atomic "create if absent": exactly one writer wins
                added = True
            except FileExistsError:
                added = False
            except OSError as e:  # filesystem without hard links: rename instead
                if e.errno in _FULL:
                    raise
                added = not dest.exists()
                if added:
                    os.replace(staged.temp, dest)
            if added:
                _fsync_dir(dest.parent)
        except OSError as e:
            raise _write_failed(e, dest, f"publishing {staged.temp.name}") from None
        finally:
            self.discard(staged)
        return added

    def discard(self, staged: Staged) -> None:
        """Drop a staged temp file that will not be published."""
        staged.temp.unlink(missing_ok=True)
        self._forget(staged.temp)

    def unpublish(self, sha: str) -> None:
        """Remove a file this process just published (a transaction's rollback; nothing else)."""
        self.path(sha).unlink(missing_ok=True)

    def _stage(self, src: BinaryIO, doing: str) -> Staged:
        fd, temp = self._open_temp(doing)
        try:
            digest = hashlib.sha256()
            with os.fdopen(fd, "wb") as out:
                while chunk := src.read(CHUNK):
                    digest.update(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            os.chmod(temp, stat.S_IMODE(temp.stat().st_mode) & 0o444)  # read-only, as readable as umask allows
        except BaseException as e:
            self.discard(Staged("", temp))
            if isinstance(e, OSError):
                raise _write_failed(e, temp, doing) from None
            raise
        return Staged(digest.hexdigest(), temp)

    # -- this store's claim on its temp files ------------------------------------------------

    def _open_temp(self, doing: str) -> tuple[int, Path]:
        """A new temp file, pending until published or discarded; the first sweeps what killed writers left."""
        tmp_dir = self.root / TEMP_DIR
        with self._mutex:
            try:
                tmp_dir.mkdir(parents=True, exist_ok=True)
                if self._token is None:
                    self._token, self._lock_fd = _take_lock(tmp_dir)
                fd, temp = _new_temp(tmp_dir, self._token)
            except OSError as e:
                self._release_if_idle()
                raise _write_failed(e, tmp_dir, doing) from None
            self._pending.add(temp)
            sweep, self._swept = not self._swept, True
        if sweep:
            self.sweep()
        return fd, temp

    def _forget(self, temp: Path) -> None:
        """`temp` is gone (published, discarded, or its write failed)."""
        with self._mutex:
            self._pending.discard(temp)
            self._release_if_idle()

    def _release_if_idle(self) -> None:
        """Give up the writer token and its lock once no temp file of ours is left (caller holds the mutex)."""
        if self._pending or self._token is None:
            return
        if self._lock_fd is not None:
            (self.root / TEMP_DIR / f"{self._token}{LOCK_SUFFIX}").unlink(missing_ok=True)
            os.close(self._lock_fd)
        self._token, self._lock_fd = None, None


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return float("inf")


def _removed(paths: list[Path], dry_run: bool) -> list[Path]:
    """`paths` unlinked (unless `dry_run`); those that were there."""
    if dry_run:
        return [p for p in paths if p.exists()]
    gone = []
    for p in paths:
        try:
            p.unlink()
            gone.append(p)
        except FileNotFoundError:
            pass
    return gone


def _hash_stream(f: BinaryIO) -> str:
    digest = hashlib.sha256()
    while chunk := f.read(CHUNK):
        digest.update(chunk)
    return digest.hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The sha256 of the file at `path` (streamed), i.e. the name it has or would have here."""
    with open(path, "rb") as f:
        return _hash_stream(f)
