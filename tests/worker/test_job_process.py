"""``JobProcess``: one job process, fresh or forked warm, from its start to its typed outcome, as both the
embedded server and a distributed worker run it."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from nbvh.client.digest import file_sha256
from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.worker.jobs.process import FreshLauncher, JobProcess, RunIdentity, launcher
from nbvh.worker.jobs.runner import JobFiles
from nbvh.worker.jobs.warm import WarmRunner
from tests.support.assets import write_test_glb

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]

RUN = RunIdentity("job-1", "1-abc")


def job_dir(root: Path, name: str, spec: dict) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    asset = write_test_glb(root / f"{name}.glb", seed=len(name))
    JobFiles(
        job_id=RUN.job_id, upload=str(asset), filename="asset.glb", threads=1, preview=False, spec_json=json.dumps(spec)
    ).save(folder)
    return folder


class Collected:
    """``on_event``: what the reader thread passed on."""

    def __init__(self) -> None:
        self.events: list[wire.RunEvent] = []
        self.threads: set[str] = set()

    def __call__(self, event: wire.RunEvent) -> None:
        self.events.append(event)
        self.threads.add(threading.current_thread().name)


@pytest.mark.parametrize("warm", [False, True], ids=["fresh", "warm"])
def test_a_job_ends_with_its_results_hashed_and_its_bundle_described(tmp_path, warm):
    folder = job_dir(tmp_path, "ok", {"preset": "tiny", "steps": 30})
    seen = Collected()
    chosen = launcher(warm)
    assert isinstance(chosen, WarmRunner if warm else FreshLauncher)
    process = JobProcess(chosen, folder, RUN, seen)
    outcome = process.wait(timeout=300)
    assert wire.kind(outcome) == "done", outcome
    assert (outcome.job_id, outcome.run_id) == (RUN.job_id, RUN.run_id) and outcome.time.seconds > 0
    files = {f.name: f for f in outcome.done.files}
    assert outcome.done.files[0].name == wire.BUNDLE_NAME and wire.REPORT_NAME in files
    for f in outcome.done.files:
        assert file_sha256(Path(f.path)) == f.sha256 and Path(f.path).stat().st_size == f.size
    bundle = outcome.done.bundle
    assert bundle.sha256 == files[wire.BUNDLE_NAME].sha256 and bundle.size == files[wire.BUNDLE_NAME].size
    assert bundle.cut_nodes > 0 and bundle.triangles > 0 and 0 < bundle.hit_agreement <= 1
    kinds = [wire.kind(e) for e in seen.events]
    assert kinds[0] == "stage" and "progress" in kinds and set(kinds) == {"stage", "progress"}
    assert seen.events[0].stage.stage == pb.STAGE_IMPORTING and seen.threads == {"nbvh-job-job-1"}
    assert any(e.stage.stage == pb.STAGE_TRAINING for e in seen.events if wire.kind(e) == "stage")


def test_a_job_that_cannot_succeed_fails_with_its_code(tmp_path):
    folder = job_dir(tmp_path, "bad", {"preset": "no-such-preset"})
    outcome = JobProcess(launcher(True), folder, RUN, Collected()).wait(timeout=120)
    assert wire.kind(outcome) == "failed" and outcome.failed.code == "INVALID_SPEC"


def started_training(process_events: Collected, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not any(wire.kind(e) == "progress" for e in process_events.events):
        assert time.monotonic() < deadline, "the job never reported progress"
        time.sleep(0.05)


def test_stop_kills_the_job_and_names_the_reason(tmp_path):
    folder = job_dir(tmp_path, "long", {"preset": "tiny", "steps": 100_000})
    seen = Collected()
    process = JobProcess(launcher(True), folder, RUN, seen)
    started_training(seen)
    assert process.stop(wire.STOP_CANCEL, "by the client") is True
    assert process.stop(wire.STOP_SHUTDOWN) is False  # the first reason stands
    outcome = process.wait(timeout=60)
    assert wire.kind(outcome) == "stopped"
    assert (outcome.stopped.reason, outcome.stopped.message) == (wire.STOP_CANCEL, "by the client")
    assert process.stop(wire.STOP_CANCEL) is False  # ended


def test_the_deadline_stops_the_job_with_timeout(tmp_path):
    folder = job_dir(tmp_path, "slow", {"preset": "tiny", "steps": 100_000})
    outcome = JobProcess(launcher(True), folder, RUN, Collected(), deadline=time.monotonic() + 3.0).wait(timeout=60)
    assert wire.kind(outcome) == "stopped" and outcome.stopped.reason == wire.STOP_TIMEOUT


def test_a_job_process_killed_from_outside_crashed(tmp_path):
    folder = job_dir(tmp_path, "killed", {"preset": "tiny", "steps": 100_000})
    seen = Collected()
    process = JobProcess(FreshLauncher(), folder, RUN, seen)
    started_training(seen)
    os.kill(process.process.pid, signal.SIGKILL)  # the OOM killer, say
    outcome = process.wait(timeout=60)
    assert wire.kind(outcome) == "crashed"
    assert outcome.crashed.reason == "the job process was killed by signal SIGKILL"
