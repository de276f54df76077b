"""The nbvh service on loopback: ``fast_config`` for an in-process (embedded) ``BackgroundServer``, and
``nbvh-server serve`` / ``nbvh-worker serve`` as child processes that a test can kill and start again."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

from tests.support.processes import REPO, Child

TINY_SPEC = dict(preset="tiny", steps=40)
"""A job that trains in seconds (``Client.submit`` keyword arguments)."""

ONE_SLOT = ("--workers", "1", "--worker-threads", "1", "--report-views", "0")
"""``nbvh-server serve`` arguments: one job at a time, on one thread, no report views (each costs a decimation and
renders; the tests of the report ask for them: a later ``--report-views`` wins)."""


def fast_config(data_dir: Path, **overrides):
    """A ``ServerConfig`` for an in-process server: ports chosen by the system, one worker slot on one thread, no
    report views (each costs a decimation and renders; the tests of the report ask for them)."""
    from nbvh.server.config import ServerConfig

    config = ServerConfig(
        data_dir=data_dir, grpc_port=0, http_port=0, preview=True, workers=1, worker_threads=1, report_views=0
    )
    for key, value in overrides.items():
        setattr(config, key, value)
    return config


class ServerProcess(Child):
    """``nbvh-server serve`` (``args`` after the data folder, ports and ports file) on a data folder that outlives
    it: ``kill`` and ``start`` again, as a crash and a restart do, on the same ports, so that clients reconnect to
    the same address. Its log and ports file lie beside the data folder. Signals go to the server alone: stopping
    its job processes is its own business (see ``Child``)."""

    def __init__(self, data_dir: Path, *args: str, env: dict[str, str] | None = None, label: str = "nbvh-server"):
        super().__init__(label, data_dir.parent / f"{data_dir.name}-server.log", group=False)
        self.data_dir, self.args = data_dir, list(args)
        self.env = {**os.environ, **(env or {})}
        self.grpc_port = self.http_port = 0

    def start(self, timeout: float = 60.0, ready: bool = False) -> ServerProcess:
        """Until the server has bound its ports; with ``ready``, until ``/readyz`` says its store, blob store and
        broker are reachable too. Raises, with the log's tail, when it exits or ``timeout`` passes first."""
        ports = self.data_dir.parent / f"{self.data_dir.name}-ports.json"
        ports.unlink(missing_ok=True)
        self.spawn(
            [
                sys.executable,
                "-m",
                "nbvh.server.cli",
                "serve",
                "--data-dir",
                str(self.data_dir),
                "--grpc-port",
                str(self.grpc_port),
                "--http-port",
                str(self.http_port),
                "--ports-file",
                str(ports),
                *self.args,
            ],
            env=self.env,
            cwd=REPO,
        )
        deadline = time.monotonic() + timeout
        while not ports.exists():
            self.check()
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"{self.label} did not start in {timeout:.0f} s:\n{self.log_tail()}")
            time.sleep(0.05)
        bound = json.loads(ports.read_text())
        self.grpc_port, self.http_port = bound["grpc"], bound["http"]
        while ready and not self._ready():
            self.check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.label} never became ready:\n{self.log_tail()}")
            time.sleep(0.1)
        return self

    def _ready(self) -> bool:
        import httpx

        try:
            return httpx.get(f"{self.url}/readyz", timeout=5).status_code == 200
        except httpx.HTTPError:
            return False

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def metrics(self) -> dict[str, float]:
        """The server's Prometheus samples, "name{label=value,...}" -> value."""
        import httpx
        from prometheus_client.parser import text_string_to_metric_families

        out = {}
        for family in text_string_to_metric_families(httpx.get(f"{self.url}/metrics", timeout=10).text):
            for s in family.samples:
                labels = ",".join(f"{k}={v}" for k, v in sorted(s.labels.items()))
                out[f"{s.name}{{{labels}}}" if labels else s.name] = s.value
        return out


class WorkerProcess(Child):
    """``nbvh-worker serve`` with the scratch folder and log in ``folder``. Signals go to its whole group: the
    worker, and the job process it runs (``kill`` takes both at once)."""

    def __init__(
        self,
        folder: Path,
        broker_url: str,
        name: str,
        queues: str = "cpu",
        threads: int = 1,
        env: dict[str, str] | None = None,
    ):
        super().__init__(f"worker {name}", folder / "worker.log")
        self.folder, self.broker_url, self.name, self.queues, self.threads = folder, broker_url, name, queues, threads
        self.env = {**os.environ, **(env or {})}
        self.spawned_at = self.ready_at = 0.0

    def start(self) -> WorkerProcess:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.spawned_at = time.time()
        self.spawn(
            [
                sys.executable,
                "-m",
                "nbvh.worker.cli",
                "serve",
                "--broker-url",
                self.broker_url,
                "--queues",
                self.queues,
                "--threads",
                str(self.threads),
                "--scratch-dir",
                str(self.folder / "scratch"),
                "--name",
                self.name,
            ],
            env=self.env,
            cwd=REPO,
        )
        return self

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Until Celery says the worker consumes (its "ready." log line); the time that took, from the spawn."""
        deadline = time.monotonic() + timeout
        marker = f"nbvh@{self.name} ready."
        while marker not in self.log_tail(1 << 20):
            self.check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.label} not ready after {timeout:.0f} s:\n{self.log_tail()}")
            time.sleep(0.05)
        self.ready_at = time.time()
        return self.ready_at - self.spawned_at

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60.0) -> None:
        """A warm shutdown: a running job finishes first (60 s at the most)."""
        super().stop(sig, timeout)
