"""Helpers of the service tests (imported by conftest.py and by test modules as ``service_fixtures``): procedural
assets, a fast server configuration and ``ServerProcess``, an ``nbvh-server serve`` child process that a test can
kill and restart on the same data folder."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import trimesh

from nbvh.server.config import ServerConfig

REPO = Path(__file__).resolve().parents[2]


def write_test_glb(path: Path, seed: int = 0, subdivisions: int = 3) -> Path:
    """A small two-part scene (sphere + box, a few thousand triangles) that a tiny job trains in seconds.
    ``seed`` moves the parts, so different seeds give different asset bytes (no cache hits between them)."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.6)
    sphere.apply_translation(rng.uniform(-0.2, 0.2, 3))
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.7))
    box.apply_translation((1.0, 0.0, 0.0) + rng.uniform(-0.1, 0.1, 3))
    scene = trimesh.Scene([sphere, box])
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.export(path)
    return path


TINY_SPEC = dict(preset="tiny", steps=40)


def fast_config(data_dir: Path, **overrides) -> ServerConfig:
    config = ServerConfig(data_dir=data_dir, grpc_port=0, http_port=0, preview=True, workers=1, worker_threads=1)
    for key, value in overrides.items():
        setattr(config, key, value)
    return config



class ServerProcess:
    """``nbvh-server serve`` as a child process on a data folder that outlives it (for kill / restart tests)."""

    def __init__(self, data_dir: Path, *extra: str, env: Optional[dict[str, str]] = None):
        self.data_dir = data_dir
        self.extra = list(extra)
        self.env = {**os.environ, **(env or {})}
        self.proc: Optional[subprocess.Popen] = None
        self.grpc_port = self.http_port = 0
        self.log = data_dir.parent / f"{data_dir.name}-server.log"

    def start(self, timeout: float = 60.0) -> "ServerProcess":
        ports = self.data_dir.parent / f"{self.data_dir.name}-ports.json"
        ports.unlink(missing_ok=True)
        # The same ports again after a restart, so clients reconnect to the same address.
        grpc_port, http_port = str(self.grpc_port or 0), str(self.http_port or 0)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nbvh.server.cli", "serve", "--data-dir", str(self.data_dir), "--grpc-port",
             grpc_port, "--http-port", http_port, "--ports-file", str(ports), "--workers", "1", "--worker-threads",
             "1", *self.extra], stdout=open(self.log, "ab"), stderr=subprocess.STDOUT, env=self.env, cwd=REPO)
        deadline = time.monotonic() + timeout
        while not ports.exists():
            if self.proc.poll() is not None:
                raise RuntimeError(f"nbvh-server exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"nbvh-server did not start:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.05)
        bound = json.loads(ports.read_text())
        self.grpc_port, self.http_port = bound["grpc"], bound["http"]
        return self

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (as in a crash or an OOM kill)."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

