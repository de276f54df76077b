"""Webhook deliveries the Standard Webhooks way (standardwebhooks.com): what a job event's POST holds, how it is
signed, which destinations are refused, and one delivery with its retries.

Subscriptions, the delivery log and the once-per-event leases are in ``store/webhooks.py``, each replica's sending
loop in ``webhook_sender.py`` (docs/service.md, "Webhooks").

* **Payload**: ``{"type": "job.succeeded", "timestamp": RFC 3339, "data": {"job": Job, "event": JobEvent}}``, the
  job and event in the proto3 JSON mapping the REST API uses.
* **Signature**: headers ``webhook-id`` (``msg_<job>_<sequence>``: the same for every attempt and every replica,
  so a receiver can drop repeats), ``webhook-timestamp`` (Unix seconds of this attempt) and ``webhook-signature``
  (``v1,`` + base64 HMAC-SHA256 of ``id.timestamp.body`` under the subscription's ``whsec_`` secret).
* **Destinations**: http(s) URLs without credentials whose host resolves only to public addresses; loopback,
  private, link-local, shared, reserved and multicast addresses are refused unless ``allow_private`` (an operator
  setting; tests allow loopback explicitly). Checked again before every attempt, which then connects to an
  address the check passed (no second DNS lookup: no rebinding), and redirects are not followed, so a destination
  cannot point the server at an internal address.
* **Retries**: at least once: an attempt that gets no 2xx answer is retried after ``first_delay_s``, then
  ``factor`` times longer each time (capped at ``max_delay_s``), up to ``max_attempts`` attempts.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import json
import re
import secrets
import socket
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from datetime import datetime, timezone
from urllib.parse import urlsplit, urlunsplit

import httpx
from google.protobuf import json_format

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.webhooks import EVENT_TYPES

SECRET_PREFIX = "whsec_"


class DestinationRefused(ValueError):
    """A webhook URL the server will not call (its message says why)."""


@dataclass(frozen=True)
class RetryPolicy:
    max_attempts: int = 8
    """Attempts in all, the first included (8: the last about 7.6 hours after the first)."""
    first_delay_s: float = 5.0
    """Wait after the first failed attempt."""
    factor: float = 4.0
    """Each later wait is this many times the one before."""
    max_delay_s: float = 6 * 3600.0
    """No wait is longer than this."""
    timeout_s: float = 10.0
    """An attempt whose answer takes longer failed."""

    def delay_after(self, attempt: int) -> float | None:
        """Seconds to wait after failed attempt ``attempt`` (1, 2, ...); None when it was the last."""
        if attempt >= self.max_attempts:
            return None
        return min(self.max_delay_s, self.first_delay_s * self.factor ** (attempt - 1))


@dataclass(frozen=True)
class Attempt:
    """One POST of a delivery, as the delivery log records it."""

    number: int
    time: float
    """Unix time it was sent."""
    status: int
    """The destination's HTTP status; 0 when there was none (refused, unreachable, timed out)."""
    error: str = ""
    duration_s: float = 0.0
    address: str = ""
    """The address it connected to (the destination check's; empty when it never connected)."""

    @property
    def ok(self) -> bool:
        return 200 <= self.status < 300


@dataclass
class Delivery:
    """A delivery's attempts, in order; ``delivered`` when the last one got a 2xx answer."""

    msg_id: str
    attempts: list[Attempt] = field(default_factory=list)

    @property
    def delivered(self) -> bool:
        return bool(self.attempts) and self.attempts[-1].ok


def new_secret() -> str:
    """A subscription's signing secret: ``whsec_`` and 24 random bytes in base64 (as Standard Webhooks spells it)."""
    return SECRET_PREFIX + base64.b64encode(secrets.token_bytes(24)).decode()


def _key(secret: str) -> bytes:
    if not secret.startswith(SECRET_PREFIX):
        raise ValueError("a webhook secret starts with whsec_")
    return base64.b64decode(secret.removeprefix(SECRET_PREFIX), validate=True)


def sign(secret: str, msg_id: str, timestamp: int, payload: bytes) -> str:
    """The ``webhook-signature`` value: ``v1,`` + base64 HMAC-SHA256 of ``msg_id.timestamp.payload``."""
    digest = hmac.new(_key(secret), f"{msg_id}.{timestamp}.".encode() + payload, hashlib.sha256).digest()
    return "v1," + base64.b64encode(digest).decode()


def signed_headers(secret: str, msg_id: str, timestamp: int, payload: bytes) -> dict[str, str]:
    return {
        "webhook-id": msg_id,
        "webhook-timestamp": str(timestamp),
        "webhook-signature": sign(secret, msg_id, timestamp, payload),
        "content-type": "application/json",
    }


def message_id(job_id: str, sequence: int) -> str:
    """One id per job event, whoever sends it and however often."""
    return f"msg_{job_id}_{sequence}"


def event_payload(job: pb.Job, event: pb.JobEvent) -> bytes:
    if event.type not in EVENT_TYPES:
        raise ValueError(f"no webhook type for {pb.EventType.Name(event.type)}")
    when = event.time.ToDatetime(tzinfo=timezone.utc) if event.HasField("time") else datetime.now(timezone.utc)
    body = {
        "type": EVENT_TYPES[event.type],
        "timestamp": when.isoformat().replace("+00:00", "Z"),
        "data": {
            "job": json_format.MessageToDict(job, preserving_proto_field_name=True),
            "event": json_format.MessageToDict(event, preserving_proto_field_name=True),
        },
    }
    return json.dumps(body, separators=(",", ":")).encode()


