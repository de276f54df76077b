"""Both dispatchers are ``Dispatcher``s: built from one ``DispatchContext``, with the protocol's methods under
the same signatures, so ``ServiceCore`` never needs to know which one it has."""

from __future__ import annotations

import inspect

import pytest

from nbvh.server.config import ServerConfig
from nbvh.server.dispatch import DispatchContext, Dispatcher, make_dispatcher
from nbvh.server.dispatch.local import LocalDispatcher
from nbvh.server.events import EventHub
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.store.blobs import LocalBlobStore
from nbvh.server.store.jobs import JobStore
from nbvh.worker.intake import PackageLimits

MEMBERS = [name for name in vars(Dispatcher) if not name.startswith("_")]


def celery_dispatcher():
    pytest.importorskip("celery")
    pytest.importorskip("redis")
    from nbvh.server.dispatch.celery import CeleryDispatcher

    return CeleryDispatcher


def context(tmp_path, **config) -> DispatchContext:
    return DispatchContext(
        JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite'}"),
        LocalBlobStore(tmp_path / "blobs"),
        EventHub(),
        ServiceMetrics(),
        ServerConfig(data_dir=tmp_path, **config),
        PackageLimits(),
    )


def test_the_protocol_names_what_the_core_uses():
    assert set(MEMBERS) == {"has_gpu", "start", "stop", "ready", "submit", "cancel", "forget"}


@pytest.mark.parametrize("kind", ["local", "celery"])
def test_each_dispatcher_implements_every_member_with_the_protocol_signature(kind):
    cls = LocalDispatcher if kind == "local" else celery_dispatcher()
    for name in MEMBERS:
        expected, actual = inspect.getattr_static(Dispatcher, name), inspect.getattr_static(cls, name)
        if isinstance(expected, property):
            assert isinstance(actual, property), f"{cls.__name__}.{name} is not a property"
            expected, actual = expected.fget, actual.fget
        assert inspect.signature(actual) == inspect.signature(expected), f"{cls.__name__}.{name}"
        assert inspect.iscoroutinefunction(actual) == inspect.iscoroutinefunction(expected), f"{cls.__name__}.{name}"
    assert list(inspect.signature(cls.__init__).parameters) == ["self", "context"]


def test_the_configuration_picks_the_dispatcher(tmp_path):
    embedded = context(tmp_path)
    assert type(make_dispatcher(embedded)) is LocalDispatcher
    distributed = context(tmp_path, broker_url="redis://127.0.0.1:1/0")
    assert type(make_dispatcher(distributed)) is celery_dispatcher()  # built without connecting
    for c in (embedded, distributed):
        c.store.close()
