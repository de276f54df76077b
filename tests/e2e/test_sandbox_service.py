"""The job sandbox through the real service: memory, CPU and file-size bombs built by their specs, and a memory
bomb built from a legal asset file (10 kB of nested PointInstancers placing 40.5M triangles), end FAILED with
RESOURCE_EXHAUSTED naming the limit, while the server stays up and a normal job beside them succeeds."""

from __future__ import annotations

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from tests.support.assets import write_nested_instancer_usda, write_test_glb
from tests.support.service import TINY_SPEC, fast_config

pytestmark = pytest.mark.slow

BOMBS = {
    # 4M segments per training step: GiBs of activations, far past a 2500 MiB job (a tiny job needs ~1.2 GiB).
    "memory limit": dict(preset="tiny", steps=40, batch_size=4194304),
    # A million steps: minutes of CPU, past 10 CPU seconds (a tiny job uses 2 to 5).
    "cpu time limit": dict(preset="tiny", steps=1000000),
    # A 2^20-entry hash table: a bundle of several MiB, past a 1 MiB file.
    "file size limit": dict(preset="tiny", steps=40, table_log2=20),
}


def test_jobs_past_their_limits_fail_with_resource_exhausted_and_a_neighbour_succeeds(tmp_path):
    from nbvh.server.app import BackgroundServer

    config = fast_config(
        tmp_path / "data",
        workers=2,
        job_memory_limit_mb=2500,
        job_cpu_limit_s=10,
        job_file_size_mb=1,
        job_sandbox_user="",  # tmp_path is not reachable by nobody; tests/worker/jobs covers the user
    )
    with BackgroundServer(config) as server, Client(server.grpc_target) as client:
        bombs = {}
        for seed, (limit, spec) in enumerate(BOMBS.items()):
            asset = write_test_glb(tmp_path / f"bomb{seed}.glb", seed=seed)
            neighbour = client.submit(write_test_glb(tmp_path / f"ok{seed}.glb", seed=10 + seed), **TINY_SPEC)
            bombs[limit] = client.submit(asset, **spec)
            done = client.wait(neighbour.id, timeout_s=300)
            assert done.state == pb.SUCCEEDED, done.error  # ran beside the bomb, on the same server
        asset_bomb = write_nested_instancer_usda(tmp_path / "nested.usda", fanout=150, depth=3)
        bombs["memory limit (asset)"] = client.submit(asset_bomb, **TINY_SPEC)
        for limit, job in bombs.items():
            ended = client.wait(job.id, timeout_s=300)
            assert ended.state == pb.FAILED and ended.error.code == "RESOURCE_EXHAUSTED", (limit, ended.error)
            assert ended.error.message.startswith(limit.split(" (")[0]) and ended.attempts == 1, ended.error
        # Refused before the flattening allocated anything, with the figures rather than a bare "needed more".
        assert "40,500,000 triangles" in client.get(bombs["memory limit (asset)"].id).error.message
        assert client.get(bombs["memory limit"].id).state == pb.FAILED  # the server is still up and answering
