"""Content-addressed blob store on local disk: uploads and bundles, named by their SHA-256.

A blob becomes visible only complete and synced: bytes go to a temporary file in the store, which is fsynced
and renamed onto its final name (then the folder is fsynced), so a crash never leaves a partial blob under a
real name, and writing the same content twice is harmless.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

from nbvh.client.digest import file_sha256

_HEX = frozenset("0123456789abcdef")


class BlobNotFound(KeyError):
    pass


class BlobStore(Protocol):
    """What the service needs of a blob store: local disk (:class:`LocalBlobStore`) or S3 (``s3_blobs``).

    Blobs are named by their SHA-256. "Staging" objects are a worker's results under a per-run key, invisible
    to readers of blobs until the server has checked their digest and adopted them."""

    def put_file(self, path: Path, digest: str | None = None, move: bool = False) -> str: ...
    def read_all(self, digest: str) -> bytes: ...
    def iter_range(self, digest: str, start: int, end: int, chunk: int) -> Iterator[bytes]: ...
    def fetch(self, digest: str, dest: Path) -> None: ...
    def size(self, digest: str) -> int: ...
    def exists(self, digest: str) -> bool: ...
    def delete(self, digest: str) -> None: ...
    def digests(self) -> Iterator[str]: ...
    def modified(self, digest: str) -> float: ...
    def ready(self) -> bool: ...
    def asset_url(self, digest: str, expires_s: int) -> str: ...
    def staging_url(self, key: str, expires_s: int) -> str: ...
    def adopt_staging(self, key: str, expected_sha256: str) -> int: ...
    def delete_staging(self, prefix: str) -> None: ...
    def staging_runs(self) -> Iterator[tuple[str, str]]: ...
    def download_url(self, digest: str, filename: str, expires_s: int) -> str | None: ...


class ChecksumMismatch(ValueError):
    pass


def fsync_path(path: Path) -> None:
    """fsync a file or a folder (a folder: so a rename inside it is durable)."""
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

    def __init__(self, store: LocalBlobStore):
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

    def __enter__(self) -> BlobWriter:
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

    def put_file(self, path: Path, digest: str | None = None, move: bool = False) -> str:
        """Store a finished file. ``move``: take the file itself (same filesystem: a rename, no copy); ``digest``:
        its SHA-256 when the caller already computed it while writing."""
        if move and digest and os.stat(path).st_dev == os.stat(self.root).st_dev:
            fsync_path(path)
            self._adopt(Path(path), digest)
            return digest
        with self.writer() as w, open(path, "rb") as f:
            while block := f.read(1 << 20):
                w.write(block)
            written = w.commit().digest
        if move:
            Path(path).unlink(missing_ok=True)
        return written

    def read_all(self, digest: str) -> bytes:
        with self.open(digest) as f:
            return f.read()

    def iter_range(self, digest: str, start: int, end: int, chunk: int = 1 << 20) -> Iterator[bytes]:
        with self.open(digest) as f:
            f.seek(start)
            position = start
            while position < end:
                data = f.read(min(chunk, end - position))
                if not data:
                    return
                position += len(data)
                yield data

    def fetch(self, digest: str, dest: Path) -> None:
        """A local copy for a worker: a hard link when possible (blobs are never modified in place)."""
        source = self.local_path(digest)
        if not source.is_file():
            raise BlobNotFound(digest)
        Path(dest).unlink(missing_ok=True)
        try:
            os.link(source, dest)
        except OSError:
            shutil.copyfile(source, dest)

    def ready(self) -> bool:
        return self.root.is_dir() and os.access(self.root, os.W_OK)

    def modified(self, digest: str) -> float:
        try:
            return self.local_path(digest).stat().st_mtime
        except FileNotFoundError:
            return 0.0

    # -- staging, for workers on this machine (file:// URLs) ---------------------------------------------------------
    def _staging_path(self, key: str) -> Path:
        path = (self.root / "staging" / key).resolve()
        if not str(path).startswith(str((self.root / "staging").resolve()) + os.sep):
            raise ValueError(f"staging key {key!r} escapes the store")
        return path

    def asset_url(self, digest: str, expires_s: int) -> str:
        return self.local_path(digest).resolve().as_uri()

    def staging_url(self, key: str, expires_s: int) -> str:
        path = self._staging_path(key)
        for attempt in range(8):
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                break
            except FileNotFoundError:
                # mkdir -p made the job's folder, then a concurrent delete_staging of the job's previous run
                # removed it as empty before the run's folder went in (two replicas judging one lost run).
                if attempt == 7:
                    raise
        return path.as_uri()

    def adopt_staging(self, key: str, expected_sha256: str) -> int:
        path = self._staging_path(key)
        if not path.is_file():
            raise BlobNotFound(f"staging object {key}")
        actual = file_sha256(path)
        if actual != expected_sha256:
            raise ChecksumMismatch(f"{key}: sha256 {actual}, the worker reported {expected_sha256}")
        size = path.stat().st_size
        self.put_file(path, actual, move=True)
        return size

    def delete_staging(self, prefix: str) -> None:
        path = self._staging_path(prefix)
        shutil.rmtree(path, ignore_errors=True)
        staging = (self.root / "staging").resolve()
        if path.parent != staging:  # a run's folder: its job's folder goes too once it is empty
            with contextlib.suppress(OSError):
                path.parent.rmdir()

    def staging_runs(self) -> Iterator[tuple[str, str]]:
        """(job id, run id) of every run folder under ``staging/``."""
        staging = self.root / "staging"
        for job in sorted(staging.iterdir()) if staging.is_dir() else ():
            if job.is_dir():
                for run in sorted(job.iterdir()):
                    if run.is_dir():
                        yield job.name, run.name

    def download_url(self, digest: str, filename: str, expires_s: int) -> str | None:
        return None  # served by the API itself

    def _adopt(self, tmp: Path, digest: str) -> None:
        final = self.local_path(digest)
        final.parent.mkdir(exist_ok=True)
        os.replace(tmp, final)
        fsync_path(final.parent)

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
        for folder in list(self.root.iterdir()):
            if folder.is_dir() and len(folder.name) == 2:
                yield from (p.name for p in folder.iterdir() if p.is_file())
