"""Worker crashes, timeouts and retention, on an in-process server whose dispatcher the test can reach."""

from __future__ import annotations

import os
import signal
import time

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from tests.support.assets import write_test_glb
from tests.support.service import TINY_SPEC, fast_config
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow


def wait_for(predicate, timeout: float = 120.0, what: str = "condition"):
    return wait_until(predicate, timeout, what, interval=0.05)


def test_a_crashing_worker_is_retried_then_failed_and_its_neighbour_finishes(tmp_path):
    crashing_asset = write_test_glb(tmp_path / "crash.glb", seed=41)
    good_asset = write_test_glb(tmp_path / "good.glb", seed=42)
    background = BackgroundServer(fast_config(tmp_path / "data", workers=2))
    with background as server, Client(server.grpc_target) as client:
        dispatcher = background.server.core.dispatcher
        doomed = client.submit(crashing_asset, preset="tiny", steps=100_000)
        good = client.submit(good_asset, preset="tiny", steps=150)
        for attempt in (1, 2):
            run = wait_for(lambda: dispatcher._running.get(doomed.id), what=f"attempt {attempt} to start")
            wait_for(
                lambda: client.get(doomed.id).progress.step > 0 and client.get(doomed.id).attempts == attempt,  # noqa: B023  (waited for here)
                what="training to report progress",
            )
            os.kill(run.process.pid, signal.SIGKILL)  # the OOM killer, say
            wait_for(lambda: dispatcher._running.get(doomed.id) is not run, what="the crash to be noticed")  # noqa: B023
        failed = wait_for(lambda: (j := client.get(doomed.id)).done and j, what="the job to fail")
        assert failed.state == pb.FAILED and failed.error.code == "WORKER_CRASHED" and failed.attempts == 2
        assert "SIGKILL" in failed.error.message
        types = [e.type for e in client.watch(doomed.id)]
        assert types.count(pb.EVENT_RETRY) == 1 and types[-1] == pb.EVENT_FAILED
        done = client.wait(good.id)
        assert done.state == pb.SUCCEEDED and done.attempts == 1


def test_timeout_fails_the_job(tmp_path):
    asset = write_test_glb(tmp_path / "slow.glb", seed=43)
    with (
        BackgroundServer(fast_config(tmp_path / "data", job_timeout_s=3.0)) as server,
        Client(server.grpc_target) as client,
    ):
        job = client.wait(client.submit(asset, preset="tiny", steps=100_000).id)
        assert job.state == pb.FAILED and job.error.code == "TIMEOUT" and "3 s" in job.error.message


def test_retention_removes_ended_jobs_and_unreferenced_blobs(tmp_path):
    asset = write_test_glb(tmp_path / "kept.glb", seed=44)
    background = BackgroundServer(fast_config(tmp_path / "data", retention_s=3600.0))
    with background as server, Client(server.grpc_target) as client:
        core = background.server.core
        old = client.wait(client.submit(asset, **TINY_SPEC).id)
        cached = client.submit(asset, **TINY_SPEC)  # shares the bundle blob
        assert cached.cached
        blobs_before = set(core.blobs.digests())
        assert {old.asset_sha256, old.bundle.sha256} <= blobs_before
        assert core.cleanup(now=time.time()) == 0  # nothing is old enough yet
        assert set(core.blobs.digests()) == blobs_before
        assert core.cleanup(now=time.time() + 7200) == 2
        assert list(client.list()) == [] and list(core.blobs.digests()) == []
        assert not (tmp_path / "data" / "jobs" / old.id).exists()


def test_delete_keeps_blobs_another_job_uses(tmp_path):
    asset = write_test_glb(tmp_path / "shared.glb", seed=45)
    background = BackgroundServer(fast_config(tmp_path / "data"))
    with background as server, Client(server.grpc_target) as client:
        core = background.server.core
        first = client.wait(client.submit(asset, **TINY_SPEC).id)
        second = client.submit(asset, **TINY_SPEC)
        client.delete(first.id)
        assert core.blobs.exists(first.bundle.sha256)  # the cached job still points at it
        client.download(second.id, tmp_path / "still-there.nbvh")
        client.delete(second.id)
        assert not core.blobs.exists(first.bundle.sha256) and not core.blobs.exists(first.asset_sha256)
