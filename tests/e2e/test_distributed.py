"""The distributed mode on real parts: Redis (broker and events), PostgreSQL (job store), MinIO (blobs), two
``nbvh-server`` replicas and two ``nbvh-worker serve`` processes, all on loopback."""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from tests.support.assets import write_test_glb
from tests.support.backends import MinioServer, RedisServer
from tests.support.service import ONE_SLOT, ServerProcess, WorkerProcess
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow
JOBS = int(os.environ.get("NBVH_DISTRIBUTED_JOBS", "50"))
SPEC = dict(preset="tiny", steps=20)
WAIT_S = 300.0  # a job that takes longer than this is stuck: fail, saying which, rather than hang the suite
FAST_WORKER = {"NBVH_WORKER_HEARTBEAT_S": "1", "NBVH_WORKER_CLAIM_TTL_S": "4"}  # a killed worker is noticed soon


class Cluster:
    def __init__(self, root: Path, database_url: str, redis_binary: str, minio_binary: str):
        self.root = root
        # fsync always: stopping the broker and starting it again (a test below) loses nothing
        self.redis = RedisServer(root / "redis", redis_binary, appendfsync="always")
        self.minio = MinioServer(root / "minio", minio_binary)
        env = {**self.minio.env, "NBVH_SERVER_HEARTBEAT_TIMEOUT_S": "6"}
        args = [
            "--database-url",
            database_url,
            "--blob-url",
            f"s3://{self.minio.bucket}/cluster",
            "--s3-endpoint-url",
            self.minio.endpoint,
            "--broker-url",
            self.redis.url,
            "--no-preview",
            "--max-active-jobs-per-tenant",
            "500",
        ]
        self.servers = [ServerProcess(root / f"server{i}", *ONE_SLOT, *args, env=env) for i in range(2)]
        self.workers = [WorkerProcess(root / f"worker{i}", self.redis.url, f"w{i}", env=FAST_WORKER) for i in range(2)]
        try:
            for part in (self.redis, self.minio, *self.servers, *self.workers):
                part.start()
        except BaseException:  # what did start is stopped
            self.close()
            raise

    def client(self, i: int) -> Client:
        return Client(self.servers[i].target, timeout_s=60)

    def close(self) -> None:
        for part in (*self.workers, *self.servers, self.minio, self.redis):
            part.stop()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, postgres, redis_binary, minio_binary):
    c = Cluster(
        tmp_path_factory.mktemp("cluster"), postgres.create_database("nbvh_cluster"), redis_binary, minio_binary
    )
    try:
        yield c
    finally:
        c.close()


def test_jobs_submitted_across_both_servers_all_finish(cluster, tmp_path):
    jobs = []
    for i in range(JOBS):
        asset = write_test_glb(tmp_path / f"job{i}.glb", seed=1000 + i, subdivisions=2)
        with cluster.client(i % 2) as client:
            jobs.append(client.submit(asset, **SPEC, labels={"batch": "fifty"}))
    with cluster.client(0) as a, cluster.client(1) as b:
        for i, job in enumerate(jobs):
            # Watched through the other replica than the one it was sent to.
            done = (a if i % 2 else b).wait(job.id, timeout_s=WAIT_S)
            assert done.state == pb.SUCCEEDED, (done.error.code, done.error.message)
        for i, job in enumerate(jobs[:5]):
            path = (a, b)[i % 2].download(job.id, tmp_path / f"{job.id}.nbvh")
            assert hashlib.sha256(path.read_bytes()).hexdigest() == a.get(job.id).bundle.sha256
        # REST hands out presigned URLs that fetch the bundle straight from the object store.
        import httpx

        with httpx.Client(base_url=cluster.servers[1].url, timeout=60) as http:
            signed = http.get(f"/v1/jobs/{jobs[0].id}/bundle:url").json()
            direct = httpx.get(signed["url"], timeout=60)
            assert direct.status_code == 200 and hashlib.sha256(direct.content).hexdigest() == signed["sha256"]
            assert signed["url"].startswith(cluster.minio.endpoint)
        listed = list(a.list(filter="label.batch=fifty state=SUCCEEDED", page_size=20))
        assert {j.id for j in listed} == {j.id for j in jobs}
        served = {a.get(j.id).run_id for j in jobs}
        assert len(served) == JOBS  # one run each: nothing ran twice


