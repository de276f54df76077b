"""End to end over REST (FastAPI) on loopback, with httpx: the same service as gRPC, HTTP conventions."""

from __future__ import annotations

import hashlib
import json

import httpx
import pytest

from tests.support.assets import write_test_glb
from tests.support.service import TINY_SPEC

pytestmark = pytest.mark.slow
SPEC = json.dumps(TINY_SPEC)


def sse_events(response: httpx.Response) -> list[dict]:
    events, current = [], {}
    for line in response.iter_lines():
        if not line:
            if current:
                events.append(current)
            current = {}
            continue
        key, _, value = line.partition(": ")
        current[key] = value
    return events


def test_multipart_submit_events_range_download_report(server, test_glb, tmp_path):
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        with open(test_glb, "rb") as f:
            r = http.post(
                "/v1/jobs",
                files={"file": ("parts.glb", f, "model/gltf-binary")},
                data={"spec": json.dumps({**TINY_SPEC, "labels": {"asset": "parts"}})},
            )
        assert r.status_code == 201, r.text
        job = r.json()
        assert job["state"] == "QUEUED" and r.headers["location"] == f"/v1/jobs/{job['id']}"
        with http.stream("GET", f"/v1/jobs/{job['id']}/events") as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            events = sse_events(stream)
        assert events[0]["event"] == "queued" and events[-1]["event"] == "done"
        assert [int(e["id"]) for e in events] == list(range(1, len(events) + 1))
        assert any(e["event"] == "progress" and json.loads(e["data"])["progress"]["step"] for e in events)

        # Resume after event 3 with Last-Event-ID: only the later ones come back.
        with http.stream("GET", f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": "3"}) as stream:
            assert [int(e["id"]) for e in sse_events(stream)] == list(range(4, len(events) + 1))

        done = http.get(f"/v1/jobs/{job['id']}").json()
        assert done["state"] == "SUCCEEDED" and done["done"] is True
        size, digest = int(done["bundle"]["size"]), done["bundle"]["sha256"]
        whole = http.get(f"/v1/jobs/{job['id']}/bundle")
        assert whole.status_code == 200 and len(whole.content) == size
        assert hashlib.sha256(whole.content).hexdigest() == digest == whole.headers["x-nbvh-sha256"]
        assert whole.headers["accept-ranges"] == "bytes"
        # The downloaded bundle answers ray queries, like one fetched over gRPC.
        import numpy as np

        from nbvh.client.query import NeuralBVH

        (tmp_path / "rest.nbvh").write_bytes(whole.content)
        runtime = NeuralBVH.open(tmp_path / "rest.nbvh")
        hits = runtime.closest_hit(
            np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 5.0]], np.float32),
            np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], np.float32),
        )
        assert hits.hit[0] and not hits.hit[1]  # straight at the sphere, and away from everything
        part = http.get(f"/v1/jobs/{job['id']}/bundle", headers={"Range": "bytes=100-199"})
        assert part.status_code == 206 and part.content == whole.content[100:200]
        assert part.headers["content-range"] == f"bytes 100-199/{size}"
        tail = http.get(f"/v1/jobs/{job['id']}/bundle", headers={"Range": "bytes=-16"})
        assert tail.content == whole.content[-16:]
        bad = http.get(f"/v1/jobs/{job['id']}/bundle", headers={"Range": f"bytes={size + 5}-"})
        assert bad.status_code == 416 and bad.headers["content-type"] == "application/problem+json"

        unsigned = http.get(f"/v1/jobs/{job['id']}/bundle:url")
        assert unsigned.status_code == 409 and unsigned.json()["code"] == "PRESIGN_UNAVAILABLE"  # local disk
        report = http.get(f"/v1/jobs/{job['id']}/report").json()
        assert report["metrics"]["cut_nodes"] == int(done["bundle"]["cut_nodes"])
        image = http.get(report["images"][0]["url"])
        assert image.status_code == 200 and image.headers["content-type"] == "image/png"

        listed = http.get("/v1/jobs", params={"filter": "label.asset=parts"}).json()
        assert [j["id"] for j in listed["jobs"]] == [job["id"]]


def test_raw_body_upload_cancel_delete(server, tmp_path):
    asset = write_test_glb(tmp_path / "raw.glb", seed=11)
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        r = http.post(
            "/v1/jobs",
            params={"filename": "raw.glb", "spec": json.dumps({"preset": "tiny", "steps": 100000})},
            content=asset.read_bytes(),
            headers={"content-type": "application/octet-stream"},
        )
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        with http.stream("GET", f"/v1/jobs/{job_id}/events") as stream:
            for line in stream.iter_lines():
                if line == "event: progress":
                    break
        cancelled = http.post(f"/v1/jobs/{job_id}:cancel").json()
        assert cancelled["state"] == "CANCELLED"
        again = http.post(f"/v1/jobs/{job_id}:cancel")
        assert again.status_code == 409 and again.json()["code"] == "JOB_ENDED"
        assert http.delete(f"/v1/jobs/{job_id}").status_code == 200
        gone = http.get(f"/v1/jobs/{job_id}")
        assert gone.status_code == 404 and gone.headers["content-type"] == "application/problem+json"


