"""Rate limits on the API, per token (or per tenant): token buckets, one on API calls in general and one on
submissions.

A bucket holds up to ``burst`` tokens and refills at ``rate_per_s``; a call takes one token or is refused with
RESOURCE_EXHAUSTED (HTTP 429) and the time until a token is back (``Retry-After``, gRPC ``RetryInfo``). Every call
of the CompressionService (REST ``/v1/...``, gRPC) takes a token from its caller's call bucket; a CreateJob /
``POST /v1/jobs`` also takes one from its submission bucket. The caller is the API token that made the call
(``rate_limit_scope = "token"``, the default), or its tenant, all of whose tokens then share. Health, readiness,
metrics and the OpenAPI document are never limited.

With a broker (``broker_url``) the buckets live in Redis, so every replica draws on the same ones: one Lua script
per call reads, refills and takes in one atomic step, on Redis's own clock (no clock skew between replicas), and
each bucket expires once it would be full again. Without a broker, or while Redis is unreachable (the API keeps
serving; each replica then limits on its own for a few seconds before trying Redis again), the buckets are in
this process.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

from nbvh.server.config import ServerConfig
from nbvh.server.core import ServiceError
from nbvh.server.metrics import ServiceMetrics

log = logging.getLogger("nbvh.server.rate_limit")
KEY_PREFIX = "nbvh:rate:"
REDIS_RETRY_S = 5.0
"""After a Redis failure, buckets are per process for this long before Redis is tried again."""
MAX_LOCAL_BUCKETS = 100_000
"""A process forgets full buckets beyond this many tenants (a full bucket is the same as none)."""

# KEYS[1] = the bucket; ARGV = rate (tokens per second), burst (tokens). Returns {1, 0} when a token was taken,
# {0, ms until one is back} when not. The state is a hash (tokens, ms timestamp) that expires once it would be full.
_TAKE = """
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local clock = redis.call('TIME')
local now = tonumber(clock[1]) * 1000 + math.floor(tonumber(clock[2]) / 1000)
local state = redis.call('HMGET', KEYS[1], 'tokens', 'ms')
local tokens = tonumber(state[1])
local last = tonumber(state[2])
if tokens == nil or last == nil then
  tokens = burst
  last = now
end
tokens = math.min(burst, tokens + math.max(0, now - last) * rate / 1000)
local taken = 0
local wait = 0
if tokens >= 1 then
  tokens = tokens - 1
  taken = 1
else
  wait = math.ceil((1 - tokens) * 1000 / rate)
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'ms', tostring(now))
redis.call('PEXPIRE', KEYS[1], math.ceil((burst - tokens) * 1000 / rate) + 1000)
return {taken, wait}
"""


@dataclass(frozen=True)
class Bucket:
    """One limit: ``name`` (for metrics and keys), its refill rate and size."""

    name: str
    rate_per_s: float
    burst: float
    what: str
    """What it limits, for the refusal's message."""

    @property
    def enabled(self) -> bool:
        return self.rate_per_s > 0


def buckets_of(config: ServerConfig) -> tuple[Bucket, Bucket]:
    """The call bucket and the submission bucket that ``config`` sets (a rate of 0: unlimited)."""
    calls = config.rate_limit_requests_per_s
    submissions = config.rate_limit_submissions_per_min / 60.0
    return (
        Bucket(
            "requests",
            calls,
            float(config.rate_limit_requests_burst or max(1, math.ceil(calls))),
            f"{calls:g} API calls per second",
        ),
        Bucket(
            "submissions",
            submissions,
            float(config.rate_limit_submissions_burst or max(1, math.ceil(config.rate_limit_submissions_per_min))),
            f"{config.rate_limit_submissions_per_min:g} submissions per minute",
        ),
    )


