"""A watcher never sleeps through an event: a wake-up that lands while it reads the store is kept."""

from __future__ import annotations

import asyncio
import threading
import time

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.core import WATCH_POLL_S, ServiceCore
from nbvh.server.events import EventHub, record_change
from nbvh.server.store.jobs import new_job_id
from tests.support.service import fast_config


def test_a_notify_before_the_wait_is_kept():
    async def scenario() -> None:
        hub = EventHub()
        await hub.start()
        with hub.listen("j1") as wakeups:
            threading.Thread(target=hub.notify, args=("j1",)).start()  # from another thread, as dispatchers do
            await asyncio.sleep(0.05)  # the "store read": the wake-up lands now, before the wait
            t0 = time.monotonic()
            assert await wakeups.wait(5.0)
            assert time.monotonic() - t0 < 0.5
            assert not await wakeups.wait(0.05)  # and counts once

    asyncio.run(scenario())


class EventAfterReads:
    """The real job store, except that the watcher's ``events_after`` read number ``at`` is followed, before
    it returns, by a new event for the job (written and notified as the dispatcher does): the event that falls
    between a watcher's read and its wait."""

    def __init__(self, core: ServiceCore, at: int):
        self.store, self.core, self.at, self.reads = core.store, core, at, 0

    def __getattr__(self, name):
        return getattr(self.store, name)

    def events_after(self, job_id: str, seq: int):
        events = self.store.events_after(job_id, seq)
        self.reads += 1
        if self.reads == self.at:
            core = self.core
            record_change(self.store, core.hub, core.metrics, job_id, transitions.started)
        return events


def test_an_event_between_read_and_wait_arrives_without_a_poll(tmp_path):
    async def scenario() -> None:
        core = ServiceCore(fast_config(tmp_path / "data", workers=0))
        await core.start()
        try:
            job = pb.Job(id=new_job_id(), tenant="t", spec=pb.JobSpec(preset="tiny"))
            job.create_time.GetCurrentTime()
            core.store.create(job, "", "key", first_event=transitions.queued(job))
            # Read 1 returns QUEUED; read 2 (empty) is followed by the "started" event, then the watcher checks
            # the job and waits: before the fix it slept through that event's wake-up until the next poll.
            core.store = EventAfterReads(core, at=2)  # type: ignore[assignment]
            got: list[tuple[str, float]] = []
            t0 = time.monotonic()

            async def watch() -> None:
                async for event in core.watch("t", job.id):
                    got.append((pb.EventType.Name(event.type), time.monotonic() - t0))
                    core.hub.notify(job.id)  # a wake-up with nothing new behind it: the watcher reads again
                    if len(got) == 2:
                        return

            await asyncio.wait_for(watch(), 10)
            assert [name for name, _ in got] == ["EVENT_QUEUED", "EVENT_STAGE"]  # "started" is a stage event
            assert got[1][1] < WATCH_POLL_S / 2, got  # woken, not found by the next poll
        finally:
            core.store = core.store.store if isinstance(core.store, EventAfterReads) else core.store
            await core.stop()

    asyncio.run(scenario())
