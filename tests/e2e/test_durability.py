"""A server killed mid-training loses no job: the restarted server retries the running one and runs the queue."""

from __future__ import annotations

import time

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from tests.support.assets import write_test_glb

pytestmark = pytest.mark.slow


def first_progress(client: Client, job_id: str) -> None:
    for event in client.watch(job_id):
        if event.type == pb.EVENT_PROGRESS:
            return
    raise AssertionError("the job ended before training started")


def test_kill_server_mid_training_then_restart(server_process, tmp_path):
    running_asset = write_test_glb(tmp_path / "a.glb", seed=21)
    queued_asset = write_test_glb(tmp_path / "b.glb", seed=22)
    server_process.start()
    with Client(server_process.target) as client:
        running = client.submit(running_asset, preset="tiny", steps=300)
        queued = client.submit(queued_asset, preset="tiny", steps=30)
        first_progress(client, running.id)
        assert client.get(queued.id).state == pb.QUEUED
    server_process.kill()  # SIGKILL: the worker dies with it (parent-death signal), nothing is cleaned up

    server_process.start()
    with Client(server_process.target) as client:
        done = client.wait(running.id)
        assert done.state == pb.SUCCEEDED, done.error.message
        assert done.attempts == 2
        types = [e.type for e in client.watch(running.id)]
        assert pb.EVENT_RETRY in types and types[-1] == pb.EVENT_DONE
        other = client.wait(queued.id)
        assert other.state == pb.SUCCEEDED and other.attempts == 1
        client.download(running.id, tmp_path / "a.nbvh")


def test_graceful_stop_requeues_without_using_an_attempt(server_process, tmp_path):
    asset = write_test_glb(tmp_path / "c.glb", seed=23)
    server_process.start()
    with Client(server_process.target) as client:
        job = client.submit(asset, preset="tiny", steps=200)
        first_progress(client, job.id)
    server_process.stop()  # SIGTERM
    server_process.start()
    with Client(server_process.target) as client:
        done = client.wait(job.id)
        assert done.state == pb.SUCCEEDED and done.attempts == 1


def test_worker_lost_twice_fails_with_the_reason(server_process, tmp_path):
    asset = write_test_glb(tmp_path / "d.glb", seed=24)
    server_process.start()
    with Client(server_process.target) as client:
        job = client.submit(asset, preset="tiny", steps=100_000)
        first_progress(client, job.id)
    server_process.kill()
    server_process.start()
    with Client(server_process.target) as client:
        deadline = time.monotonic() + 120
        while client.get(job.id).attempts < 2 or client.get(job.id).state != pb.RUNNING:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        first_progress(client, job.id)
    server_process.kill()
    server_process.start()
    with Client(server_process.target) as client:
        failed = client.get(job.id)
        assert failed.state == pb.FAILED and failed.error.code == "WORKER_LOST"
        assert "2 times" in failed.error.message
