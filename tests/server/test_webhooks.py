"""Webhook deliveries (server/webhooks.py): signatures that the Standard Webhooks reference library verifies,
destinations on non-public addresses refused unless allowed, and retries with backoff against a real receiver on
loopback that fails before it accepts."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import pytest
from standardwebhooks import Webhook, WebhookVerificationError

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.webhooks import (
    DestinationRefused,
    RetryPolicy,
    check_destination,
    deliver,
    event_payload,
    message_id,
    new_secret,
    signed_headers,
)
from tests.support.webhook_receiver import Receiver


@pytest.fixture
def receiver(request) -> Iterator[Receiver]:
    r = Receiver(getattr(request, "param", []))
    yield r
    r.close()


def finished_job() -> tuple[pb.Job, pb.JobEvent]:
    job = pb.Job(id="1a2b3c4d5e6f708192a3b4c", tenant="studio", state=pb.SUCCEEDED, done=True)
    event = pb.JobEvent(job_id=job.id, sequence=7, type=pb.EVENT_DONE, state=pb.SUCCEEDED, message="done")
    event.time.FromSeconds(1_800_000_000)
    return job, event


def test_signatures_verify_with_the_reference_library():
    secret = new_secret()
    job, event = finished_job()
    payload = event_payload(job, event)
    msg_id = message_id(job.id, event.sequence)
    now = int(time.time())
    headers = signed_headers(secret, msg_id, now, payload)
    body = Webhook(secret).verify(payload, headers)
    assert body["type"] == "job.succeeded" and body["data"]["job"]["id"] == job.id
    assert body["data"]["event"]["sequence"] == "7" and body["timestamp"] == "2027-01-15T08:00:00Z"
    assert msg_id == f"msg_{job.id}_7"  # one id per event: a receiver drops repeats by it
    with pytest.raises(WebhookVerificationError):  # another secret, or a changed byte, does not verify
        Webhook(new_secret()).verify(payload, headers)
    with pytest.raises(WebhookVerificationError):
        Webhook(secret).verify(payload.replace(b"studio", b"studiO"), headers)
    with pytest.raises(ValueError, match="no webhook type"):
        event_payload(job, pb.JobEvent(type=pb.EVENT_STAGE))


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1:8080/hook",
        "http://localhost/hook",
        "http://10.1.2.3/hook",
        "https://192.168.0.10/hook",
        "http://169.254.169.254/latest/meta-data",
        "http://[::1]:9000/hook",
        "http://[::ffff:127.0.0.1]/hook",
        "http://100.64.0.1/hook",
        "http://0.0.0.0/hook",
        "http://224.0.0.1/hook",
    ],
)
def test_non_public_destinations_are_refused_unless_allowed(url):
    with pytest.raises(DestinationRefused, match="not a public address"):
        check_destination(url)
    check_destination(url, allow_private=True)  # the operator's setting (the tests allow loopback this way)


@pytest.mark.parametrize(
    "url, why",
    [
        ("ftp://example.com/hook", "http:// or https://"),
        ("file:///etc/passwd", "http:// or https://"),
        ("https://user:pw@8.8.8.8/hook", "no credentials"),
    ],
)
def test_malformed_destinations_are_refused(url, why):
    with pytest.raises(DestinationRefused, match=why):
        check_destination(url, allow_private=True)


def test_public_addresses_pass():
    check_destination("https://8.8.8.8/hook")  # resolved only (a literal address): nothing is sent


@pytest.mark.parametrize("receiver", [[500, 503]], indirect=True)
def test_a_failing_destination_is_retried_with_backoff_until_it_accepts(receiver):
    secret = new_secret()
    job, event = finished_job()
    payload = event_payload(job, event)
    waits: list[float] = []
    policy = RetryPolicy(max_attempts=5, first_delay_s=0.05, factor=4.0)
    delivery = deliver(receiver.url, secret, message_id(job.id, 7), payload, policy, True, waits.append)
    assert delivery.delivered and [a.status for a in delivery.attempts] == [500, 503, 200]
    assert waits == pytest.approx([0.05, 0.2])  # exponential backoff
    assert [a.error for a in delivery.attempts] == ["HTTP 500", "HTTP 503", ""]
    ids = {headers["webhook-id"] for headers, _ in receiver.requests}
    assert ids == {f"msg_{job.id}_7"}  # every attempt is the same message
    for headers, body in receiver.requests:  # and each verifies as sent (its own timestamp)
        assert Webhook(secret).verify(body, headers)["type"] == "job.succeeded"
        assert json.loads(body) == json.loads(payload)


@pytest.mark.parametrize("receiver", [[500] * 10], indirect=True)
def test_retries_stop_after_the_last_attempt(receiver):
    policy = RetryPolicy(max_attempts=3, first_delay_s=0.01)
    delivery = deliver(receiver.url, new_secret(), "msg_x_1", b"{}", policy, True, lambda _s: None)
    assert not delivery.delivered and len(delivery.attempts) == 3 == len(receiver.requests)
    assert RetryPolicy().delay_after(1) == 5.0 and RetryPolicy().delay_after(8) is None
    assert RetryPolicy(max_attempts=20).delay_after(19) == 6 * 3600.0  # capped


@pytest.mark.parametrize("receiver", [[307]], indirect=True)
def test_redirects_are_not_followed_and_refused_destinations_are_not_called(receiver):
    policy = RetryPolicy(max_attempts=1)
    delivery = deliver(receiver.url, new_secret(), "msg_x_1", b"{}", policy, True)
    assert [a.status for a in delivery.attempts] == [307] and not delivery.delivered  # a redirect is a failure
    refused = deliver(receiver.url, new_secret(), "msg_x_2", b"{}", policy, allow_private=False)
    assert refused.attempts[0].status == 0 and "refused" in refused.attempts[0].error
    assert len(receiver.requests) == 1  # the refused delivery never reached the receiver


@pytest.mark.parametrize("receiver", [[]], indirect=True)
def test_an_attempt_connects_to_the_checked_address_with_the_url_s_host(receiver):
    """No second DNS lookup between the check and the connection (rebinding): the POST goes to an address the
    check passed, with the URL's own Host header (and, for https, its name as SNI)."""
    port = receiver.server.server_address[1]
    named = f"http://localhost:{port}/hooks/nbvh?team=a"
    delivery = deliver(named, new_secret(), "msg_x_1", b"{}", RetryPolicy(max_attempts=1), True)
    assert delivery.delivered and delivery.attempts[0].address == "127.0.0.1"  # ::1 (nothing listens) skipped
    headers, _ = receiver.requests[0]
    assert headers["host"] == f"localhost:{port}"
    assert "127.0.0.1" in check_destination(named, allow_private=True)
