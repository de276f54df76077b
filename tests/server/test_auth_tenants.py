"""Bearer tokens and tenant isolation, through both faces of a real server."""

from __future__ import annotations

import subprocess
import sys

import grpc
import httpx
import pytest

from nbvh.client import ApiError, Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer, ConfigurationError, check_bind
from nbvh.server.auth import Authenticator, create_token, hash_token
from nbvh.server.store.jobs import JobStore
from tests.support.service import TINY_SPEC, fast_config

pytestmark = pytest.mark.slow


def make_token(data_dir, tenant: str) -> str:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "nbvh.server.cli",
            "token",
            "create",
            "--tenant",
            tenant,
            "-q",
            "--data-dir",
            str(data_dir),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    return result.stdout.strip()


def test_tenants_see_only_their_jobs(tmp_path, test_glb):
    data = tmp_path / "data"
    token_a, token_b = make_token(data, "studio-a"), make_token(data, "studio-b")
    assert token_a.startswith("nbvh_") and token_a != token_b
    with BackgroundServer(fast_config(data)) as server:
        with Client(server.grpc_target, token_a) as a, Client(server.grpc_target, token_b) as b:
            job = a.wait(a.submit(test_glb, **TINY_SPEC).id)
            assert job.state == pb.SUCCEEDED and job.tenant == "studio-a"
            for call in (
                lambda: b.get(job.id),
                lambda: list(b.watch(job.id)),
                lambda: b.cancel(job.id),
                lambda: b.delete(job.id),
                lambda: b.download(job.id, tmp_path / "stolen.nbvh"),
                lambda: b.report(job.id),
            ):
                with pytest.raises(ApiError) as err:
                    call()
                assert err.value.status == "NOT_FOUND"
            assert list(b.list()) == []
            # Same bytes, same spec, other tenant: trained again, never served from A's cache.
            other = b.submit(test_glb, **TINY_SPEC)
            assert not other.cached
            b.cancel(other.id)
            assert a.get(job.id).state == pb.SUCCEEDED  # B's attempts changed nothing
        with httpx.Client(base_url=server.http_url) as http:
            assert http.get(f"/v1/jobs/{job.id}", headers={"Authorization": f"Bearer {token_b}"}).status_code == 404
            assert (
                http.get(f"/v1/jobs/{job.id}/bundle", headers={"Authorization": f"Bearer {token_a}"}).status_code == 200
            )


def test_requests_without_a_valid_token_are_refused(tmp_path, test_glb):
    data = tmp_path / "data"
    token = make_token(data, "studio-a")
    with BackgroundServer(fast_config(data)) as server:
        for bad in (None, "nbvh_forged", f"{token}x"):
            with Client(server.grpc_target, bad or "") as client:
                with pytest.raises(ApiError) as err:
                    list(client.list())
                assert err.value.status == "UNAUTHENTICATED"
                with pytest.raises(ApiError) as err:
                    client.submit(test_glb, **TINY_SPEC)
                assert err.value.status == "UNAUTHENTICATED"
        with httpx.Client(base_url=server.http_url) as http:
            r = http.get("/v1/jobs")
            assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
            assert r.json()["code"] == "UNAUTHENTICATED"
            assert http.get("/v1/jobs", headers={"Authorization": "Basic abc"}).status_code == 401
            assert http.get("/v1/jobs", headers={"Authorization": f"Bearer {token}"}).status_code == 200
            assert http.get("/healthz").status_code == 200  # probes need no token
        # Revoking takes effect at once.
        store = JobStore(fast_config(data).database)
        token_id = store.tokens()[0].id
        assert store.revoke_token(token_id)
        with Client(server.grpc_target, token) as client, pytest.raises(ApiError) as err:
            list(client.list())
        assert err.value.status == "UNAUTHENTICATED"


def test_tokens_are_stored_hashed_and_open_mode_is_loopback_only(tmp_path):
    config = fast_config(tmp_path / "data", host="0.0.0.0")
    (tmp_path / "data").mkdir()
    store = JobStore(config.database)
    auth = Authenticator(store)
    assert auth.open_mode() and auth.tenant_for(None) == "default"
    with pytest.raises(ConfigurationError, match="without API tokens"):
        check_bind(config, auth)
    token = create_token(store, "studio-a", "ci")
    raw = b"".join(p.read_bytes() for p in (tmp_path / "data").glob("jobs.sqlite*"))  # WAL: the -wal file too
    assert token.secret.encode() not in raw and hash_token(token.secret).encode() in raw
    check_bind(config, auth)  # tokens exist: binding every interface is allowed
    assert not auth.open_mode() and auth.tenant_for(f"Bearer {token.secret}") == "studio-a"
    with pytest.raises(ValueError):
        create_token(store, "bad tenant name!")
    assert Authenticator(JobStore(f"sqlite:///{tmp_path / 'other.sqlite'}"), require_auth=True).open_mode() is False


def test_grpc_metadata_without_bearer_scheme(tmp_path):
    data = tmp_path / "data"
    make_token(data, "studio-a")
    with BackgroundServer(fast_config(data)) as server:
        from nbvh.proto.nbvh.v1 import service_pb2_grpc

        stub = service_pb2_grpc.CompressionServiceStub(grpc.insecure_channel(server.grpc_target))
        with pytest.raises(grpc.RpcError) as err:
            stub.ListJobs(pb.ListJobsRequest(), metadata=(("authorization", "token abc"),))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED and "Bearer" in err.value.details()
