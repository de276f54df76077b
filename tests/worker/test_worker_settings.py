"""``nbvh-worker serve`` settings: defaults, then NBVH_WORKER_* variables, then flags."""

from __future__ import annotations

from pathlib import Path

from nbvh.worker.jobs.worker_settings import WorkerSettings


def test_environment_then_flags(monkeypatch):
    assert WorkerSettings.from_env().warm_runner is True
    for raw, expected in (("0", False), ("false", False), ("off", False), ("1", True), ("yes", True)):
        monkeypatch.setenv("NBVH_WORKER_WARM_RUNNER", raw)
        assert WorkerSettings.from_env().warm_runner is expected
    monkeypatch.setenv("NBVH_WORKER_THREADS", "3")
    monkeypatch.setenv("NBVH_WORKER_SCRATCH_DIR", "/tmp/nbvh-scratch-test")
    settings = WorkerSettings.from_env(warm_runner=True, queues="gpu")
    assert (settings.threads, settings.scratch_dir, settings.warm_runner, settings.queues) == (
        3,
        Path("/tmp/nbvh-scratch-test"),
        True,
        "gpu",
    )
