"""Job processes forked from the warm fork server (``nbvh-worker serve``'s default): a real ``runner.main`` in a
process of its own session, its events on the pipe, its output in the log, and no life beyond the worker's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from nbvh.worker.jobs.runner import EXIT_JOB_FAILED, JobFiles
from nbvh.worker.jobs.warm import WarmRunner
from tests.support.assets import write_test_glb

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def job_dir(root: Path, steps: int, spec: dict | None = None) -> Path:
    folder = root / f"job-{steps}"
    folder.mkdir(parents=True)
    asset = write_test_glb(root / f"asset-{steps}.glb", seed=steps)
    JobFiles(
        job_id="j",
        upload=str(asset),
        filename="asset.glb",
        root_file="",
        threads=1,
        preview=False,
        spec_json=json.dumps(spec if spec is not None else {"preset": "tiny", "steps": steps}),
    ).save(folder)
    return folder


def read_events(fd: int, on_first=None) -> list[dict]:
    with os.fdopen(fd, "r") as lines:
        events = [json.loads(lines.readline())]
        if on_first:
            on_first()
        return events + [json.loads(line) for line in lines if line.strip()]


def alive(pid: int) -> bool:
    """Running (a zombie waiting to be reaped by whoever adopted it counts as dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def test_a_warm_job_runs_in_its_own_session_and_reports_on_its_pipe(tmp_path):
    runner = WarmRunner()
    runner.warm_up()
    folder = job_dir(tmp_path, 30)
    started = time.monotonic()
    job = runner.start(folder, folder / "worker.log")
    sessions = []
    events = read_events(job.events_fd, lambda: sessions.append(os.getsid(job.pid)))
    assert sessions == [job.pid]  # its own session: the worker kills its whole group
    assert job.wait() == 0, (folder / "worker.log").read_text()[-2000:]
    assert events[0]["type"] == "stage" and events[-1]["type"] == "done" and Path(events[-1]["bundle"]).is_file()
    assert any(e["type"] == "progress" for e in events)
    took = time.monotonic() - started

    bad = job_dir(tmp_path, 31, spec={"preset": "no-such-preset"})
    failing = runner.start(bad, bad / "worker.log")
    assert read_events(failing.events_fd)[-1]["code"] == "INVALID_SPEC"
    assert failing.wait() == EXIT_JOB_FAILED

    long = job_dir(tmp_path, 100_000)
    killed = runner.start(long, long / "worker.log")
    os.killpg(killed.pid, signal.SIGKILL)  # what cancel and timeout do
    assert killed.wait() == -signal.SIGKILL
    os.close(killed.events_fd)
    print(f"warm job of 30 steps: {took:.2f} s from start to exit")


def test_a_warm_job_dies_with_its_worker(tmp_path):
    """SIGKILL to the worker process alone (not its group): its job process must not train on as an orphan."""
    folder = job_dir(tmp_path, 100_000)
    owner = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import time
        from pathlib import Path
        from nbvh.worker.jobs.warm import WarmRunner
        job = WarmRunner().start(Path({str(folder)!r}), Path({str(folder / "worker.log")!r}))
        with open(job.events_fd) as events:
            events.readline()  # the job is running
            print(job.pid, flush=True)
            time.sleep(600)
        """),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        pid = int(owner.stdout.readline())
        assert alive(pid)
        owner.kill()
        owner.wait()
        deadline = time.monotonic() + 20
        while alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(pid), "the job process outlived its worker"
    finally:
        if owner.poll() is None:
            owner.kill()
