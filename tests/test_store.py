"""The content-addressed store: names, dedup, verification, atomic writes."""

from __future__ import annotations

import errno
import hashlib
import os

import pytest

from catalog.errors import StoreCorrupt, StoreWriteFailed
from catalog.store import CHUNK, Store, sha256_file


@pytest.fixture
def store(tmp_path) -> Store:
    return Store(tmp_path / "store")


def _all_files(store: Store) -> list[str]:
    return sorted(str(p.relative_to(store.root)) for p in store.root.rglob("*") if p.is_file())


def _corrupt(path, data: bytes) -> None:
    os.chmod(path, 0o644)
    path.write_bytes(data)


def test_bytes_are_named_by_their_sha256(store):
    sha = store.put_bytes(b"hello swatch")
    assert sha == hashlib.sha256(b"hello swatch").hexdigest()
    assert store.path(sha) == store.root / sha[:2] / sha[2:]
    assert store.read(sha) == b"hello swatch" and store.has(sha)


def test_large_file_is_streamed_intact(store, tmp_path):
    src = tmp_path / "scan.tif"
    src.write_bytes(os.urandom(2 * CHUNK + 12345))
    sha = store.put_file(src)
    assert sha == hashlib.sha256(src.read_bytes()).hexdigest()
    assert store.path(sha).read_bytes() == src.read_bytes()
    store.verify(sha)


def test_storing_the_same_bytes_twice_is_a_no_op(store, tmp_path):
    sha = store.put_bytes(b"same")
    inode = store.path(sha).stat().st_ino
    (tmp_path / "copy.bin").write_bytes(b"same")
    assert store.put_file(tmp_path / "copy.bin") == sha
    assert store.put_bytes(b"same") == sha
    assert store.path(sha).stat().st_ino == inode
    assert list(store.hashes()) == [sha]
    assert _all_files(store) == [f"{sha[:2]}/{sha[2:]}"]


def test_stored_files_are_read_only(store):
    sha = store.put_bytes(b"keep me")
    assert store.path(sha).stat().st_mode & 0o222 == 0


def test_write_leaves_no_temp_files(store, tmp_path):
    src = tmp_path / "a.bin"
    src.write_bytes(b"a" * 1000)
    store.put_file(src)
    store.put_bytes(b"b")
    assert store.temp_files() == []
    assert all(not name.startswith(".tmp/") for name in _all_files(store))


def test_failed_write_leaves_nothing_behind(store, monkeypatch):
    def no_fsync(fd):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(os, "fsync", no_fsync)
    with pytest.raises(StoreWriteFailed, match="I/O error"):
        store.put_bytes(b"never lands")
    monkeypatch.undo()
    assert _all_files(store) == []


def test_a_full_disk_is_one_line_naming_the_file(store, tmp_path, monkeypatch):
    src = tmp_path / "scan.tif"
    src.write_bytes(b"x" * (3 * CHUNK))

    def full(fd):  # where delayed allocation reports it: the flush to disk
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(StoreWriteFailed) as err:
        store.put_file(src)
    monkeypatch.undo()
    message = str(err.value)
    assert "\n" not in message and "no space left on device" in message and str(src) in message
    assert message.startswith(str(store.root / ".tmp" / "put-")) and err.value.exit_code == 74
    assert _all_files(store) == []


def test_missing_input_file_names_the_path(store, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tif"):
        store.put_file(tmp_path / "nope.tif")
    assert _all_files(store) == []


def test_corrupt_file_is_detected(store):
    sha = store.put_bytes(b"original bytes")
    _corrupt(store.path(sha), b"bit rot")
    with pytest.raises(StoreCorrupt, match=f"hashes to .* not {sha}"):
        store.read(sha)
    with pytest.raises(StoreCorrupt, match="corrupt"):
        store.verify(sha)


def test_missing_file_is_detected(store):
    sha = store.put_bytes(b"soon gone")
    store.path(sha).unlink()
    assert not store.has(sha)
    for check in (store.read, store.verify):
        with pytest.raises(StoreCorrupt, match="missing"):
            check(sha)


@pytest.mark.parametrize("bad", ["", "abc", "G" * 64, "A" * 64, "0" * 63, "../" + "0" * 61])
def test_path_rejects_what_is_not_a_sha256(store, bad):
    with pytest.raises(ValueError, match="sha256"):
        store.path(bad)


def test_hashes_lists_stored_files_only(store):
    shas = sorted(store.put_bytes(bytes([i])) for i in range(5))
    (store.root / "README").write_text("not a blob")
    (store.root / shas[0][:2] / "notes.txt").write_text("not a blob")
    staged = store.stage_bytes(b"in flight")
    assert list(store.hashes()) == shas
    assert store.temp_files() == [staged.temp]


def test_staged_bytes_appear_only_when_published(store):
    first, second = store.stage_bytes(b"payload"), store.stage_bytes(b"payload")
    assert first.sha256 == second.sha256 and not store.has(first.sha256)
    assert store.publish(first) is True
    assert store.publish(second) is False  # already there: the duplicate is dropped
    assert store.read(first.sha256) == b"payload" and store.temp_files() == []
    third = store.stage_bytes(b"discarded")
    store.discard(third)
    assert not store.has(third.sha256) and store.temp_files() == []


def test_empty_store_has_no_hashes(tmp_path):
    assert list(Store(tmp_path / "never-created").hashes()) == []


def test_sha256_file_predicts_the_stored_name(store, tmp_path):
    src = tmp_path / "scan.tif"
    src.write_bytes(os.urandom(CHUNK + 7))
    predicted = sha256_file(src)
    assert not store.has(predicted)
    assert store.put_file(src) == predicted == hashlib.sha256(src.read_bytes()).hexdigest()