def test_problem_json_for_bad_requests(server, test_glb):
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        r = http.post(
            "/v1/jobs", params={"filename": "parts.glb", "spec": '{"lods": 99}'}, content=test_glb.read_bytes()
        )
        problem = r.json()
        assert r.status_code == 400 and r.headers["content-type"] == "application/problem+json"
        assert problem["code"] == "INVALID_SPEC" and problem["invalid_params"][0]["name"] == "spec.lods"
        r = http.post("/v1/jobs", params={"filename": "parts.glb", "spec": "{not json"}, content=b"x")
        assert r.status_code == 400 and r.json()["code"] == "INVALID_SPEC"
        r = http.post("/v1/jobs", params={"filename": "../parts.glb"}, content=test_glb.read_bytes())
        assert r.status_code == 400 and r.json()["code"] == "BAD_FILENAME"
        r = http.get("/v1/jobs", params={"page_token": "garbage"})
        assert r.status_code == 400 and r.json()["code"] == "BAD_PAGE_TOKEN"


def test_openapi_health_ready_metrics(server, test_glb):
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        spec = http.get("/openapi.json").json()
        assert {
            "/v1/jobs",
            "/v1/jobs/{job_id}",
            "/v1/jobs/{job_id}/events",
            "/v1/jobs/{job_id}:cancel",
            "/v1/jobs/{job_id}/bundle",
            "/v1/jobs/{job_id}/report",
        } <= set(spec["paths"])
        assert http.get("/healthz").json() == {"status": "ok"}
        assert http.get("/readyz").status_code == 200
        http.post(
            "/v1/jobs", params={"filename": "parts.glb", "spec": '{"preset": "nope"}'}, content=test_glb.read_bytes()
        )
        metrics = http.get("/metrics").text
        assert 'nbvh_uploads_rejected_total{code="INVALID_SPEC"} 1.0' in metrics
        assert 'nbvh_requests_total{code="400",method="POST /v1/jobs",surface="rest"} 1.0' in metrics
        assert 'nbvh_requests_total{code="200",method="GET /healthz",surface="rest"} 1.0' in metrics
        assert "nbvh_submit_to_start_seconds_bucket" in metrics


def test_list_paging(server, tmp_path):
    from nbvh.client import Client

    with Client(server.grpc_target) as client:
        ids = []
        for seed in range(5):
            job = client.submit(write_test_glb(tmp_path / f"p{seed}.glb", seed=100 + seed), preset="tiny", steps=100000)
            ids.append(job.id)
        with httpx.Client(base_url=server.http_url, timeout=60) as http:
            seen, token = [], ""
            while True:
                page = http.get("/v1/jobs", params={"page_size": 2, "page_token": token}).json()
                assert len(page["jobs"]) <= 2
                seen += [j["id"] for j in page["jobs"]]
                token = page.get("next_page_token", "")
                if not token:
                    break
        assert seen == ids[::-1]
        queued = [j.id for j in client.list(filter="state=QUEUED")]
        assert set(queued) <= set(ids) and len(queued) >= 4
        for job_id in ids:
            client.cancel(job_id)
        assert {j.state for j in client.list()} == {5}  # CANCELLED
        metrics = httpx.get(f"{server.http_url}/metrics").text
        assert 'nbvh_jobs_finished_total{state="CANCELLED"} 5.0' in metrics


def test_idempotency_key_makes_a_retried_upload_safe(server, tmp_path):
    asset = write_test_glb(tmp_path / "key.glb", seed=51).read_bytes()
    spec = json.dumps({"preset": "tiny", "steps": 100000})
    with httpx.Client(base_url=server.http_url, timeout=60) as http:

        def post(body: bytes, key: str, multipart: bool = False) -> httpx.Response:
            headers = {"Idempotency-Key": key}
            if multipart:
                return http.post(
                    "/v1/jobs",
                    files={"file": ("key.glb", body, "model/gltf-binary")},
                    data={"spec": spec},
                    headers=headers,
                )
            return http.post("/v1/jobs", params={"filename": "key.glb", "spec": spec}, content=body, headers=headers)

        first = post(asset, "8d1f7a52-0b7e-4c55-9d0e-1f4b3f6c2a10")
        assert first.status_code == 201, first.text
        again = post(asset, "8d1f7a52-0b7e-4c55-9d0e-1f4b3f6c2a10", multipart=True)  # the same bytes, either way
        assert again.status_code == 201 and again.json()["id"] == first.json()["id"]
        assert again.headers["location"] == first.headers["location"]
        assert first.json()["request_id"] == "8d1f7a52-0b7e-4c55-9d0e-1f4b3f6c2a10"
        reused = post(asset[:-4] + b"\0\0\0\0", "8d1f7a52-0b7e-4c55-9d0e-1f4b3f6c2a10")
        assert reused.status_code == 409 and reused.json()["code"] == "REQUEST_ID_REUSED", reused.text
        bad = post(asset, "x" * 129)
        assert bad.status_code == 400 and bad.json()["code"] == "BAD_REQUEST_ID"
        assert http.post(f"/v1/jobs/{first.json()['id']}:cancel").status_code == 200
