"""Memory cgroup leaves per job (worker/jobs/cgroup_leaf.py) on this machine's real kernel: a job process that
allocates memory RLIMIT_DATA does not count (shared anonymous pages) past its leaf's limit is OOM-killed inside the
leaf, the JobProcess reports RESOURCE_EXHAUSTED rather than a crash, and every leaf is removed afterwards."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from nbvh.worker.jobs import cgroup_leaf, sandbox
from nbvh.worker.jobs.sandbox import Sandbox


def _parent() -> cgroup_leaf.LeafParent:
    try:
        return cgroup_leaf.leaf_parent()
    except cgroup_leaf.CgroupUnavailable as exc:
        pytest.skip(f"no memory cgroup this process may make leaves in: {exc.strerror}")


def test_flat_keyed_files_read_as_the_kernel_writes_them():
    v2_events = "low 0\nhigh 0\nmax 12\noom 1\noom_kill 1\noom_group_kill 0\n"
    assert cgroup_leaf.parse_flat_keyed(v2_events)["oom_kill"] == 1
    v1_control = "oom_kill_disable 0\nunder_oom 0\noom_kill 3\n"
    assert cgroup_leaf.parse_flat_keyed(v1_control) == {"oom_kill_disable": 0, "under_oom": 0, "oom_kill": 3}


def test_the_message_names_the_limit_and_the_peak():
    usage = cgroup_leaf.LeafUsage(oom_kills=1, peak_bytes=200 << 20)
    message = sandbox.limit_of_leaf(usage, Sandbox(memory_mb=200)) or ""
    assert message.startswith("memory limit: the kernel ended the job at its 200 MiB") and "peak 200 MiB" in message
    assert sandbox.limit_of_leaf(cgroup_leaf.LeafUsage(0, 1 << 20), Sandbox(memory_mb=200)) is None


# A job process: enters the sandbox from job.json, then maps shared anonymous memory (which RLIMIT_DATA does not
# count) and touches every page, reporting how far it got on its events pipe.
SHARED_MEMORY_JOB = """
import json, mmap, os, sys
from pathlib import Path
from nbvh.worker.jobs import sandbox
job_dir, fd, mib = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
sandbox.enter(sandbox.Sandbox.from_json(json.loads((job_dir / "job.json").read_text())["sandbox"]), job_dir)
block = mmap.mmap(-1, mib << 20, flags=mmap.MAP_SHARED | mmap.MAP_ANONYMOUS)
for offset in range(0, mib << 20, 4096):
    block[offset] = 1
os.write(fd, (json.dumps({"type": "failed", "code": "JOB_FAILED", "message": f"touched {mib} MiB"}) + "\\n").encode())
"""


class SharedMemoryLauncher:
    """Starts SHARED_MEMORY_JOB for ``mib`` MiB the way the fresh launcher starts a job (own session, events pipe)."""

    def __init__(self, mib: int) -> None:
        self.mib = mib

    def start(self, job_dir: Path, log_path: Path):
        from nbvh.worker.jobs.process import FreshJob

        read_fd, write_fd = os.pipe()
        with open(log_path, "ab") as log_file:
            process = subprocess.Popen(
                [sys.executable, "-c", SHARED_MEMORY_JOB, str(job_dir), str(write_fd), str(self.mib)],
                stdout=log_file,
                stderr=log_file,
                pass_fds=(write_fd,),
                start_new_session=True,
            )
        os.close(write_fd)
        return FreshJob(process, read_fd)


def _run(tmp_path: Path, limit_mb: int, touch_mb: int):
    from nbvh.worker.jobs.process import JobProcess, RunIdentity
    from nbvh.worker.jobs.runner import JobFiles

    wanted = Sandbox(memory_mb=limit_mb, memory_cgroup=True)
    box = sandbox.effective(wanted, tmp_path)
    if not box.cgroup:
        pytest.skip("this machine gives the starter no memory cgroup to make job leaves in")
    job = tmp_path / f"job{touch_mb}"
    job.mkdir()
    JobFiles(job_id="j", upload="", filename="", spec_json="{}", threads=1, preview=False, sandbox=box.to_json()).save(
        job
    )
    process = JobProcess(SharedMemoryLauncher(touch_mb), job, RunIdentity("j", "1"), lambda event: None)
    outcome = process.wait(timeout=120)
    leaf = cgroup_leaf.leaf_of(cgroup_leaf.LeafParent(box.cgroup, box.cgroup_version), process.process.pid)
    return outcome, leaf


def test_a_job_past_its_leaf_is_oom_killed_and_fails_resource_exhausted(tmp_path):
    _parent()
    outcome, leaf = _run(tmp_path, limit_mb=200, touch_mb=600)
    assert outcome.WhichOneof("kind") == "failed", outcome  # not "crashed": the kernel ended it for its memory
    assert outcome.failed.code == "RESOURCE_EXHAUSTED", outcome
    assert outcome.failed.message.startswith("memory limit: the kernel ended the job at its 200 MiB"), outcome
    assert not leaf.exists()


def test_a_job_within_its_leaf_runs_to_its_end_and_its_leaf_is_removed(tmp_path):
    _parent()
    outcome, leaf = _run(tmp_path, limit_mb=400, touch_mb=64)
    assert outcome.WhichOneof("kind") == "failed" and outcome.failed.message == "touched 64 MiB", outcome
    assert not leaf.exists()


def test_leaves_of_processes_that_are_gone_are_swept(tmp_path):
    parent = _parent()
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = cgroup_leaf.leaf_of(parent, int(done.stdout))  # a pid that has exited
    stale.mkdir()
    assert cgroup_leaf.sweep_stale_leaves(parent) >= 1 and not stale.exists()
