"""Real Redis and MinIO servers for the distributed-mode tests, on loopback, in temporary folders.

``RedisServer`` can be stopped and started again on the same port and data (append-only file, fsync always), as
a broker restart does; ``MinioServer`` is an S3-compatible store with one bucket. Binaries: ``redis-server`` from
PATH (Debian's redis-server, installed by .ci/run) and ``minio`` from $NBVH_MINIO, PATH or build/tools/bin (built
from its Go module by .ci/run); tests skip, saying which is missing, without them.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Optional

import pytest

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on {port}:\n{log.read_text()[-3000:]}")


def _stop(proc: Optional[subprocess.Popen], sig: int = signal.SIGTERM) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class RedisServer:
    def __init__(self, folder: Path):
        binary = shutil.which("redis-server")
        if binary is None:
            pytest.skip("redis-server is not installed (.ci/run installs Debian's redis-server)")
        self.binary, self.folder, self.port = binary, folder, free_port()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.proc: Optional[subprocess.Popen] = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> "RedisServer":
        log = self.folder / "redis.log"
        self.proc = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--protected-mode", "no"],
            stdout=open(log, "ab"), stderr=subprocess.STDOUT)
        wait_for_port(self.port, self.proc, log)
        return self

    def stop(self) -> None:
        _stop(self.proc)


class MinioServer:
    USER, PASSWORD, BUCKET = "nbvhtest", "nbvhtest-secret-key", "nbvh-test"

    def __init__(self, folder: Path):
        candidates = [os.environ.get("NBVH_MINIO"), shutil.which("minio"), str(REPO / "build/tools/bin/minio")]
        binary = next((c for c in candidates if c and Path(c).is_file()), None)
        if binary is None:
            pytest.skip("minio is not built (.ci/run builds it from its Go module into build/tools/bin)")
        self.binary, self.folder, self.port = binary, folder, free_port()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.proc: Optional[subprocess.Popen] = None

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def env(self) -> dict[str, str]:
        return {"AWS_ACCESS_KEY_ID": self.USER, "AWS_SECRET_ACCESS_KEY": self.PASSWORD,
                "AWS_DEFAULT_REGION": "us-east-1"}

    def start(self) -> "MinioServer":
        log = self.folder.parent / "minio.log"
        env = {**os.environ, "MINIO_ROOT_USER": self.USER, "MINIO_ROOT_PASSWORD": self.PASSWORD,
               "MINIO_BROWSER": "off", "MINIO_UPDATE": "off"}
        self.proc = subprocess.Popen([self.binary, "server", str(self.folder), "--address",
                                      f"127.0.0.1:{self.port}", "--quiet"], stdout=open(log, "ab"),
                                     stderr=subprocess.STDOUT, env=env)
        wait_for_port(self.port, self.proc, log)
        client = self.client()
        deadline = time.monotonic() + 60
        while True:
            try:
                client.create_bucket(Bucket=self.BUCKET)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        return self

    def client(self):
        import boto3
        from botocore.config import Config

        return boto3.client("s3", endpoint_url=self.endpoint, aws_access_key_id=self.USER,
                            aws_secret_access_key=self.PASSWORD, region_name="us-east-1",
                            config=Config(s3={"addressing_style": "path"}))

    def keys(self, prefix: str = "") -> list[str]:
        pages = self.client().get_paginator("list_objects_v2").paginate(Bucket=self.BUCKET, Prefix=prefix)
        return [o["Key"] for page in pages for o in page.get("Contents", [])]

    def stop(self) -> None:
        _stop(self.proc)


class WorkerProcess:
    """``nbvh-worker serve`` as a child process group (so a test can kill it and its job process at once)."""

    def __init__(self, folder: Path, broker_url: str, name: str, queues: str = "cpu"):
        self.folder, self.broker_url, self.name, self.queues = folder, broker_url, name, queues
        self.folder.mkdir(parents=True, exist_ok=True)
        self.proc: Optional[subprocess.Popen] = None

    def start(self) -> "WorkerProcess":
        import sys

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nbvh.worker.cli", "serve", "--broker-url", self.broker_url, "--queues",
             self.queues, "--threads", "1", "--scratch-dir", str(self.folder / "scratch"), "--name", self.name],
            stdout=open(self.folder / "worker.log", "ab"), stderr=subprocess.STDOUT, cwd=REPO,
            start_new_session=True, env={**os.environ, "NBVH_WORKER_HEARTBEAT_S": "1", "NBVH_WORKER_CLAIM_TTL_S": "4"})
        return self

    def kill(self) -> None:
        """SIGKILL to the whole group: the worker, and the job process it runs."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=60)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
