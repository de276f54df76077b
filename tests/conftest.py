"""Fixtures shared by the whole test tree."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from nbvh.client.query.traversal import CutTree
from tests.support.assets import write_test_glb
from tests.support.backends import PostgresServer, postgres_bindir, redis_server_binary
from tests.support.backends import minio_binary as find_minio
from tests.support.processes import MissingBinary
from tests.support.service import ONE_SLOT, ServerProcess, fast_config

if TYPE_CHECKING:
    from nbvh.server.app import Endpoints


def _random_cut_tree(rng, splits: int, lod_starts=()) -> CutTree:
    """A random cut tree: parents before children, children consecutive, parent box = union of its children's;
    LoD k begins after split lod_starts[k-1]."""
    child, lod, leaves = [0], [0], [0]
    for k in range(splits):
        parent = leaves.pop(int(rng.integers(len(leaves))))
        child[parent] = len(child)
        level = sum(k >= s for s in lod_starts)
        leaves += [len(child), len(child) + 1]
        child += [0, 0]
        lod += [level, level]
    n = len(child)
    centre, half = rng.uniform(-1, 1, (n, 3)), rng.uniform(0.15, 0.6, (n, 3))
    bmin, bmax = centre - half, centre + half
    for i in range(n - 1, -1, -1):
        if child[i]:
            c = child[i]
            bmin[i], bmax[i] = np.minimum(bmin[c], bmin[c + 1]), np.maximum(bmax[c], bmax[c + 1])
    return CutTree(bmin.astype(np.float32), bmax.astype(np.float32), np.array(child, np.int64), np.array(lod, np.int64))


@pytest.fixture(scope="session")
def random_cut_tree():
    """Factory ``random_cut_tree(rng, splits, lod_starts=())`` of random, well-formed cut trees."""
    return _random_cut_tree


# -- the service and its backing servers (their machinery: tests/support) ---------------------------------------------
def _or_skip(find):
    """``find()``'s binary, or a skip saying which one is missing and where it was looked for."""
    try:
        return find()
    except MissingBinary as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="session")
def test_glb(tmp_path_factory) -> Path:
    return write_test_glb(tmp_path_factory.mktemp("assets") / "parts.glb")


@pytest.fixture
def server(tmp_path) -> Iterator[Endpoints]:
    """An in-process open server (no tokens) on loopback."""
    from nbvh.server.app import BackgroundServer  # the whole server: imported by the tests that use one

    with BackgroundServer(fast_config(tmp_path / "data")) as endpoints:
        yield endpoints


@pytest.fixture
def server_process(tmp_path) -> Iterator[ServerProcess]:
    """``nbvh-server serve`` with one worker slot, not started yet: the test starts, kills and restarts it."""
    proc = ServerProcess(tmp_path / "data", *ONE_SLOT)
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="session")
def redis_binary() -> str:
    return _or_skip(redis_server_binary)


@pytest.fixture(scope="session")
def minio_binary() -> str:
    return _or_skip(find_minio)


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """A PostgreSQL server for this session, started when a test first asks for it, with one empty database
    (``postgres.url()``); ``postgres.create_database(name)`` makes more."""
    server = PostgresServer(_or_skip(postgres_bindir))
    try:
        server.start()
        yield server
    finally:
        server.cleanup()
