"""TLS on both faces, and the per-tenant limit on active jobs."""

from __future__ import annotations

import shutil
import ssl
import subprocess

import httpx
import pytest

from nbvh.client import ApiError, Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from nbvh.server.auth import create_token
from nbvh.server.store.jobs import JobStore
from tests.support.assets import write_test_glb
from tests.support.service import fast_config

pytestmark = pytest.mark.slow


@pytest.fixture
def certificate(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (needed to make a test certificate)")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ],
        check=True,
        capture_output=True,
    )
    return cert, key


def test_tls_grpc_and_rest(tmp_path, certificate):
    cert, key = certificate
    data = tmp_path / "data"
    data.mkdir()
    token = create_token(JobStore(f"sqlite:///{data / 'jobs.sqlite'}"), "studio").secret
    config = fast_config(data, tls_cert=str(cert), tls_key=str(key))
    with BackgroundServer(config) as server:
        assert server.http_url.startswith("https://")
        with Client(f"grpcs://localhost:{server.grpc_port}", token, ca_file=str(cert)) as client:
            assert list(client.list()) == []
        with Client(f"localhost:{server.grpc_port}", token, timeout_s=3) as plaintext:  # no TLS: no service
            with pytest.raises(ApiError) as err:
                list(plaintext.list())
            assert err.value.status == "UNAVAILABLE"
        with httpx.Client(
            base_url=f"https://localhost:{server.http_port}", verify=ssl.create_default_context(cafile=str(cert))
        ) as http:
            assert http.get("/v1/jobs", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"https://localhost:{server.http_port}/healthz")  # an unknown CA is not trusted


def test_active_jobs_per_tenant_are_limited(tmp_path):
    with (
        BackgroundServer(fast_config(tmp_path / "data", max_active_jobs_per_tenant=2)) as server,
        Client(server.grpc_target) as client,
    ):
        jobs = [
            client.submit(write_test_glb(tmp_path / f"{i}.glb", seed=60 + i), preset="tiny", steps=100_000)
            for i in range(2)
        ]
        with pytest.raises(ApiError) as err:
            client.submit(write_test_glb(tmp_path / "third.glb", seed=70), preset="tiny")
        assert err.value.status == "RESOURCE_EXHAUSTED" and err.value.reason == "TOO_MANY_ACTIVE_JOBS"
        client.cancel(jobs[0].id)
        third = client.submit(write_test_glb(tmp_path / "third.glb", seed=70), preset="tiny", steps=100_000)
        assert third.state == pb.QUEUED
        with httpx.Client(base_url=server.http_url) as http:
            r = http.post("/v1/jobs", params={"filename": "x.glb"}, content=b"glTF")
            assert r.status_code == 429 and r.json()["code"] == "TOO_MANY_ACTIVE_JOBS"
        for job in (jobs[1], third):
            client.cancel(job.id)
