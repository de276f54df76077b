"""Distributed mode leaves no staging objects behind (issue 16, item 3), on real parts: Redis, PostgreSQL, MinIO
behind a loopback proxy, one ``nbvh-server`` and one ``nbvh-worker serve``.

The worker is killed right after the object store accepted its first staging PUT (the bundle), before it could
send its "done" event: the run is judged lost, the retry is decided and that run's staging prefix is deleted in
the same step, the retry succeeds, and afterwards no staging object remains. Objects a zombie uploads later (for
a superseded run, for a deleted job) are removed by the watchdog's staging sweep.
"""

from __future__ import annotations

import re
import threading

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import report_view_names
from tests.support.assets import write_test_glb
from tests.support.backends import MinioServer, RedisServer
from tests.support.s3_proxy import Forwarded, ObjectStoreProxy
from tests.support.service import ONE_SLOT, ServerProcess, WorkerProcess
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow
PREFIX = "staging-test"
FAST_WORKER = {"NBVH_WORKER_HEARTBEAT_S": "1", "NBVH_WORKER_CLAIM_TTL_S": "4"}
STAGING_PUT = re.compile(rf"^/[^/]+/{PREFIX}/staging/([0-9a-f]+)/([0-9a-f-]+)/([^/?]+)\?")


def staging_keys(minio: MinioServer, job_id: str = "") -> list[str]:
    return minio.keys(f"{PREFIX}/staging/{job_id + '/' if job_id else ''}")


def test_a_worker_killed_after_its_first_staging_put_leaves_no_staging_object(
    tmp_path, postgres, redis_binary, minio_binary
):
    redis_server = RedisServer(tmp_path / "redis", redis_binary).start()
    minio = MinioServer(tmp_path / "minio", minio_binary).start()
    killed = threading.Event()
    staged_by_killed_run: list[tuple[str, str, str]] = []
    worker = WorkerProcess(tmp_path / "worker", redis_server.url, "w0", env=FAST_WORKER)

    def kill_after_first_staging_put(seen: Forwarded) -> None:
        match = STAGING_PUT.match(seen.path)
        if seen.method == "PUT" and match and seen.status == 200 and not killed.is_set():
            staged_by_killed_run.append(match.groups())
            worker.kill()  # SIGKILL to its process group: no "done" event, no claim release
            killed.set()

    proxy = ObjectStoreProxy(minio.port, kill_after_first_staging_put).__enter__()
    server = ServerProcess(
        tmp_path / "server",
        *ONE_SLOT,
        "--database-url",
        postgres.create_database("nbvh_staging"),
        "--blob-url",
        f"s3://{minio.bucket}/{PREFIX}",
        "--s3-endpoint-url",
        minio.endpoint,
        "--s3-public-endpoint-url",
        proxy.endpoint,  # what workers get: presigned URLs through the proxy
        "--broker-url",
        redis_server.url,
        "--no-preview",
        "--report-views",
        "1",  # the report's view images travel as result files too
        "--staging-sweep-interval-s",
        "3",
        env={**minio.env, "NBVH_SERVER_HEARTBEAT_TIMEOUT_S": "4"},
    )
    try:
        server.start(ready=True)
        worker.start()
        asset = write_test_glb(tmp_path / "asset.glb", seed=1600, subdivisions=2)
        with Client(server.target, timeout_s=60) as client:
            job = client.submit(asset, preset="tiny", steps=20)
            assert killed.wait(240), f"no staging PUT reached the store:\n{worker.log_tail()}\n{server.log_tail()}"
            job_id, first_run, name = staged_by_killed_run[0]
            assert job_id == job.id and name == "bundle.nbvh"
            assert staging_keys(minio, job.id) == [f"{PREFIX}/staging/{job.id}/{first_run}/bundle.nbvh"]  # leaked
            worker.start()  # a worker for the retry

            # The retry decision deletes the lost run's staging prefix itself, not a sweep: none has deleted a
            # thing yet (there was nothing stale before the decision, and nothing after it).
            wait_until(lambda: client.get(job.id).run_id != first_run, 120, "the lost run to be retried")
            wait_until(lambda: not staging_keys(minio, f"{job.id}/{first_run}"), 10, "the lost run's staging to go")
            assert server.metrics().get("nbvh_staging_runs_swept_total", 0.0) == 0.0

            done = client.wait(job.id, timeout_s=240)
            assert done.state == pb.SUCCEEDED, (done.error.code, done.error.message)
            assert done.attempts == 2 and done.run_id != first_run
            assert pb.EVENT_RETRY in [e.type for e in client.watch(job.id, timeout_s=60)]
            wait_until(lambda: staging_keys(minio) == [], 10, "no staging object to remain")
            bundle = client.download(job.id, tmp_path / "job.nbvh")
            assert bundle.stat().st_size == done.bundle.size
            report = client.report(job.id)
            assert {i.name for i in report.images} == set(report_view_names(1))  # uploaded by the worker, kept
            assert '"report_views"' in report.metrics_json

            # A zombie of the lost run uploads after all, and so does a worker of a job deleted since: the sweep
            # removes both (every 3 s here), and never the objects of a current run.
            s3 = minio.client()
            for key in (f"{job.id}/{first_run}/bundle.nbvh", f"{'0' * 23}/1-{'0' * 16}/bundle.nbvh"):
                s3.put_object(Bucket=minio.bucket, Key=f"{PREFIX}/staging/{key}", Body=b"late upload")
            wait_until(lambda: staging_keys(minio) == [], 30, "the staging sweep to remove late uploads")
            wait_until(lambda: server.metrics().get("nbvh_staging_runs_swept_total", 0.0) >= 2, 10, "the count")
    finally:
        for part in (worker, server):
            part.stop()
        proxy.__exit__(None, None, None)
        for part in (minio, redis_server):
            part.stop()
