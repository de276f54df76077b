"""Webhooks through real servers: a subscription made with ``nbvh-server hooks add``, a job that ends on one of two
replicas sharing the job store, and a loopback receiver that fails once: the event arrives signed, is retried with
the same webhook-id, is delivered once in all (not once per replica), and the delivery log shows both attempts."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from standardwebhooks import Webhook

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from nbvh.server.store.jobs import JobStore
from nbvh.server.store.webhooks import DELIVERED, WebhookStore
from tests.support.service import fast_config
from tests.support.waiting import wait_until
from tests.support.webhook_receiver import Receiver

pytestmark = pytest.mark.slow


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nbvh.server.cli", *args], capture_output=True, text=True)


def test_a_job_event_is_delivered_once_signed_and_retried_across_replicas(tmp_path, test_glb):
    database = f"sqlite:///{tmp_path / 'jobs.sqlite'}"
    receiver = Receiver([500])
    try:
        refused = cli("hooks", "add", "--tenant", "default", "--url", receiver.url, "--database-url", database)
        assert refused.returncode == 2 and "not a public address" in refused.stdout  # loopback: not by default
        made = cli(
            "-q",
            "hooks",
            "add",
            "--tenant",
            "default",
            "--url",
            receiver.url,
            "--event",
            "job.succeeded",
            "--webhook-allow-private",
            "--database-url",
            database,
        )
        assert made.returncode == 0, made.stdout + made.stderr
        hook_id, secret = made.stdout.split()
        listed = cli("hooks", "list", "--tenant", "default", "--database-url", database)
        assert hook_id in listed.stdout and "job.succeeded" in listed.stdout

        def replica(name: str):
            (tmp_path / name).mkdir()
            return fast_config(
                tmp_path / name, database_url=database, webhook_allow_private=True, webhook_first_retry_s=0.5
            )

        with BackgroundServer(replica("a")) as a, BackgroundServer(replica("b")):
            with Client(a.grpc_target) as client:
                job = client.wait(client.submit(test_glb, preset="tiny", dry_run=True).id, timeout_s=180)
            assert job.state == pb.SUCCEEDED
            wait_until(lambda: len(receiver.requests) >= 2, 30, "the retried delivery")
            time.sleep(3.0)  # room for a duplicate from the other replica to show up (it must not)
        assert len(receiver.requests) == 2  # the 500, then the delivery: once, not once per replica
        done_seq = next(e.sequence for e in job_events(database, job.id) if e.type == pb.EVENT_DONE)
        for headers, body in receiver.requests:
            assert headers["webhook-id"] == f"msg_{job.id}_{done_seq}"
            payload = Webhook(secret).verify(body, headers)
            assert payload["type"] == "job.succeeded" and payload["data"]["job"]["id"] == job.id
        store = JobStore(database)
        try:
            (delivery,) = WebhookStore(store).deliveries("default")
        finally:
            store.close()
        assert delivery.state == DELIVERED and [e["status"] for e in delivery.log] == [500, 200]
        log = cli("hooks", "deliveries", "--tenant", "default", "--database-url", database)
        assert "delivered" in log.stdout and "job.succeeded" in log.stdout
        assert cli("hooks", "remove", "--tenant", "default", hook_id, "--database-url", database).returncode == 0
    finally:
        receiver.close()


def job_events(database: str, job_id: str) -> list[pb.JobEvent]:
    store = JobStore(database)
    try:
        return store.events_after(job_id, 0)
    finally:
        store.close()
