"""A tenant's webhook operations (subscribe, list, remove, the delivery log), for the API faces: the same rules
and errors whichever face calls them (gRPC's CreateWebhook, ListWebhooks, DeleteWebhook, ListWebhookDeliveries)."""

from __future__ import annotations

import asyncio

from google.protobuf.timestamp_pb2 import Timestamp

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.webhooks import DEFAULT_EVENTS, EVENT_TYPES
from nbvh.server.config import ServerConfig
from nbvh.server.core import MAX_PAGE_SIZE, ServiceError, invalid
from nbvh.server.store.webhooks import DeliveryRow, Subscription, WebhookStore
from nbvh.server.webhooks import DestinationRefused, check_destination

MAX_URL_CHARS = 2048
MAX_DESCRIPTION_CHARS = 1024


def allowed_hosts(config: ServerConfig) -> frozenset[str]:
    return frozenset(h.strip().lower() for h in config.webhook_allowed_hosts.split(",") if h.strip())


def _timestamp(seconds: float) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(seconds * 1e9))
    return ts


def webhook_message(hook: Subscription) -> pb.Webhook:
    return pb.Webhook(
        id=hook.id,
        url=hook.url,
        events=list(hook.events),
        description=hook.description,
        create_time=_timestamp(hook.created),
    )


def delivery_message(row: DeliveryRow) -> pb.WebhookDelivery:
    message = pb.WebhookDelivery(
        id=row.id,
        webhook_id=row.webhook_id,
        job_id=row.job_id,
        message_id=row.msg_id,
        event_type=row.event_type,
        state=row.state,
        attempts=row.attempts,
        log=[
            pb.WebhookAttempt(
                number=entry["attempt"],
                time=_timestamp(entry["time"]),
                status=entry["status"],
                error=entry["error"],
                duration_s=entry["duration_s"],
                address=entry.get("address", ""),
            )
            for entry in row.log
        ],
    )
    if row.next_time is not None:
        message.next_attempt_time.CopyFrom(_timestamp(row.next_time))
    return message


class WebhookApi:
    def __init__(self, hooks: WebhookStore, config: ServerConfig):
        self.hooks, self.config = hooks, config

    async def create(self, tenant: str, request: pb.CreateWebhookRequest) -> pb.CreateWebhookResponse:
        events = tuple(request.events) or DEFAULT_EVENTS
        unknown = sorted(set(events) - set(EVENT_TYPES.values()))
        if unknown:
            raise invalid(
                f"unknown event types {', '.join(unknown)}; use {', '.join(sorted(EVENT_TYPES.values()))}",
                "BAD_WEBHOOK_EVENTS",
                "events",
            )
        if len(request.url) > MAX_URL_CHARS or len(request.description) > MAX_DESCRIPTION_CHARS:
            raise invalid(
                f"url (at most {MAX_URL_CHARS} characters) or description (at most {MAX_DESCRIPTION_CHARS}) too long",
                "BAD_WEBHOOK_URL",
                "url",
            )
        try:  # resolves the host: off the event loop
            await asyncio.to_thread(
                check_destination, request.url, self.config.webhook_allow_private, allowed_hosts(self.config)
            )
        except DestinationRefused as exc:
            raise invalid(str(exc), "BAD_WEBHOOK_URL", "url") from None
        made, secret = await asyncio.to_thread(self.hooks.add, tenant, request.url, events, request.description)
        return pb.CreateWebhookResponse(webhook=webhook_message(made), secret=secret)

    async def list(self, tenant: str) -> pb.ListWebhooksResponse:
        hooks = await asyncio.to_thread(self.hooks.subscriptions, tenant)
        return pb.ListWebhooksResponse(webhooks=[webhook_message(h) for h in hooks])

    async def delete(self, tenant: str, webhook_id: str) -> pb.DeleteWebhookResponse:
        if not await asyncio.to_thread(self.hooks.remove, tenant, webhook_id):
            raise ServiceError("NOT_FOUND", f"no webhook {webhook_id!r}", "WEBHOOK_NOT_FOUND")
        return pb.DeleteWebhookResponse(id=webhook_id)

    async def deliveries(
        self, tenant: str, request: pb.ListWebhookDeliveriesRequest
    ) -> pb.ListWebhookDeliveriesResponse:
        if request.webhook_id:
            mine = {h.id for h in await asyncio.to_thread(self.hooks.subscriptions, tenant)}
            if request.webhook_id not in mine:
                raise ServiceError("NOT_FOUND", f"no webhook {request.webhook_id!r}", "WEBHOOK_NOT_FOUND")
        size = min(request.page_size or 50, MAX_PAGE_SIZE)
        rows = await asyncio.to_thread(self.hooks.deliveries, tenant, request.webhook_id, size)
        return pb.ListWebhookDeliveriesResponse(deliveries=[delivery_message(r) for r in rows])