def test_killing_a_worker_moves_its_job_to_the_other(cluster, tmp_path):
    asset = write_test_glb(tmp_path / "long.glb", seed=2000)
    with cluster.client(0) as client:
        job = client.submit(asset, preset="tiny", steps=600)
        wait_until(lambda: client.get(job.id).progress.step > 0, 180, "training to start")
        import redis

        r = redis.Redis.from_url(cluster.redis.url)
        owner = r.get(f"nbvh:claim:{client.get(job.id).run_id}").decode()
        victim = next(w for w in cluster.workers if w.name == owner)
        victim.kill()
        try:
            done = client.wait(job.id, timeout_s=WAIT_S)
            assert done.state == pb.SUCCEEDED, done.error.message
            assert done.attempts == 2
            types = [e.type for e in client.watch(job.id, timeout_s=WAIT_S)]
            assert pb.EVENT_RETRY in types
        finally:
            victim.start()


def test_a_killed_server_s_clients_resume_through_the_other(cluster, tmp_path):
    asset = write_test_glb(tmp_path / "watched.glb", seed=3000)
    with cluster.client(0) as a:
        job = a.submit(asset, preset="tiny", steps=300)
        seen = []
        for event in a.watch(job.id, timeout_s=WAIT_S):
            seen.append(event.sequence)
            if event.type == pb.EVENT_PROGRESS:
                break
    cluster.servers[0].kill()
    try:
        with cluster.client(1) as b:
            rest = [e.sequence for e in b.watch(job.id, after_sequence=seen[-1], timeout_s=WAIT_S)]
            assert rest[0] == seen[-1] + 1 and rest == list(range(rest[0], rest[0] + len(rest)))
            done = b.get(job.id)
            assert done.state == pb.SUCCEEDED
            # A download cut off half way resumes through the surviving replica.
            whole = b.download(job.id, tmp_path / "whole.nbvh").read_bytes()
            (tmp_path / "resumed.nbvh.part").write_bytes(whole[: len(whole) // 2])
            assert b.download(job.id, tmp_path / "resumed.nbvh").read_bytes() == whole
    finally:
        cluster.servers[0].start()


def test_stopping_redis_briefly_delays_jobs_but_loses_none(cluster, tmp_path):
    with cluster.client(1) as client:
        jobs = [
            client.submit(write_test_glb(tmp_path / f"r{i}.glb", seed=4000 + i, subdivisions=2), **SPEC)
            for i in range(4)
        ]
        wait_until(lambda: any(client.get(j.id).state == pb.RUNNING for j in jobs), 180, "a job to run")
        cluster.redis.stop()
        time.sleep(3.0)
        late = write_test_glb(tmp_path / "late.glb", seed=4100, subdivisions=2)
        during = client.submit(late, **SPEC)  # accepted while the broker is down; sent once it is back
        cluster.redis.start()
        for job in (*jobs, during):
            done = client.wait(job.id, timeout_s=WAIT_S)
            assert done.state == pb.SUCCEEDED, (done.error.code, done.error.message)


def test_object_store_and_database_hold_one_bundle_per_finished_job(cluster):
    with cluster.client(0) as client:
        jobs = list(client.list(page_size=200))
    finished = [j for j in jobs if j.state == pb.SUCCEEDED]
    assert len(finished) >= JOBS + 3
    bundles = {j.bundle.sha256 for j in finished}
    assert len(bundles) == len(finished)  # distinct assets, so distinct bundles: one per job
    keys = cluster.minio.keys("cluster/")
    blobs = {k.rsplit("/", 1)[-1] for k in keys if k.startswith("cluster/blobs/")}
    expected = bundles | {j.asset_sha256 for j in jobs} | {f.sha256 for j in finished for f in j.report_files}
    assert blobs == expected, (sorted(blobs - expected)[:5], sorted(expected - blobs)[:5])
    assert [k for k in keys if k.startswith("cluster/staging/")] == []  # no half-written or superseded result
