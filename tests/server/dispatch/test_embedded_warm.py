"""The embedded server forks its jobs from the warm fork server (``warm_runner``, the default), as
``nbvh-worker serve`` does; ``--no-warm-runner`` starts a fresh interpreter per job."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from nbvh.server.cli import build_parser, config_from_args
from nbvh.server.config import ServerConfig
from tests.support.assets import write_test_glb
from tests.support.service import TINY_SPEC, fast_config

pytestmark = pytest.mark.slow


def parent_pid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_warm_is_the_default_and_a_flag_turns_it_off(monkeypatch):
    monkeypatch.delenv("NBVH_SERVER_WARM_RUNNER", raising=False)
    assert ServerConfig().warm_runner is True
    assert config_from_args(build_parser().parse_args(["serve"])).warm_runner is True
    assert config_from_args(build_parser().parse_args(["serve", "--no-warm-runner"])).warm_runner is False
    monkeypatch.setenv("NBVH_SERVER_WARM_RUNNER", "0")
    assert ServerConfig.from_env().warm_runner is False


@pytest.mark.parametrize("warm", [True, False], ids=["warm", "fresh"])
def test_each_job_process_comes_from_the_runner_the_server_was_told(tmp_path, warm):
    asset = write_test_glb(tmp_path / "a.glb", seed=81)
    background = BackgroundServer(fast_config(tmp_path / "data", warm_runner=warm))
    with background as server, Client(server.grpc_target) as client:
        dispatcher = background.server.core.dispatcher
        job = client.submit(asset, **TINY_SPEC)
        deadline = time.monotonic() + 120
        while (process := dispatcher._running.get(job.id)) is None:
            assert time.monotonic() < deadline and not client.get(job.id).done, "the job never ran"
            time.sleep(0.01)
        parent = parent_pid(process.process.pid)
        if warm:  # forked by the fork server, a child of this (the server's) process
            assert parent != os.getpid() and parent_pid(parent) == os.getpid()
        else:  # a run-job interpreter this process started itself
            assert parent == os.getpid()
        done = client.wait(job.id)
        assert done.state == pb.SUCCEEDED and done.attempts == 1 and done.run_id.startswith("1-")


class SlowLauncher:
    """The server's own launcher, slowed so that a test can act while a job process is being started."""

    def __init__(self, inner, delay_s: float):
        import threading

        self.inner, self.delay_s = inner, delay_s
        self.pids: list[int] = []
        self.entered = threading.Event()

    def start(self, job_dir, log_path):
        self.entered.set()
        time.sleep(self.delay_s)
        handle = self.inner.start(job_dir, log_path)
        self.pids.append(handle.pid)
        return handle


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_a_stop_during_a_launch_leaves_no_job_process(tmp_path):
    """A cancel and a shutdown that arrive while the job process is being started: the process must not outlive
    the server (it did: nothing had it in hand to stop, and the exiting interpreter waited on it)."""
    asset = write_test_glb(tmp_path / "long.glb", seed=82)
    background = BackgroundServer(fast_config(tmp_path / "data"))
    with background as server, Client(server.grpc_target) as client:
        dispatcher = background.server.core.dispatcher
        slow = SlowLauncher(dispatcher._launcher, delay_s=1.5)
        dispatcher._launcher = slow
        job = client.submit(asset, preset="tiny", steps=100_000)
        assert slow.entered.wait(60), "the job's launch never began"
        client.cancel(job.id)
    deadline = time.monotonic() + 10
    while not slow.pids:  # a stop that did not wait for the launch returns first; the process comes after
        assert time.monotonic() < deadline, "the launch never finished"
        time.sleep(0.05)
    while any(alive(pid) for pid in slow.pids):
        assert time.monotonic() < deadline, f"job process {slow.pids} outlived the server"
        time.sleep(0.05)
