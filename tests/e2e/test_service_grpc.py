"""End to end over gRPC on loopback: a real server, real worker processes, a tiny preset."""

from __future__ import annotations

import json
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from nbvh.client import ApiError, AsyncClient, Client
from nbvh.client.query import NeuralBVH
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import report_view_names
from nbvh.worker.assets import load_asset
from nbvh.worker.oracle import EmbreeOracle
from tests.support.assets import write_test_glb
from tests.support.service import TINY_SPEC, fast_config

pytestmark = pytest.mark.slow


@pytest.fixture
def report_server(tmp_path):
    """The in-process server, its jobs rendering one report view each."""
    from nbvh.server.app import BackgroundServer

    with BackgroundServer(fast_config(tmp_path / "data", report_views=1)) as endpoints:
        yield endpoints


def test_submit_watch_download_query(report_server, test_glb, tmp_path):
    server = report_server
    with Client(server.grpc_target) as client:
        uploads = []
        job = client.submit(
            test_glb,
            **TINY_SPEC,
            name="parts",
            labels={"shot": "sq010"},
            on_upload=lambda sent, total: uploads.append((sent, total)),
        )
        assert job.state == pb.QUEUED and not job.done and job.name == f"jobs/{job.id}"
        assert uploads[-1] == (test_glb.stat().st_size, test_glb.stat().st_size)
        events = list(client.watch(job.id))
        seqs = [e.sequence for e in events]
        assert seqs == list(range(1, len(seqs) + 1))
        kinds = [e.type for e in events]
        assert kinds[0] == pb.EVENT_QUEUED and kinds[-1] == pb.EVENT_DONE
        stages = [e.stage for e in events if e.type == pb.EVENT_STAGE]
        for stage in (
            pb.STAGE_IMPORTING,
            pb.STAGE_BUILDING_BVH,
            pb.STAGE_TRAINING,
            pb.STAGE_EXPORTING,
            pb.STAGE_EVALUATING,
        ):
            assert stage in stages
        progress = [e.progress for e in events if e.type == pb.EVENT_PROGRESS]
        assert progress and progress[-1].step == progress[-1].total_steps == TINY_SPEC["steps"]
        assert set(progress[-1].losses) == {"visibility", "depth", "normal", "albedo"}
        assert progress[-1].nodes > 1

        job = client.get(job.id)
        assert job.state == pb.SUCCEEDED and job.done and job.attempts == 1
        assert job.bundle.size > 0 and job.bundle.ratio > 0 and job.bundle.hit_agreement > 0.8
        bundle = client.download(job.id, tmp_path / "parts.nbvh")
        assert bundle.stat().st_size == job.bundle.size

        # The bundle answers ray queries that agree with Embree on the original asset.
        runtime = NeuralBVH.open(bundle)
        scene = load_asset(test_glb).scene
        lo, hi = scene.bounds()
        rng = np.random.default_rng(1)
        origins = np.tile((lo + hi) / 2 + np.array([0, 0, 3.0 * np.linalg.norm(hi - lo)]), (4096, 1))
        targets = rng.uniform(lo, hi, (4096, 3))
        dirs = targets - origins
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        got = runtime.closest_hit(origins.astype(np.float32), dirs.astype(np.float32)).hit
        want = EmbreeOracle(scene).closest_hit(origins, dirs).hit
        assert np.mean(got == want) > 0.9

        report = client.report(job.id)
        assert '"ratio"' in report.metrics_json
        names = [i.name for i in report.images]
        assert names == ["preview.png", *report_view_names(1)], names
        assert all(i.data[:4] == b"\x89PNG" for i in report.images)
        # The report view: the bundle and the original decimated to its bytes, scored on the same framed view.
        views = json.loads(report.metrics_json)["report_views"]
        assert (
            views["views"] == 1 and views["framing"]["resolutions"] == ["480x270"] and views["decimation"]["triangles"]
        )
        assert views["decimation"]["runtime_bytes"] <= views["sizes"]["bundle_bytes"]
        assert 0 < views["mean"]["nbvh"]["flip"] < 1 and 0 <= views["mean"]["decimated"]["flip"] < 1

        listed = list(client.list(filter="label.shot=sq010 state=SUCCEEDED"))
        assert [j.id for j in listed] == [job.id]
        assert list(client.list(filter="label.shot=other")) == []


