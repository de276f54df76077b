"""The webhook loop of one replica: records every job event's deliveries with the event (``JobStore.event_hooks``)
and sends the due ones it can lease (``store/webhooks.py``), signed and retried (``webhooks.py``). Every replica
runs one; the leases make each delivery one replica's at a time."""

from __future__ import annotations

import asyncio
import logging
import os
import secrets
import socket
import time

import httpx

from nbvh.server.config import ServerConfig
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.store.jobs import JobStore
from nbvh.server.store.webhooks import DELIVERED, PENDING, DeliveryRow, WebhookStore
from nbvh.server.webhook_api import allowed_hosts
from nbvh.server.webhooks import RetryPolicy, attempt

log = logging.getLogger("nbvh.server.webhooks")
POLL_S = 1.0
"""How often a replica looks for due deliveries."""


class WebhookSender:
    def __init__(self, store: JobStore, config: ServerConfig, metrics: ServiceMetrics):
        self.hooks = WebhookStore(store)
        store.event_hooks.append(self.hooks.enqueue_in)
        self.config, self.metrics = config, metrics
        self.policy = RetryPolicy(max_attempts=config.webhook_max_attempts, first_delay_s=config.webhook_first_retry_s)
        self.owner = f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"
        self._task: asyncio.Task | None = None
        self._client: httpx.Client | None = None

    async def start(self) -> None:
        self._client = httpx.Client(timeout=self.policy.timeout_s)
        self._task = asyncio.create_task(self._loop(), name="nbvh-webhooks")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        if self._client is not None:
            self._client.close()

    async def _loop(self) -> None:
        next_prune = 0.0
        while True:
            await asyncio.sleep(POLL_S)
            try:
                lease = self.policy.timeout_s + 30.0
                for delivery in await asyncio.to_thread(self.hooks.claim, self.owner, lease):
                    await asyncio.to_thread(self.send, delivery)
                if self.config.retention_s > 0 and time.monotonic() >= next_prune:
                    # Settled deliveries go with the jobs' retention (every replica may run this: a delete).
                    next_prune = time.monotonic() + self.config.cleanup_interval_s
                    await asyncio.to_thread(self.hooks.prune, time.time() - self.config.retention_s)
            except asyncio.CancelledError:
                raise
            except Exception:  # the database may be briefly away: the leases lapse and the next round retries
                log.warning("sending webhooks failed", exc_info=True)

    def send(self, delivery: DeliveryRow) -> str:
        """One attempt of a leased delivery, recorded; returns its new state."""
        assert self._client is not None
        url, secret = self.hooks.url(delivery.webhook_id), self.hooks.secret(delivery.webhook_id)
        if url is None or secret is None:
            return ""  # the subscription was removed meanwhile (its deliveries with it)
        tried = attempt(
            self._client,
            url,
            secret,
            delivery.msg_id,
            delivery.payload,
            delivery.attempts + 1,
            self.config.webhook_allow_private,
            allowed_hosts(self.config),
        )
        state = self.hooks.record(delivery.id, self.owner, tried, self.policy)
        if state:
            outcome = {DELIVERED: "delivered", PENDING: "retry"}.get(state, "failed")
            self.metrics.webhook_attempts.labels(outcome=outcome).inc()
        if not tried.ok:
            log.info("webhook %s to %s: attempt %d: %s", delivery.msg_id, url, tried.number, tried.error)
        return state