# A DNS host name as urlsplit gives it (lower case): LDH labels of at most 63 characters, at most 253 in all.
_HOSTNAME = re.compile(
    r"(?=.{1,253}\.?$)[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?(?:\.[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?)*\.?"
)


def _is_address(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def _refused_address(ip: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return not ip.is_global or ip.is_multicast


def check_destination(url: str, allow_private: bool = False, allowed_hosts: Collection[str] = ()) -> list[str]:
    """The addresses ``url``'s host resolves to; DestinationRefused unless it is an http(s) URL without credentials
    whose host is a well-formed name or address (one of ``allowed_hosts`` when given: checked before any DNS
    lookup) that resolves, and (without ``allow_private``) only to public unicast addresses."""
    parts = urlsplit(url)
    try:
        parts.port  # noqa: B018 (a malformed port raises here)
    except ValueError:
        raise DestinationRefused(f"{url!r}: not a valid port") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise DestinationRefused(f"{url!r}: a webhook URL is http:// or https:// with a host")
    if parts.username or parts.password:
        raise DestinationRefused("a webhook URL carries no credentials (the signature authenticates the server)")
    if not _is_address(parts.hostname) and not _HOSTNAME.fullmatch(parts.hostname):
        raise DestinationRefused(f"{parts.hostname!r} is not a host name")
    if allowed_hosts and parts.hostname not in allowed_hosts:
        raise DestinationRefused(f"{parts.hostname} is not one of the hosts this server sends webhooks to")
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
        found = socket.getaddrinfo(parts.hostname, port, type=socket.SOCK_STREAM)
    except (OSError, ValueError) as exc:
        raise DestinationRefused(f"{parts.hostname}: cannot resolve it ({exc})") from None
    addresses = list(dict.fromkeys(str(address[0]).split("%", 1)[0] for *_, address in found))
    for address in addresses if not allow_private else ():
        ip = ipaddress.ip_address(address)
        if _refused_address(ip):
            raise DestinationRefused(
                f"{parts.hostname} resolves to {ip}, not a public address: webhooks to loopback, private, "
                "link-local or reserved addresses need the operator's allow-private setting"
            )
    return addresses


def _pinned(url: str, address: str) -> tuple[str, dict[str, str], dict[str, str]]:
    """``url`` with its host replaced by the checked ``address``, the Host header it had, and for https the name
    the TLS handshake sends and verifies (SNI): the connection goes where the check looked, not wherever a second
    DNS answer points (rebinding)."""
    parts = urlsplit(url)
    host = f"[{address}]" if ":" in address else address
    netloc = host + (f":{parts.port}" if parts.port else "")
    pinned = urlunsplit((parts.scheme, netloc, parts.path or "/", parts.query, ""))
    extensions = {"sni_hostname": parts.hostname or ""} if parts.scheme == "https" else {}
    return pinned, {"Host": parts.netloc}, extensions


def attempt(
    client: httpx.Client,
    url: str,
    secret: str,
    msg_id: str,
    payload: bytes,
    number: int,
    allow_private: bool,
    allowed_hosts: Collection[str] = (),
) -> Attempt:
    """One signed POST; never raises for the destination's faults (they are the attempt's outcome). It connects to
    an address the destination check passed (the next one when a connection is refused), never resolving again."""
    started = time.time()
    try:
        addresses = check_destination(url, allow_private, allowed_hosts)
    except DestinationRefused as exc:
        return Attempt(number, started, 0, f"refused: {exc}", time.time() - started)
    error = "no address"
    for address in addresses:
        pinned, host, extensions = _pinned(url, address)
        headers = {**signed_headers(secret, msg_id, int(started), payload), **host}
        try:
            response = client.post(
                pinned, content=payload, headers=headers, extensions=extensions, follow_redirects=False
            )
        except httpx.ConnectError as exc:
            error = f"ConnectError: {exc} ({address})"
            continue  # another of the host's addresses may answer
        except httpx.HTTPError as exc:
            return Attempt(number, started, 0, f"{type(exc).__name__}: {exc}", time.time() - started, address)
        status_error = "" if response.is_success else f"HTTP {response.status_code}"
        return Attempt(number, started, response.status_code, status_error, time.time() - started, address)
    return Attempt(number, started, 0, error, time.time() - started)


def deliver(
    url: str,
    secret: str,
    msg_id: str,
    payload: bytes,
    policy: RetryPolicy = RetryPolicy(),
    allow_private: bool = False,
    sleep: Callable[[float], None] = time.sleep,
) -> Delivery:
    """Attempts until one gets a 2xx answer or the policy's attempts are spent (blocking: a worker thread's)."""
    delivery = Delivery(msg_id)
    with httpx.Client(timeout=policy.timeout_s) as client:
        for number in range(1, policy.max_attempts + 1):
            delivery.attempts.append(attempt(client, url, secret, msg_id, payload, number, allow_private))
            wait = policy.delay_after(number)
            if delivery.delivered or wait is None:
                break
            sleep(wait)
    return delivery
