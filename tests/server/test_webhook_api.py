"""A tenant's webhooks through the gRPC API, REST, the SDK and ``nbvh hooks``, against a real server on loopback (which
allows loopback destinations, as an operator setting must): subscribe, list, the tenant boundary, a signed
delivery of a job's end, the delivery log, remove."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest
from standardwebhooks import Webhook

from nbvh.client import ApiError, Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from nbvh.server.auth import create_token
from nbvh.server.store.jobs import JobStore
from tests.support.service import fast_config
from tests.support.waiting import wait_until
from tests.support.webhook_receiver import Receiver

pytestmark = pytest.mark.slow


def nbvh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nbvh.client.cli", *args], capture_output=True, text=True)


def test_webhooks_through_the_api_sdk_and_cli(tmp_path, test_glb):
    data = tmp_path / "data"
    data.mkdir()
    config = fast_config(data, webhook_allow_private=True)
    store = JobStore(config.database)
    studio, other = (create_token(store, t).secret for t in ("studio", "other"))
    store.close()
    receiver = Receiver([])
    try:
        with BackgroundServer(config) as server:
            connect = ("--server", server.grpc_target, "--token", studio)
            made = nbvh("-q", "hooks", "add", receiver.url, "--event", "job.succeeded", *connect)
            assert made.returncode == 0, made.stdout + made.stderr
            hook_id, secret = made.stdout.split()
            with Client(server.grpc_target, studio) as client, Client(server.grpc_target, other) as stranger:
                (hook,) = client.webhooks()
                assert (hook.id, hook.url, list(hook.events)) == (hook_id, receiver.url, ["job.succeeded"])
                assert stranger.webhooks() == []  # another tenant's webhooks do not exist for it
                with pytest.raises(ApiError) as err:
                    stranger.remove_webhook(hook_id)
                assert err.value.reason == "WEBHOOK_NOT_FOUND"
                for url, events, reason in (
                    ("ftp://ci.example/hook", (), "BAD_WEBHOOK_URL"),
                    ("https://user:pw@8.8.8.8/hook", (), "BAD_WEBHOOK_URL"),
                    (receiver.url, ("job.exploded",), "BAD_WEBHOOK_EVENTS"),
                ):
                    with pytest.raises(ApiError) as err:
                        client.add_webhook(url, events)
                    assert err.value.status == "INVALID_ARGUMENT" and err.value.reason == reason
                    assert err.value.field_violations[0][0] in ("url", "events")
                default = client.add_webhook(receiver.url, description="all ends")
                assert sorted(default.webhook.events) == ["job.cancelled", "job.failed", "job.succeeded"]
                client.remove_webhook(default.webhook.id)

                job = client.wait(client.submit(test_glb, preset="tiny", dry_run=True).id, timeout_s=180)
                assert job.state == pb.SUCCEEDED
                wait_until(lambda: receiver.requests, 30, "the delivery")
                headers, body = receiver.requests[0]
                assert Webhook(secret).verify(body, headers)["data"]["job"]["id"] == job.id
                wait_until(lambda: client.webhook_deliveries(hook_id)[0].state == "delivered", 10, "the log")
                (delivery,) = client.webhook_deliveries(hook_id)
                assert delivery.event_type == "job.succeeded" and delivery.job_id == job.id
                assert [(a.status, a.address) for a in delivery.log] == [(200, "127.0.0.1")]
                assert delivery.message_id == headers["webhook-id"]
                assert stranger.webhook_deliveries() == []
            with httpx.Client(base_url=server.http_url, timeout=30) as http:  # the same over REST
                auth = {"Authorization": f"Bearer {studio}"}
                made = http.post("/v1/webhooks", json={"url": receiver.url, "events": ["job.failed"]}, headers=auth)
                assert made.status_code == 201 and made.json()["secret"].startswith("whsec_")
                rest_id = made.json()["webhook"]["id"]
                assert made.headers["Location"] == f"/v1/webhooks/{rest_id}"
                assert {h["id"] for h in http.get("/v1/webhooks", headers=auth).json()["webhooks"]} == {
                    hook_id,
                    rest_id,
                }
                assert http.get(f"/v1/webhooks/{rest_id}/deliveries", headers=auth).json() == {}
                logged = http.get(f"/v1/webhooks/{hook_id}/deliveries", params={"page_size": 5}, headers=auth).json()
                assert logged["deliveries"][0]["state"] == "delivered"
                for body, code in (
                    (b"{not json", "BAD_BODY"),
                    (b'{"url": "ftp://ci.example/x"}', "BAD_WEBHOOK_URL"),
                    (b'{"url": "https://ci.example/x", "events": ["job.exploded"]}', "BAD_WEBHOOK_EVENTS"),
                ):
                    refused = http.post("/v1/webhooks", content=body, headers=auth)
                    assert refused.status_code == 400 and refused.json()["code"] == code, refused.text
                stranger = {"Authorization": f"Bearer {other}"}
                gone = http.get(f"/v1/webhooks/{rest_id}/deliveries", headers=stranger)
                assert gone.status_code == 404 and gone.json()["code"] == "WEBHOOK_NOT_FOUND"
                assert http.delete(f"/v1/webhooks/{rest_id}", headers=auth).json() == {"id": rest_id}
                assert http.delete(f"/v1/webhooks/{rest_id}", headers=auth).status_code == 404
            listed = nbvh("hooks", "deliveries", "--json", *connect)
            assert json.loads(listed.stdout)[0]["state"] == "delivered", listed.stderr
            assert nbvh("hooks", "remove", hook_id, *connect).returncode == 0
            assert hook_id not in nbvh("hooks", "list", *connect).stdout
    finally:
        receiver.close()
