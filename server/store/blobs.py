"""Content-addressed blob store on local disk: uploads and bundles, named by their SHA-256.

A blob becomes visible only complete and synced: bytes go to a temporary file in the store, which is fsynced
and renamed onto its final name (then the folder is fsynced), so a crash never leaves a partial blob under a
real name, and writing the same content twice is harmless.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator, Protocol

_HEX = frozenset("0123456789abcdef")


class BlobNotFound(KeyError):
    pass


class BlobStore(Protocol):
    """What the service needs of a blob store (issue 6 adds S3 behind the same methods)."""

    def writer(self) -> "BlobWriter": ...
    def put_file(self, path: Path) -> str: ...
    def open(self, digest: str) -> BinaryIO: ...
    def size(self, digest: str) -> int: ...
    def exists(self, digest: str) -> bool: ...
    def delete(self, digest: str) -> None: ...
    def local_path(self, digest: str) -> Path: ...
    def digests(self) -> Iterator[str]: ...


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class WrittenBlob:
    digest: str
    size: int


class BlobWriter:
    """Streams bytes into the store; ``commit`` syncs, names the blob by its digest and returns it."""

    def __init__(self, store: "LocalBlobStore"):
        self._store = store
        fd, name = tempfile.mkstemp(prefix=".incoming-", dir=store.root)
        self._file = os.fdopen(fd, "wb")
        self._tmp = Path(name)
        self._hash = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> None:
        self._file.write(data)
        self._hash.update(data)
        self.size += len(data)

    @property
    def hexdigest(self) -> str:
        return self._hash.hexdigest()

    def commit(self) -> WrittenBlob:
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        digest = self._hash.hexdigest()
        self._store._adopt(self._tmp, digest)
        return WrittenBlob(digest, self.size)

    def abort(self) -> None:
        if not self._file.closed:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "BlobWriter":
        return self

    def __exit__(self, exc_type, *_exc) -> None:
        if exc_type is not None or not self._file.closed:
            self.abort()


class LocalBlobStore:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        for stale in self.root.glob(".incoming-*"):  # left by a crash mid-write; never referenced
            stale.unlink(missing_ok=True)

    def local_path(self, digest: str) -> Path:
        if len(digest) != 64 or not set(digest) <= _HEX:
            raise BlobNotFound(f"not a sha256 digest: {digest!r}")
        return self.root / digest[:2] / digest

    def writer(self) -> BlobWriter:
        return BlobWriter(self)

    def put_file(self, path: Path) -> str:
        """Copy a finished file into the store (the source stays where it is)."""
        with self.writer() as w, open(path, "rb") as f:
            while block := f.read(1 << 20):
                w.write(block)
            return w.commit().digest

    def _adopt(self, tmp: Path, digest: str) -> None:
        final = self.local_path(digest)
        final.parent.mkdir(exist_ok=True)
        os.replace(tmp, final)
        fsync_dir(final.parent)

    def open(self, digest: str) -> BinaryIO:
        try:
            return open(self.local_path(digest), "rb")
        except FileNotFoundError:
            raise BlobNotFound(digest) from None

    def size(self, digest: str) -> int:
        try:
            return self.local_path(digest).stat().st_size
        except FileNotFoundError:
            raise BlobNotFound(digest) from None

    def exists(self, digest: str) -> bool:
        try:
            return self.local_path(digest).is_file()
        except BlobNotFound:
            return False

    def delete(self, digest: str) -> None:
        self.local_path(digest).unlink(missing_ok=True)

    def digests(self) -> Iterator[str]:
        for folder in self.root.iterdir():
            if folder.is_dir() and len(folder.name) == 2:
                yield from (p.name for p in folder.iterdir() if p.is_file())

    def copy_to(self, digest: str, dest: Path) -> None:
        shutil.copyfile(self.local_path(digest), dest)
