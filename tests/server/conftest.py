"""Fixtures of the service tests: real servers in-process (BackgroundServer) or as subprocesses."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import pytest

from nbvh.server.app import BackgroundServer, Endpoints
from service_fixtures import ServerProcess, fast_config, write_test_glb


@pytest.fixture(scope="session")
def test_glb(tmp_path_factory) -> Path:
    return write_test_glb(tmp_path_factory.mktemp("assets") / "parts.glb")


@pytest.fixture
def server(tmp_path) -> Iterator[Endpoints]:
    """An in-process open server (no tokens) on loopback."""
    with BackgroundServer(fast_config(tmp_path / "data")) as endpoints:
        yield endpoints


@pytest.fixture
def server_process(tmp_path) -> Iterator[ServerProcess]:
    proc = ServerProcess(tmp_path / "data")
    try:
        yield proc
    finally:
        proc.stop()
