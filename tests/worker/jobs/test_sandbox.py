"""``sandbox.enter`` in a real child process: no network, the job user, the private folder, the limits' codes."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from nbvh.worker.jobs import sandbox
from nbvh.worker.jobs.sandbox import Sandbox

CHILD = """
import importlib.util, json, os, socket, sys
from pathlib import Path
spec = importlib.util.spec_from_file_location("sandbox", os.environ["NBVH_SANDBOX_MODULE"])
module = sys.modules["sandbox"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)  # by path: the system Python runs it too, without the venv
Sandbox, enter = module.Sandbox, module.enter
box, job_dir, port = Sandbox.from_json(json.loads(sys.argv[1])), Path(sys.argv[2]), int(sys.argv[3])
enter(box, job_dir)
seen = {"uid": os.getuid(), "cwd": os.getcwd(), "tmp": os.environ["TMPDIR"]}
try:
    socket.create_connection(("127.0.0.1", port), timeout=5).close()
    seen["connect"] = "connected"
except OSError as exc:
    seen["connect"] = type(exc).__name__
for name, path in (("job_dir", job_dir / "out.txt"), ("elsewhere", Path(sys.argv[4]) / "escape.txt")):
    try:
        path.write_text("x")
        seen[name] = "written"
    except OSError as exc:
        seen[name] = type(exc).__name__
print(json.dumps(seen))
"""


def enter_in_child(box: Sandbox, job_dir: Path, port: int, elsewhere: Path, python: str = sys.executable) -> dict:
    done = subprocess.run(
        [python, "-c", CHILD, json.dumps(box.to_json()), str(job_dir), str(port), str(elsewhere)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "NBVH_SANDBOX_MODULE": sandbox.__file__},
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture
def listener():
    with socket.create_server(("127.0.0.1", 0)) as server:
        yield server.getsockname()[1]


def test_the_job_process_cannot_reach_a_loopback_listener(tmp_path, listener):
    if not sandbox.network_namespace_allowed():
        pytest.skip("this kernel or these privileges refuse unshare(CLONE_NEWNET)")
    assert enter_in_child(Sandbox(), tmp_path, listener, tmp_path)["connect"] == "connected"  # the control
    seen = enter_in_child(Sandbox(network=True), tmp_path, listener, tmp_path)
    assert seen["connect"] in ("OSError", "ConnectionRefusedError") and seen["cwd"] == str(tmp_path)
    assert seen["tmp"] == str(tmp_path / "tmp")


@pytest.mark.skipif(os.geteuid() != 0, reason="switching to the job user needs root")
def test_as_root_the_job_runs_as_nobody_and_writes_only_its_folder(listener):
    # A folder the job user can reach (pytest's tmp_path under /tmp/pytest-of-root is mode 700).
    with tempfile.TemporaryDirectory(prefix="nbvh-sandbox-") as root:
        os.chmod(root, 0o711)
        job_dir, elsewhere = Path(root) / "job", Path(root) / "other"
        job_dir.mkdir()
        elsewhere.mkdir(mode=0o755)
        (job_dir / "job.json").write_text("{}")
        python = sys.executable
        if not sandbox.effective(Sandbox(user="nobody"), job_dir).user:
            # This interpreter is out of nobody's reach (a Python under /root): the sandbox would leave the user
            # out, so the switch itself is checked in the system Python, which nobody can read.
            python = shutil.which("python3", path="/usr/bin:/bin") or pytest.skip("nobody cannot reach a Python")
        seen = enter_in_child(Sandbox(user="nobody"), job_dir, listener, elsewhere, python)
        assert seen["uid"] == 65534 and seen["job_dir"] == "written" and seen["elsewhere"] == "PermissionError"
        assert (job_dir / "job.json").stat().st_uid == 65534


def test_a_user_that_cannot_reach_the_work_folder_is_left_out(tmp_path):
    hidden = tmp_path / "hidden"
    hidden.mkdir(mode=0o700)
    assert sandbox.effective(Sandbox(user="nobody"), hidden / "jobs").user == ""


def test_each_limit_has_its_own_message():
    box = Sandbox(memory_mb=100, cpu_s=5, file_size_mb=1, open_files=64)
    try:
        raise ValueError("wrapped") from MemoryError()
    except ValueError as exc:
        assert (sandbox.limit_of_exception(exc, box) or "").startswith("memory limit")
    assert (sandbox.limit_of_exception(OSError(27, "File too large"), box) or "").startswith("file size limit")
    assert (sandbox.limit_of_exception(OSError(24, "Too many open files"), box) or "").startswith("open files")
    assert (sandbox.limit_of_exit(-24, box) or "").startswith("cpu time limit")  # SIGXCPU
    assert sandbox.limit_of_exit(-9, box) is None and sandbox.limit_of_exception(ValueError("x"), box) is None


OPEN_FILES_BOMB = 5
"""A warm fork starts with its standard streams, its events pipe and its log open: at 5 the job's first open of
the upload fails. 12 left room for a run that opens few files (seen in CI: the job succeeded)."""


@pytest.mark.slow
@pytest.mark.parametrize(
    ("warm", "spec", "box", "limit"),
    [
        (False, {"preset": "tiny", "steps": 1000000}, Sandbox(cpu_s=6), "cpu time limit"),
        (True, {"preset": "tiny", "steps": 40}, Sandbox(open_files=OPEN_FILES_BOMB), "open files limit"),
    ],
    ids=["fresh-cpu", "warm-open-files"],
)
def test_a_job_process_past_a_limit_fails_with_resource_exhausted(tmp_path, warm, spec, box, limit):
    from nbvh.worker.jobs.process import JobProcess, RunIdentity, launcher
    from nbvh.worker.jobs.runner import JobFiles
    from tests.support.assets import write_test_glb

    asset = write_test_glb(tmp_path / "asset.glb")
    folder = tmp_path / "job"
    folder.mkdir()
    JobFiles(
        job_id="j",
        upload=str(asset),
        filename="asset.glb",
        spec_json=json.dumps(spec),
        threads=1,
        preview=False,
        sandbox=box.to_json(),
    ).save(folder)
    outcome = JobProcess(launcher(warm), folder, RunIdentity("j", "1"), lambda event: None).wait(timeout=300)
    assert outcome.WhichOneof("kind") == "failed", outcome
    assert outcome.failed.code == "RESOURCE_EXHAUSTED" and outcome.failed.message.startswith(limit), outcome
