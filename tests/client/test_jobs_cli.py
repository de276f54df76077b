"""``nbvh submit`` / ``nbvh jobs`` as subprocesses against a real server (what a pipeline TD runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from nbvh.server.app import BackgroundServer
from nbvh.server.auth import create_token
from nbvh.server.config import ServerConfig
from nbvh.server.store.jobs import JobStore

pytestmark = pytest.mark.slow


def nbvh(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "nbvh.client.cli", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_submit_wait_download_and_jobs_commands(tmp_path):
    from tests.support.assets import write_test_glb

    asset = write_test_glb(tmp_path / "cli.glb", seed=31)
    data = tmp_path / "data"
    data.mkdir()
    token = create_token(JobStore(f"sqlite:///{data / 'jobs.sqlite'}"), "pipeline").secret
    config = tmp_path / "config.toml"
    with BackgroundServer(ServerConfig(data_dir=data, grpc_port=0, http_port=-1, worker_threads=1)) as server:
        config.write_text(f'[default]\nserver = "{server.grpc_target}"\ntoken = "{token}"\n')
        env = {**os.environ, "NBVH_CONFIG": str(config)}
        for name in ("NBVH_SERVER", "NBVH_TOKEN", "NBVH_PROFILE"):
            env.pop(name, None)
        out = tmp_path / "cli.nbvh"
        done = nbvh(
            "submit",
            str(asset),
            "--preset",
            "tiny",
            "--steps",
            "30",
            "--label",
            "shot=sq1",
            "--wait",
            "-o",
            str(out),
            "--json",
            "-q",
            env=env,
        )
        assert done.returncode == 0, done.stderr
        job = json.loads(done.stdout)
        assert job["state"] == "SUCCEEDED" and out.stat().st_size == int(job["bundle"]["size"])
        assert "sha256 verified" in done.stderr

        listed = nbvh("jobs", "list", "--filter", "label.shot=sq1", "--json", env=env)
        assert [j["id"] for j in json.loads(listed.stdout)] == [job["id"]]
        shown = json.loads(nbvh("jobs", "show", job["id"], env=env).stdout)
        assert shown["bundle"]["sha256"] == job["bundle"]["sha256"]
        report = nbvh("jobs", "report", job["id"], "-o", str(tmp_path / "report"), env=env)
        assert report.returncode == 0 and (tmp_path / "report" / "preview.png").is_file()
        watch = nbvh("jobs", "watch", job["id"], "-q", env=env)
        assert watch.returncode == 0 and "done" in watch.stderr
        again = nbvh("jobs", "download", job["id"], "-o", str(tmp_path), "-q", env=env)
        assert (tmp_path / f"{job['id']}.nbvh").read_bytes() == out.read_bytes(), again.stderr

        queued = nbvh("submit", str(asset), "--preset", "tiny", "--steps", "100000", env=env)
        job_id = queued.stdout.strip()
        bounded = nbvh("jobs", "watch", job_id, "-q", "--timeout", "2", env=env)
        assert bounded.returncode == 4 and "gave up watching after 2 s" in bounded.stderr, bounded.stderr
        assert nbvh("jobs", "cancel", job_id, env=env).returncode == 0
        failed = nbvh("jobs", "watch", job_id, "-q", env=env)
        assert failed.returncode == 1 and "CANCELLED" in failed.stderr
        assert nbvh("jobs", "delete", job_id, env=env).returncode == 0
        missing = nbvh("jobs", "show", job_id, env=env)
        assert missing.returncode == 2 and "NOT_FOUND" in missing.stderr

        # A wrong token from the environment beats the config file and is refused with a clear message.
        refused = nbvh("jobs", "list", env={**env, "NBVH_TOKEN": "nbvh_wrong"})
        assert refused.returncode == 2 and "UNAUTHENTICATED" in refused.stderr
        bad = nbvh("submit", str(asset), "--lods", "9", env=env)
        assert bad.returncode == 2 and "spec.lods" in bad.stderr