def test_identical_submission_returns_the_bundle_at_once(server, test_glb, tmp_path):
    with Client(server.grpc_target) as client:
        first = client.wait(client.submit(test_glb, **TINY_SPEC).id)
        again = client.submit(test_glb, **TINY_SPEC, name="another name", labels={"k": "v"})
        assert again.state == pb.SUCCEEDED and again.cached and again.done
        assert again.bundle.sha256 == first.bundle.sha256 and again.id != first.id
        assert [e.type for e in client.watch(again.id)] == [pb.EVENT_DONE]
        # after_sequence is a uint64: past the store's signed 64-bit sequences there is nothing (not an overflow).
        assert list(client.watch(again.id, after_sequence=2**64 - 1)) == []
        assert client.download(again.id, tmp_path / "b.nbvh").stat().st_size == first.bundle.size
        other = client.submit(test_glb, preset="tiny", steps=TINY_SPEC["steps"] + 1)
        assert not other.cached and other.state == pb.QUEUED  # a different spec trains again
        client.cancel(other.id)


def test_identical_submissions_in_flight_train_once(server, tmp_path):
    asset = write_test_glb(tmp_path / "twice.glb", seed=71)
    with Client(server.grpc_target) as client:
        leader = client.submit(asset, **TINY_SPEC)
        follower = client.submit(asset, **TINY_SPEC, name="the same prop, another shot")
        assert follower.follows == leader.id and follower.state == pb.QUEUED and leader.id in follower.message
        done = client.wait(follower.id, timeout_s=300)
        trained = client.get(leader.id)
        assert trained.state == pb.SUCCEEDED and not trained.cached and trained.attempts == 1
        assert done.state == pb.SUCCEEDED and done.cached and done.attempts == 0  # never ran a worker
        assert done.bundle.sha256 == trained.bundle.sha256 and done.spec.display_name == "the same prop, another shot"
        assert [e.type for e in client.watch(follower.id)] == [pb.EVENT_QUEUED, pb.EVENT_DONE]
        assert client.report(follower.id).metrics_json == client.report(leader.id).metrics_json


def test_when_the_leader_ends_without_a_bundle_its_oldest_follower_trains(server, tmp_path):
    asset = write_test_glb(tmp_path / "shared.glb", seed=72)
    long = dict(preset="tiny", steps=100_000)

    def until(predicate, what: str, timeout: float = 60.0) -> pb.Job:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (found := predicate()) is not None:
                return found
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}")

    with Client(server.grpc_target) as client:
        leader = client.submit(asset, **long)
        second, third = client.submit(asset, **long), client.submit(asset, **long)
        assert second.follows == third.follows == leader.id
        client.cancel(leader.id)
        running = until(lambda: j if (j := client.get(second.id)).state == pb.RUNNING else None, "the follower to run")
        assert running.follows == "" and running.attempts == 1
        assert (
            until(
                lambda: j if (j := client.get(third.id)).follows == second.id else None,
                "the last follower to follow the new leader",
            ).state
            == pb.QUEUED
        )
        client.delete(second.id)  # deleted, not just failed: the last one trains itself too
        until(lambda: j if (j := client.get(third.id)).state == pb.RUNNING else None, "the last follower to run")
        client.cancel(third.id)


def test_cancel_mid_training(server, tmp_path):
    asset = write_test_glb(tmp_path / "long.glb", seed=7)
    with Client(server.grpc_target) as client:
        job = client.submit(asset, preset="tiny", steps=100_000)
        # Bounded: once (a loaded 2-core run) no progress arrived and the test held its 100k-step job for 20 min.
        for event in client.watch(job.id, timeout_s=180):
            if event.type == pb.EVENT_PROGRESS:
                break
        started = time.monotonic()
        with pytest.raises(ApiError) as err:  # a bounded wait gives up, saying so
            client.wait(job.id, timeout_s=1.0)
        assert err.value.status == "DEADLINE_EXCEEDED" and time.monotonic() - started < 10
        cancelled = client.cancel(job.id)
        assert cancelled.state == pb.CANCELLED and cancelled.done
        assert cancelled.error.code == "CANCELLED"
        assert [e.type for e in client.watch(job.id)][-1] == pb.EVENT_CANCELLED
        with pytest.raises(ApiError) as err:
            client.download(job.id, tmp_path / "x.nbvh")
        assert err.value.status == "FAILED_PRECONDITION" and err.value.reason == "BUNDLE_NOT_READY"
        with pytest.raises(ApiError) as err:
            client.cancel(job.id)
        assert err.value.reason == "JOB_ENDED"
        # The slot is free again: the next job runs.
        assert client.wait(client.submit(asset, **TINY_SPEC).id).state == pb.SUCCEEDED


