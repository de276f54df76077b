"""The S3 blob store against a real MinIO server: multipart uploads, ranges, staging adoption with digest checks,
presigned URLs."""

from __future__ import annotations

import hashlib
import os

import httpx
import pytest

from nbvh.client.digest import file_sha256
from nbvh.server.store.blobs import BlobNotFound, ChecksumMismatch
from nbvh.server.store.s3_blobs import MULTIPART_THRESHOLD, S3BlobStore, parse_s3_url
from tests.support.backends import MinioServer

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def minio(tmp_path_factory, minio_binary):
    server = MinioServer(tmp_path_factory.mktemp("minio"), minio_binary).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def store(minio, monkeypatch, request) -> S3BlobStore:
    for key, value in minio.env.items():
        monkeypatch.setenv(key, value)
    return S3BlobStore(f"s3://{minio.bucket}/{request.node.name}", minio.endpoint)


def test_multipart_put_ranges_and_delete(store, tmp_path):
    big = tmp_path / "big.bin"
    big.write_bytes(os.urandom(MULTIPART_THRESHOLD + 3 * 1024 * 1024))  # above the threshold: multipart upload
    digest = store.put_file(big)
    assert digest == file_sha256(big) and store.exists(digest) and store.size(digest) == big.stat().st_size
    data = big.read_bytes()
    assert b"".join(store.iter_range(digest, 1000, 5000, chunk=512)) == data[1000:5000]
    assert b"".join(store.iter_range(digest, len(data) - 7, len(data))) == data[-7:]
    store.fetch(digest, tmp_path / "copy.bin")
    assert (tmp_path / "copy.bin").read_bytes() == data
    assert list(store.digests()) == [digest]
    store.put_file(big, digest)  # idempotent: the same content again changes nothing
    store.delete(digest)
    assert not store.exists(digest)
    with pytest.raises(BlobNotFound):
        store.read_all(digest)
    with pytest.raises(BlobNotFound):
        store.size("f" * 64)


def test_staging_is_adopted_only_with_the_reported_digest(store, minio, tmp_path):
    result = tmp_path / "bundle.nbvh"
    result.write_bytes(b"neural bvh bundle bytes" * 1000)
    url = store.staging_url("job1/run1/bundle.nbvh", 600)
    assert httpx.put(url, content=result.read_bytes()).status_code == 200  # what a worker does
    with pytest.raises(ChecksumMismatch):
        store.adopt_staging("job1/run1/bundle.nbvh", "0" * 64)
    assert list(store.digests()) == []  # a result that fails its check never becomes a blob
    size = store.adopt_staging("job1/run1/bundle.nbvh", file_sha256(result))
    assert size == result.stat().st_size and store.read_all(file_sha256(result)) == result.read_bytes()
    with pytest.raises(BlobNotFound):  # adopted: the staging object is gone
        store.adopt_staging("job1/run1/bundle.nbvh", file_sha256(result))
    httpx.put(store.staging_url("job1/run2/bundle.nbvh", 600), content=b"superseded")
    assert minio.keys(f"{store.prefix}/staging/") == [f"{store.prefix}/staging/job1/run2/bundle.nbvh"]
    for name in ("bundle.nbvh", "report.json"):
        httpx.put(store.staging_url(f"job1/run3/{name}", 600), content=b"x")
    assert sorted(store.staging_runs()) == [("job1", "run2"), ("job1", "run3")]  # one entry per run
    store.delete_staging("job1/run3")
    assert list(store.staging_runs()) == [("job1", "run2")]
    store.delete_staging("job1")
    assert minio.keys(f"{store.prefix}/staging/") == [] and list(store.staging_runs()) == []


def test_presigned_urls_fetch_assets_and_bundles(store, tmp_path):
    asset = tmp_path / "asset.glb"
    asset.write_bytes(b"glTF" + os.urandom(4096))
    digest = store.put_file(asset)
    assert httpx.get(store.asset_url(digest, 600)).content == asset.read_bytes()
    download = httpx.get(store.download_url(digest, "job.nbvh", 600))
    assert hashlib.sha256(download.content).hexdigest() == digest
    assert 'filename="job.nbvh"' in download.headers["content-disposition"]
    assert store.ready()


def test_urls_are_checked():
    assert parse_s3_url("s3://bucket/a/b/") == ("bucket", "a/b")
    for bad in ("http://bucket/x", "s3:///x", "bucket/x"):
        with pytest.raises(ValueError):
            parse_s3_url(bad)
