"""Blob store on any S3-compatible object storage (AWS S3, MinIO, ...) through boto3.

Layout under ``s3://bucket/prefix/``: ``blobs/<sha256>`` (content-addressed, immutable) and
``staging/<job>/<run>/<file>`` (a worker's results, uploaded with presigned PUT URLs; adopted into ``blobs/``
once the server has checked their digest). Every upload carries an S3 SHA-256 checksum that the store verifies
on receipt (boto3's multipart transfer for big files), and every adopted object is hashed again by the server,
so a corrupt or truncated upload never becomes a blob. An S3 PUT or multipart upload is invisible until it is
complete, so a worker that dies mid-upload leaves nothing a reader could see.
"""

from __future__ import annotations

import base64
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import ClientError

from nbvh.client.digest import file_sha256
from nbvh.server.store.blobs import BlobNotFound, ChecksumMismatch

_HEX = frozenset("0123456789abcdef")
MULTIPART_THRESHOLD = 16 << 20


def parse_s3_url(url: str) -> tuple[str, str]:
    parsed = urlparse(url)
    if parsed.scheme != "s3" or not parsed.netloc:
        raise ValueError(f"blob URL must look like s3://bucket/prefix, got {url!r}")
    return parsed.netloc, parsed.path.strip("/")


class S3BlobStore:
    def __init__(self, url: str, endpoint_url: str = "", region: str = "", public_endpoint_url: str = ""):
        self.bucket, self.prefix = parse_s3_url(url)
        config = Config(
            signature_version="s3v4",
            retries={"max_attempts": 8, "mode": "adaptive"},
            s3={"addressing_style": "path"} if endpoint_url else None,
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
        )
        session = boto3.session.Session()
        kwargs = dict(
            endpoint_url=endpoint_url or None,
            region_name=region or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1",
            config=config,
        )
        self.s3 = session.client("s3", **kwargs)
        # Presigned URLs handed to workers and clients may need the address they can reach.
        self.presigner = (
            session.client("s3", **{**kwargs, "endpoint_url": public_endpoint_url or endpoint_url or None})
            if public_endpoint_url
            else self.s3
        )
        self.transfer = TransferConfig(multipart_threshold=MULTIPART_THRESHOLD, multipart_chunksize=MULTIPART_THRESHOLD)

    def _key(self, *parts: str) -> str:
        return "/".join(p for p in (self.prefix, *parts) if p)

    def _blob_key(self, digest: str) -> str:
        if len(digest) != 64 or not set(digest) <= _HEX:
            raise BlobNotFound(f"not a sha256 digest: {digest!r}")
        return self._key("blobs", digest)

    def _missing(self, exc: ClientError) -> bool:
        return exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound")

    # -- blobs ---------------------------------------------------------------------------------------------------
    def put_file(self, path: Path, digest: str | None = None, move: bool = False) -> str:
        digest = digest or file_sha256(path)
        if not self.exists(digest):
            extra = {"ChecksumAlgorithm": "SHA256"}
            if Path(path).stat().st_size < MULTIPART_THRESHOLD:  # one PUT: the whole-object checksum is checked
                extra["ChecksumSHA256"] = base64.b64encode(bytes.fromhex(digest)).decode()
            self.s3.upload_file(str(path), self.bucket, self._blob_key(digest), ExtraArgs=extra, Config=self.transfer)
        if move:
            Path(path).unlink(missing_ok=True)
        return digest

    def read_all(self, digest: str) -> bytes:
        try:
            return self.s3.get_object(Bucket=self.bucket, Key=self._blob_key(digest))["Body"].read()
        except ClientError as exc:
            if self._missing(exc):
                raise BlobNotFound(digest) from None
            raise

    def iter_range(self, digest: str, start: int, end: int, chunk: int = 1 << 20) -> Iterator[bytes]:
        if end <= start:
            return
        try:
            body = self.s3.get_object(Bucket=self.bucket, Key=self._blob_key(digest), Range=f"bytes={start}-{end - 1}")[
                "Body"
            ]
        except ClientError as exc:
            if self._missing(exc):
                raise BlobNotFound(digest) from None
            raise
        with body:
            while data := body.read(chunk):
                yield data

    def fetch(self, digest: str, dest: Path) -> None:
        tmp = Path(dest).with_name(Path(dest).name + ".partial")
        try:
            self.s3.download_file(self.bucket, self._blob_key(digest), str(tmp), Config=self.transfer)
        except ClientError as exc:
            if self._missing(exc):
                raise BlobNotFound(digest) from None
            raise
        if file_sha256(tmp) != digest:
            tmp.unlink(missing_ok=True)
            raise ChecksumMismatch(f"blob {digest} read back with another digest")
        os.replace(tmp, dest)

    def _head(self, key: str) -> dict | None:
        try:
            return self.s3.head_object(Bucket=self.bucket, Key=key)
        except ClientError as exc:
            if self._missing(exc):
                return None
            raise

    def size(self, digest: str) -> int:
        head = self._head(self._blob_key(digest))
        if head is None:
            raise BlobNotFound(digest)
        return int(head["ContentLength"])

    def exists(self, digest: str) -> bool:
        try:
            return self._head(self._blob_key(digest)) is not None
        except BlobNotFound:
            return False

    def delete(self, digest: str) -> None:
        self.s3.delete_object(Bucket=self.bucket, Key=self._blob_key(digest))

    def digests(self) -> Iterator[str]:
        for obj in self._list(self._key("blobs") + "/"):
            yield obj["Key"].rsplit("/", 1)[-1]

    def modified(self, digest: str) -> float:
        head = self._head(self._blob_key(digest))
        return head["LastModified"].timestamp() if head else 0.0

    def _list(self, prefix: str) -> Iterator[dict]:
        for page in self.s3.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
            yield from page.get("Contents", [])

    def ready(self) -> bool:
        try:
            self.s3.head_bucket(Bucket=self.bucket)
            return True
        except Exception:
            return False

    # -- URLs for workers and clients -------------------------------------------------------------------------------
    def asset_url(self, digest: str, expires_s: int) -> str:
        return self.presigner.generate_presigned_url(
            "get_object", ExpiresIn=expires_s, Params={"Bucket": self.bucket, "Key": self._blob_key(digest)}
        )

    def staging_url(self, key: str, expires_s: int) -> str:
        return self.presigner.generate_presigned_url(
            "put_object", ExpiresIn=expires_s, Params={"Bucket": self.bucket, "Key": self._key("staging", key)}
        )

    def adopt_staging(self, key: str, expected_sha256: str) -> int:
        """Check a worker's upload byte for byte against the digest it reported, then make it a blob."""
        staging = self._key("staging", key)
        with tempfile.NamedTemporaryFile(prefix="nbvh-adopt-") as tmp:
            try:
                self.s3.download_fileobj(self.bucket, staging, tmp, Config=self.transfer)
            except ClientError as exc:
                if self._missing(exc):
                    raise BlobNotFound(f"staging object {key}") from None
                raise
            tmp.flush()
            actual = file_sha256(Path(tmp.name))
            if actual != expected_sha256:
                raise ChecksumMismatch(f"{key}: sha256 {actual}, the worker reported {expected_sha256}")
            size = os.path.getsize(tmp.name)
            self.put_file(Path(tmp.name), actual)
        self.s3.delete_object(Bucket=self.bucket, Key=staging)
        return size

    def delete_staging(self, prefix: str) -> None:
        keys = [{"Key": o["Key"]} for o in self._list(self._key("staging", prefix).rstrip("/") + "/")]
        for start in range(0, len(keys), 1000):
            self.s3.delete_objects(Bucket=self.bucket, Delete={"Objects": keys[start : start + 1000]})

    def staging_runs(self) -> Iterator[tuple[str, str]]:
        """(job id, run id) of every run with an object under ``staging/`` (one listing of the prefix)."""
        root = self._key("staging") + "/"
        seen: set[tuple[str, str]] = set()
        for obj in self._list(root):
            job, _, rest = obj["Key"][len(root) :].partition("/")
            run, _, name = rest.partition("/")
            if job and run and name and (job, run) not in seen:
                seen.add((job, run))
                yield job, run

    def download_url(self, digest: str, filename: str, expires_s: int) -> str | None:
        return self.presigner.generate_presigned_url(
            "get_object",
            ExpiresIn=expires_s,
            Params={
                "Bucket": self.bucket,
                "Key": self._blob_key(digest),
                "ResponseContentDisposition": f'attachment; filename="{filename}"',
            },
        )