def test_resumable_download(server, test_glb, tmp_path):
    with Client(server.grpc_target) as client:
        job = client.wait(client.submit(test_glb, **TINY_SPEC).id)
        whole = client.download(job.id, tmp_path / "whole.nbvh").read_bytes()
        part = tmp_path / "resumed.nbvh.part"
        part.write_bytes(whole[:1000])
        assert client.download(job.id, tmp_path / "resumed.nbvh").read_bytes() == whole
        part.write_bytes(b"x" * 1000)  # a corrupt partial file is caught by the checksum
        with pytest.raises(ApiError) as err:
            client.download(job.id, tmp_path / "resumed.nbvh")
        assert err.value.status == "DATA_LOSS" and not part.exists()
        chunks = list(grpc_stub(server).DownloadBundle(pb.DownloadBundleRequest(id=job.id, offset=len(whole) - 10)))
        assert chunks[0].offset == len(whole) - 10 and b"".join(c.data for c in chunks) == whole[-10:]
        assert chunks[0].sha256 == job.bundle.sha256 and chunks[0].total_size == len(whole)


def grpc_stub(endpoints):
    from nbvh.proto.nbvh.v1 import service_pb2_grpc

    return service_pb2_grpc.CompressionServiceStub(grpc.insecure_channel(endpoints.grpc_target))


def test_invalid_requests_carry_details(server, test_glb):
    with Client(server.grpc_target) as client:
        with pytest.raises(ApiError) as err:
            client.submit(test_glb, preset="huge")
        assert err.value.status == "INVALID_ARGUMENT" and err.value.reason == "INVALID_SPEC"
        assert err.value.field_violations[0][0] == "spec.preset" and "tiny" in err.value.message
        with pytest.raises(ApiError) as err:
            client.get("does-not-exist")
        assert err.value.status == "NOT_FOUND"
        with pytest.raises(ApiError) as err:
            list(client.list(filter="colour=red"))
        assert err.value.reason == "BAD_FILTER"
    stub = grpc_stub(server)
    header = pb.UploadHeader(filename="parts.glb", size=test_glb.stat().st_size + 5)
    data = test_glb.read_bytes()
    with pytest.raises(grpc.RpcError) as err:
        stub.CreateJob(iter([pb.CreateJobRequest(header=header), pb.CreateJobRequest(chunk=data)]))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "announced" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stub.CreateJob(iter([pb.CreateJobRequest(chunk=data)]))
    assert "UploadHeader" in err.value.details()
    header = pb.UploadHeader(filename="parts.glb", sha256="0" * 64)
    with pytest.raises(grpc.RpcError) as err:
        stub.CreateJob(iter([pb.CreateJobRequest(header=header), pb.CreateJobRequest(chunk=data)]))
    assert "sha256" in err.value.details()


def test_a_repeated_request_id_returns_the_first_job(server, tmp_path):
    """A retried submit (same request id, same bytes and spec) answers the first job; reusing the id for
    something else is refused; two submits with one id racing each other make one job."""
    from concurrent.futures import ThreadPoolExecutor

    asset = write_test_glb(tmp_path / "retry.glb", seed=41)
    other = write_test_glb(tmp_path / "other.glb", seed=42)
    long = dict(preset="tiny", steps=100_000)
    with Client(server.grpc_target) as client:
        first = client.submit(asset, request_id="shot-0420:take-3", **long)
        again = client.submit(asset, request_id="shot-0420:take-3", **long)
        assert again.id == first.id and again.request_id == "shot-0420:take-3"
        assert [j.id for j in client.list()].count(first.id) == 1
        for changed, what in ((dict(asset=other), "asset bytes"), (dict(steps=99_999), "spec")):
            with pytest.raises(ApiError) as err:
                client.submit(
                    changed.get("asset", asset),
                    request_id="shot-0420:take-3",
                    **{**long, **{k: v for k, v in changed.items() if k != "asset"}},
                )
            assert (err.value.status, err.value.reason) == ("ALREADY_EXISTS", "REQUEST_ID_REUSED")
            assert first.id in err.value.message and what in err.value.message
        with pytest.raises(ApiError) as err:
            client.submit(asset, request_id="no spaces allowed", **long)
        assert err.value.reason == "BAD_REQUEST_ID" and err.value.field_violations[0][0] == "header.request_id"
        with ThreadPoolExecutor(4) as pool:
            raced = list(pool.map(lambda _: client.submit(other, request_id="race-1", **long).id, range(4)))
        assert len(set(raced)) == 1
        before = {j.id for j in client.list()}
        assert client.submit(asset, **long).id not in before  # no request id given: a new one each time
        for job in client.list():
            if not job.done:
                client.cancel(job.id)
        client.delete(first.id)  # a deleted job frees its request id
        reborn = client.submit(asset, request_id="shot-0420:take-3", **long)
        assert reborn.id != first.id
        client.cancel(reborn.id)


