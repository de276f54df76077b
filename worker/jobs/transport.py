"""Moving a job's files between a remote worker and the blob store by URL: ``file://`` for a store on the same
machine, ``http(s)://`` for presigned S3 URLs (so a worker needs no storage credentials of its own)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from urllib.parse import unquote, urlparse

import httpx

from nbvh.client.digest import file_sha256

RETRIES = 5


class TransferError(RuntimeError):
    pass


def _local(url: str) -> Path | None:
    parsed = urlparse(url)
    return Path(unquote(parsed.path)) if parsed.scheme == "file" else None


def _retrying(action, what: str):
    for attempt in range(RETRIES):
        try:
            return action()
        except (httpx.TransportError, httpx.HTTPStatusError, OSError) as exc:
            if attempt == RETRIES - 1 or (
                isinstance(exc, httpx.HTTPStatusError) and exc.response.status_code in (400, 403, 404)
            ):
                raise TransferError(f"{what}: {exc}") from exc
            time.sleep(min(8.0, 0.5 * 2**attempt))


def fetch(url: str, dest: Path, sha256: str) -> None:
    """Download to ``dest`` and check the digest (a corrupt transfer never reaches the importer)."""
    tmp = dest.with_name(dest.name + ".partial")

    def download() -> None:
        source = _local(url)
        if source is not None:
            shutil.copyfile(source, tmp)
            return
        with httpx.stream("GET", url, timeout=httpx.Timeout(60.0, connect=10.0)) as response:
            response.raise_for_status()
            with open(tmp, "wb") as f:
                for block in response.iter_bytes(1 << 20):
                    f.write(block)

    _retrying(download, "downloading the asset")
    if file_sha256(tmp) != sha256:
        tmp.unlink(missing_ok=True)
        raise TransferError(f"the downloaded asset does not match its sha256 {sha256}")
    os.replace(tmp, dest)


def put(path: Path, url: str) -> None:
    """Upload one result file. A presigned PUT (or a rename here) makes the object appear whole or not at all."""

    def upload() -> None:
        target = _local(url)
        if target is not None:
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(target.name + ".partial")
            shutil.copyfile(path, tmp)
            os.replace(tmp, target)
            return
        with open(path, "rb") as f:
            response = httpx.put(url, content=f.read(), timeout=httpx.Timeout(120.0, connect=10.0))
        response.raise_for_status()

    _retrying(upload, f"uploading {path.name}")