class LocalBuckets:
    """Token buckets in this process (thread-safe): tenant -> (tokens, monotonic time of that count)."""

    def __init__(self) -> None:
        self._state: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str, bucket: Bucket, now: float | None = None) -> float:
        """0 when a token was taken, else the seconds until one is back."""
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, last = self._state.get(key, (bucket.burst, now))
            tokens = min(bucket.burst, tokens + max(0.0, now - last) * bucket.rate_per_s)
            wait = 0.0
            if tokens >= 1:
                tokens -= 1
            else:
                wait = (1 - tokens) / bucket.rate_per_s
            if len(self._state) >= MAX_LOCAL_BUCKETS and key not in self._state:
                self._forget_full(now, bucket)
            self._state[key] = (tokens, now)
            return wait

    def _forget_full(self, now: float, bucket: Bucket) -> None:
        refill = bucket.burst / bucket.rate_per_s
        for key, (_, last) in list(self._state.items()):
            if now - last >= refill:
                del self._state[key]


SCOPES = ("token", "tenant")
"""``rate_limit_scope``: whose buckets a call draws on."""


class RateLimiter:
    """``await admit(tenant, surface, submission, token)`` takes a token from each bucket that applies (the
    caller's API token's, or its tenant's with ``rate_limit_scope = "tenant"``) or raises ``ServiceError``
    RESOURCE_EXHAUSTED with ``retry_after_s``."""

    def __init__(self, config: ServerConfig, metrics: ServiceMetrics):
        if config.rate_limit_scope not in SCOPES:
            raise ValueError(f"rate_limit_scope must be one of {', '.join(SCOPES)}, not {config.rate_limit_scope!r}")
        self.scope = config.rate_limit_scope
        self.requests, self.submissions = buckets_of(config)
        self.metrics = metrics
        self.local = LocalBuckets()
        self.redis: Any = None
        self._script: Any = None
        self._redis_down_until = 0.0
        self._redis_errors: tuple[type[BaseException], ...] = (OSError, asyncio.TimeoutError)
        if config.broker_url and self.enabled:
            import redis.asyncio as aioredis

            self.redis = aioredis.Redis.from_url(config.broker_url, socket_timeout=1.0, socket_connect_timeout=1.0)
            self._script = self.redis.register_script(_TAKE)
            self._redis_errors += (aioredis.RedisError,)

    @property
    def enabled(self) -> bool:
        return self.requests.enabled or self.submissions.enabled

    @property
    def shared(self) -> bool:
        """Whether the buckets are in Redis (shared by every replica)."""
        return self.redis is not None

    async def admit(self, tenant: str, surface: str, submission: bool = False, token: str = "") -> None:
        """``token``: the caller's token key (``Authenticator.caller``); its buckets unless the scope is tenant."""
        by_tenant = self.scope == "tenant" or not token
        subject, who = (tenant, f"tenant {tenant!r}") if by_tenant else (f"token:{token}", f"token {token[:8]}...")
        for bucket in (self.requests, self.submissions) if submission else (self.requests,):
            if not bucket.enabled:
                continue
            wait = await self._take(f"{KEY_PREFIX}{bucket.name}:{subject}", bucket)
            if wait > 0:
                self.metrics.rate_limited.labels(limit=bucket.name, surface=surface).inc()
                message = (
                    f"{who} is over its rate limit of {bucket.what} (bursts of {bucket.burst:g}); "
                    f"retry in {max(1, math.ceil(wait))} s"
                )
                if bucket is self.submissions:
                    raise ServiceError("RESOURCE_EXHAUSTED", message, "TOO_MANY_SUBMISSIONS", retry_after_s=wait)
                raise ServiceError("RESOURCE_EXHAUSTED", message, "TOO_MANY_REQUESTS", retry_after_s=wait)

    async def _take(self, key: str, bucket: Bucket) -> float:
        if self._script is not None and time.monotonic() >= self._redis_down_until:
            try:
                taken, wait_ms = await self._script(keys=[key], args=[repr(bucket.rate_per_s), repr(bucket.burst)])
                return 0.0 if int(taken) else int(wait_ms) / 1000.0
            except self._redis_errors as exc:  # the API keeps serving, limited per process meanwhile
                self._redis_unreachable(exc)
        return self.local.take(key, bucket)

    def _redis_unreachable(self, exc: BaseException) -> None:
        self._redis_down_until = time.monotonic() + REDIS_RETRY_S
        self.metrics.rate_limit_fallbacks.inc()
        log.warning("rate limits: Redis unreachable (%s); limiting per process for %.0f s", exc, REDIS_RETRY_S)

    async def close(self) -> None:
        if self.redis is not None:
            await self.redis.aclose()
