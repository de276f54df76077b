"""nbvh.server.dispatch: runs queued jobs. ``local`` runs each job in a process on this machine (the embedded
default); ``celery`` sends them to ``nbvh-worker serve`` processes through Redis. Both implement
``protocol.Dispatcher`` over one ``protocol.DispatchContext`` and record runs with ``runs.RunRecorder``."""

from __future__ import annotations

from nbvh.server.dispatch.protocol import DispatchContext, Dispatcher


def make_dispatcher(context: DispatchContext) -> Dispatcher:
    """The distributed dispatcher when the configuration names a broker, else the embedded one. Each is imported
    only when chosen: the embedded server needs neither Redis nor Celery."""
    if context.config.broker_url:
        from nbvh.server.dispatch.celery import CeleryDispatcher

        return CeleryDispatcher(context)
    from nbvh.server.dispatch.local import LocalDispatcher

    return LocalDispatcher(context)


__all__ = ["DispatchContext", "Dispatcher", "make_dispatcher"]
