"""Wakes watchers when a job gets a new event. The event log itself is in the job store; this only says
"look again", so a missed wake-up costs at most one poll interval and never an event."""

from __future__ import annotations

import asyncio
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager


def record_change(store, hub, metrics, job_id: str, mutate: Callable) -> tuple:
    """``store.update(job_id, mutate)``, then wake the job's watchers and count the event when there is one: what
    every path that changes a job (core, dispatchers, followers) does. Returns (job, event or None)."""
    job, event = store.update(job_id, mutate)
    if event is not None:
        hub.notify(job_id)
        metrics.observe_event(event)
    return job, event


class EventHub:
    """In-process: the embedded default, where the dispatcher and every watcher share this process."""

    def __init__(self) -> None:
        self._waiters: dict[str, set[asyncio.Event]] = defaultdict(set)
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()

    def _on_loop(self, callback, *args) -> None:
        """Run ``callback`` on the server's loop: the dispatcher applies events from worker threads too."""
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if self._loop is None or running is self._loop:
            callback(*args)
        else:
            self._loop.call_soon_threadsafe(callback, *args)

    async def stop(self) -> None:
        pass

    def wake_local(self, job_id: str) -> None:
        for waiter in self._waiters.get(job_id, ()):
            waiter.set()

    def notify(self, job_id: str) -> None:
        self._on_loop(self.wake_local, job_id)

    async def wait(self, job_id: str, timeout: float) -> None:
        with self.listen(job_id) as wakeups:
            await wakeups.wait(timeout)

    @contextmanager
    def listen(self, job_id: str) -> Iterator[Wakeups]:
        """The job's wake-ups from now until the block ends. A watcher reads the store inside the block, so a
        notify that lands while it reads is kept for its next ``wait`` instead of falling between the read and
        the wait (which cost up to a poll interval, and under load, with store reads queued on a busy thread
        pool, happened to most watchers for most events)."""
        waiter = asyncio.Event()
        self._waiters[job_id].add(waiter)
        try:
            yield Wakeups(waiter)
        finally:
            self._waiters[job_id].discard(waiter)
            if not self._waiters[job_id]:
                del self._waiters[job_id]


class Wakeups:
    """The wake-ups of one ``EventHub.listen`` block: ``wait`` returns at once when one came since the last."""

    def __init__(self, event: asyncio.Event) -> None:
        self._event = event

    async def wait(self, timeout: float) -> bool:
        """Until a wake-up (True) or ``timeout`` seconds (False)."""
        try:
            await asyncio.wait_for(self._event.wait(), timeout)
        except asyncio.TimeoutError:
            return False
        self._event.clear()
        return True


class RedisEventHub(EventHub):
    """Across server replicas: a job's new event is announced on a Redis channel, and every replica wakes its own
    watchers of that job. Losing a message (Redis restarting) only delays a watcher to its next poll."""

    CHANNEL_PREFIX = "nbvh:notify:"

    def __init__(self, url: str) -> None:
        super().__init__()
        import redis.asyncio as aioredis

        self._redis = aioredis.Redis.from_url(url)
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        await super().start()
        self._task = asyncio.create_task(self._listen(), name="nbvh-notify")

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        await self._redis.aclose()

    def notify(self, job_id: str) -> None:
        self._on_loop(self._notify_in_loop, job_id)

    def _notify_in_loop(self, job_id: str) -> None:
        self.wake_local(job_id)
        asyncio.get_running_loop().create_task(self._publish(job_id))

    async def _publish(self, job_id: str) -> None:
        try:
            await self._redis.publish(self.CHANNEL_PREFIX + job_id, b"1")
        except Exception:  # watchers poll the store anyway
            pass

    async def _listen(self) -> None:
        while True:
            try:
                pubsub = self._redis.pubsub()
                await pubsub.psubscribe(self.CHANNEL_PREFIX + "*")
                async for message in pubsub.listen():
                    if message.get("type") == "pmessage":
                        channel = message["channel"].decode()
                        self.wake_local(channel[len(self.CHANNEL_PREFIX) :])
            except asyncio.CancelledError:
                raise
            except Exception:
                await asyncio.sleep(1.0)  # Redis away: watchers fall back to polling until it is back
