"""Per-tenant rate limits through both faces of real servers on loopback: a burst over the limit is refused (HTTP
429 problem+json with Retry-After, gRPC RESOURCE_EXHAUSTED with google.rpc.RetryInfo), another tenant is not
affected, the bucket refills, refusals are counted; with Redis the buckets are shared by the replicas."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from nbvh.client import ApiError, Client
from nbvh.server.app import BackgroundServer, Endpoints
from nbvh.server.auth import create_token
from nbvh.server.config import ServerConfig
from nbvh.server.rate_limit import Bucket, LocalBuckets, buckets_of
from nbvh.server.store.jobs import JobStore
from tests.support.backends import RedisServer
from tests.support.service import fast_config


def tokens(database_url: str, *tenants: str) -> list[str]:
    store = JobStore(database_url)
    try:
        return [create_token(store, tenant).secret for tenant in tenants]
    finally:
        store.close()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def samples(endpoints: Endpoints) -> dict[str, float]:
    text = httpx.get(f"{endpoints.http_url}/metrics", timeout=10).text
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            labels = ",".join(f"{k}={v}" for k, v in sorted(s.labels.items()))
            out[f"{s.name}{{{labels}}}"] = s.value
    return out


def test_buckets_refill_at_their_rate_up_to_their_size():
    bucket = Bucket("requests", rate_per_s=2.0, burst=3.0, what="2 calls per second")
    local = LocalBuckets()
    assert [local.take("t", bucket, now=100.0) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert local.take("t", bucket, now=100.0) == pytest.approx(0.5)  # one token back in half a second
    assert local.take("t", bucket, now=100.25) == pytest.approx(0.25)  # half a token back; refusals take none
    assert local.take("t", bucket, now=100.5) == 0.0
    assert local.take("other", bucket, now=100.5) == 0.0  # per key
    assert [local.take("t", bucket, now=200.0) for _ in range(4)][-1] > 0  # refilled to 3, never more
    calls, submissions = buckets_of(ServerConfig(rate_limit_requests_per_s=2.5, rate_limit_submissions_per_min=6))
    assert (calls.burst, submissions.burst, submissions.rate_per_s) == (3.0, 6.0, 0.1)  # 0: one second's / minute's
    assert not buckets_of(ServerConfig())[0].enabled  # off by default


def test_buckets_are_per_token_unless_the_scope_is_the_tenant():
    import asyncio

    from nbvh.server.core import ServiceError
    from nbvh.server.metrics import ServiceMetrics
    from nbvh.server.rate_limit import RateLimiter

    async def refused(limiter: RateLimiter, token: str) -> bool:
        try:
            await limiter.admit("acme", "rest", token=token)
        except ServiceError:
            return True
        return False

    async def drive(scope: str) -> list[bool]:
        config = ServerConfig(rate_limit_requests_per_s=0.01, rate_limit_requests_burst=2, rate_limit_scope=scope)
        limiter = RateLimiter(config, ServiceMetrics())
        return [await refused(limiter, token) for token in ("a" * 16, "a" * 16, "a" * 16, "b" * 16)]

    assert asyncio.run(drive("token")) == [False, False, True, False]  # token b: a full bucket of its own
    assert asyncio.run(drive("tenant")) == [False, False, True, True]  # one bucket for all of acme's tokens
    with pytest.raises(ValueError, match="rate_limit_scope"):
        RateLimiter(ServerConfig(rate_limit_scope="address"), ServiceMetrics())


@pytest.mark.slow
def test_a_burst_is_refused_over_rest_and_grpc_and_the_bucket_refills(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    config = fast_config(data, rate_limit_requests_per_s=0.5, rate_limit_requests_burst=4)
    noisy, quiet, noisy_other = tokens(config.database, "noisy", "quiet", "noisy")
    with BackgroundServer(config) as server, httpx.Client(base_url=server.http_url, timeout=30) as http:
        answers = [http.get("/v1/jobs", headers=bearer(noisy)) for _ in range(6)]
        assert [r.status_code for r in answers[:4]] == [200] * 4
        refused = answers[4]
        assert refused.status_code == 429
        assert refused.headers["content-type"] == "application/problem+json"
        assert refused.json()["code"] == "TOO_MANY_REQUESTS" and refused.json()["status"] == 429
        assert int(refused.headers["Retry-After"]) >= 1
        assert http.get("/v1/jobs", headers=bearer(quiet)).status_code == 200  # another tenant: its own bucket
        assert http.get("/v1/jobs", headers=bearer(noisy_other)).status_code == 200  # another token: its own too
        assert "token " in refused.json()["detail"] and "noisy" not in refused.json()["detail"]
        assert http.get("/healthz").status_code == 200 and http.get("/metrics").status_code == 200  # never limited

        # gRPC draws on the same bucket; the refusal says when to come back.
        with Client(server.grpc_target, noisy) as client, pytest.raises(ApiError) as err:
            client.get("0" * 23)
        assert err.value.status == "RESOURCE_EXHAUSTED" and err.value.reason == "TOO_MANY_REQUESTS"
        assert 0 < err.value.retry_after_s <= 2.05  # one every 2 s: a token is back within 2 s

        time.sleep(float(refused.headers["Retry-After"]))  # the bucket refills: a call passes again
        assert http.get("/v1/jobs", headers=bearer(noisy)).status_code == 200
        with Client(server.grpc_target, noisy) as client:
            with pytest.raises(ApiError) as err:  # one token came back, and that call took it
                client.get("0" * 23)
            assert err.value.reason == "TOO_MANY_REQUESTS"
            time.sleep(err.value.retry_after_s)  # as RetryInfo says
            with pytest.raises(ApiError) as err:
                client.get("0" * 23)
            assert err.value.reason == "JOB_NOT_FOUND"  # admitted: the call itself answered

        counted = samples(server)
        assert counted["nbvh_rate_limited_total{limit=requests,surface=rest}"] >= 2
        assert counted["nbvh_rate_limited_total{limit=requests,surface=grpc}"] == 2
        assert counted["nbvh_requests_total{code=429,method=GET /v1/jobs,surface=rest}"] >= 2
        assert counted["nbvh_requests_total{code=RESOURCE_EXHAUSTED,method=GetJob,surface=grpc}"] == 2


@pytest.mark.slow
def test_submissions_have_a_limit_of_their_own_and_the_client_waits_it_out(tmp_path, test_glb):
    data = tmp_path / "data"
    data.mkdir()
    config = fast_config(data, rate_limit_submissions_per_min=30, rate_limit_submissions_burst=1)
    studio, other = tokens(config.database, "studio", "other")
    spec = {"spec": '{"dry_run": true, "preset": "tiny"}', "filename": "parts.glb"}
    with BackgroundServer(config) as server, httpx.Client(base_url=server.http_url, timeout=60) as http:
        first = http.post("/v1/jobs", params=spec, content=test_glb.read_bytes(), headers=bearer(studio))
        assert first.status_code == 201
        received = samples(server)["nbvh_upload_bytes_total{}"]
        second = http.post("/v1/jobs", params=spec, content=test_glb.read_bytes(), headers=bearer(studio))
        assert second.status_code == 429 and second.json()["code"] == "TOO_MANY_SUBMISSIONS"
        assert 1 <= int(second.headers["Retry-After"]) <= 2  # 30 a minute: one every 2 s
        assert samples(server)["nbvh_upload_bytes_total{}"] == received  # refused before the upload was read
        assert http.get("/v1/jobs", headers=bearer(studio)).status_code == 200  # other calls are not submissions
        assert http.post("/v1/jobs", params=spec, content=test_glb.read_bytes(), headers=bearer(other)).is_success

        # The SDK sends a refused submission again after the server's delay (the same request id: one job).
        with Client(server.grpc_target, studio) as client:
            started = time.monotonic()
            job = client.submit(test_glb, preset="tiny", dry_run=True)
            assert time.monotonic() - started < 8 and job.id
            with pytest.raises(ApiError) as err:
                client.submit(test_glb, preset="tiny", dry_run=True, retries=0)
            assert err.value.reason == "TOO_MANY_SUBMISSIONS" and 0 < err.value.retry_after_s <= 2.05
            waited = time.monotonic()
            again = client.submit(test_glb, preset="tiny", dry_run=True)
            assert time.monotonic() - waited >= 0.8 * err.value.retry_after_s - 0.1 and again.id != job.id
        counted = samples(server)
        assert counted["nbvh_rate_limited_total{limit=submissions,surface=rest}"] == 1
        assert counted["nbvh_rate_limited_total{limit=submissions,surface=grpc}"] >= 2


@pytest.mark.slow
def test_replicas_share_the_buckets_through_redis_and_limit_alone_while_it_is_away(tmp_path, redis_binary):
    redis = RedisServer(tmp_path / "redis", redis_binary).start()
    database = f"sqlite:///{tmp_path / 'jobs.sqlite'}"
    (token,) = tokens(database, "studio")

    def replica(name: str) -> ServerConfig:
        folder = Path(tmp_path / name)
        folder.mkdir()
        return fast_config(
            folder,
            database_url=database,
            broker_url=redis.url,
            blob_url="",
            rate_limit_requests_per_s=0.5,
            rate_limit_requests_burst=4,
        )

    try:
        with BackgroundServer(replica("a")) as a, BackgroundServer(replica("b")) as b:
            codes = [httpx.get(f"{s.http_url}/v1/jobs", headers=bearer(token), timeout=30) for s in (a, b, a, b, a, b)]
            assert [r.status_code for r in codes] == [200, 200, 200, 200, 429, 429]  # 4 in all, not 4 each
            assert 1 <= int(codes[4].headers["Retry-After"]) <= 2

            redis.stop()  # the API keeps answering; each replica limits on its own meanwhile
            alone = [httpx.get(f"{a.http_url}/v1/jobs", headers=bearer(token), timeout=30) for _ in range(5)]
            assert [r.status_code for r in alone] == [200, 200, 200, 200, 429]
            assert samples(a)["nbvh_rate_limit_fallbacks_total{}"] >= 1
    finally:
        redis.stop()