def test_submit_retries_until_the_server_answers(tmp_path):
    """A submit sent while the server is not up yet (a restart, a rollout) is sent again with its request id."""
    import socket
    import threading

    from nbvh.server.app import BackgroundServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    asset = write_test_glb(tmp_path / "early.glb", seed=61)
    result: dict = {}

    def submit() -> None:
        with Client(f"127.0.0.1:{port}") as client:
            try:
                result["job"] = client.submit(asset, preset="tiny", steps=100_000, retries=4)
            except ApiError as exc:
                result["error"] = exc

    sender = threading.Thread(target=submit)
    sender.start()
    time.sleep(0.3)  # the first attempt has failed by now
    with BackgroundServer(fast_config(tmp_path / "data", grpc_port=port, http_port=-1)) as server:
        sender.join(timeout=60)
        assert "error" not in result, result.get("error")
        with Client(server.grpc_target) as client:
            assert [j.id for j in client.list()] == [result["job"].id]
            client.cancel(result["job"].id)
    with Client(f"127.0.0.1:{port}") as client:  # nobody there at all: UNAVAILABLE once the retries are spent
        with pytest.raises(ApiError) as err:
            client.submit(asset, retries=1)
        assert err.value.status == "UNAVAILABLE"


def test_health_and_reflection(server):
    channel = grpc.insecure_channel(server.grpc_target)
    health = health_pb2_grpc.HealthStub(channel)
    for name in ("", "nbvh.v1.CompressionService"):
        assert (
            health.Check(health_pb2.HealthCheckRequest(service=name)).status == health_pb2.HealthCheckResponse.SERVING
        )
    reflect = reflection_pb2_grpc.ServerReflectionStub(channel)
    reply = next(reflect.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
    names = {s.name for s in reply.list_services_response.service}
    assert {"nbvh.v1.CompressionService", "grpc.health.v1.Health"} <= names


def test_async_client(server, tmp_path):
    import asyncio

    asset = write_test_glb(tmp_path / "async.glb", seed=3)

    async def main():
        async with AsyncClient(server.grpc_target) as client:
            job = await client.submit(asset, **TINY_SPEC)
            types = [e.type async for e in client.watch(job.id, timeout_s=300)]
            assert types[-1] == pb.EVENT_DONE
            done = await client.get(job.id)
            path = await client.download(job.id, tmp_path / "async.nbvh")
            assert path.stat().st_size == done.bundle.size
            (tmp_path / "stale.nbvh.part").write_bytes(b"x" * (done.bundle.size + 10))  # longer than the bundle
            assert (await client.download(job.id, tmp_path / "stale.nbvh")).read_bytes() == path.read_bytes()
            listed = [j.id async for j in client.list()]
            assert listed[0] == job.id

    asyncio.run(main())


def test_a_server_on_a_relative_data_dir_runs_its_jobs(tmp_path, monkeypatch, test_glb):
    """The demo's layout (``nbvh-server demo --out out/demo``): the job process changes into its folder, so the
    job folder and the upload must not be relative paths."""
    from pathlib import Path

    from nbvh.server.app import BackgroundServer

    monkeypatch.chdir(tmp_path)
    with BackgroundServer(fast_config(Path("data"))) as server, Client(server.grpc_target) as client:
        done = client.wait(client.submit(test_glb, **TINY_SPEC).id, timeout_s=300)
        assert done.state == pb.SUCCEEDED, (done.error.code, done.error.message)
