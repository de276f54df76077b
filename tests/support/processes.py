"""Child processes of a test or a benchmark: each in a session of its own, logging to a file, sent a signal when its
parent dies (even by SIGKILL), and stopped by the code that started it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


class MissingBinary(RuntimeError):
    """A server binary this harness needs is not installed; the message says which and where it was looked for."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


try:  # looked up here, not in the forked child: a child of a threaded parent must not load libraries
    _prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
except OSError:
    _prctl = None


def _parent_death_signal() -> None:
    """preexec_fn: SIGTERM this child when its parent dies, even by SIGKILL (Linux prctl PR_SET_PDEATHSIG). Runs
    after subprocess changed the user, which would otherwise clear it."""
    if _prctl is not None:
        _prctl(1, signal.SIGTERM, 0, 0, 0)


class Child:
    """One child process in a session of its own (Ctrl-C reaches only the parent, which stops its children in
    order), logging to ``log``.

    ``group``: signals go to the child's whole process group (it and whatever it started); otherwise to the child
    alone, which stops what it started itself (an ``nbvh-server`` and its job processes: a graceful stop is the
    server's to make). Either way whatever is left in the group once the child is gone is killed by ``stop``.
    """

    def __init__(self, label: str, log: Path, group: bool = True):
        self.label, self.log, self.group = label, log, group
        self.proc: subprocess.Popen | None = None

    def spawn(self, args: list[str], env: dict | None = None, cwd: Path | None = None, **kwargs) -> None:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                args,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=cwd,
                start_new_session=True,
                preexec_fn=_parent_death_signal,
                **kwargs,
            )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, chars: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"

    def check(self) -> None:
        """Raises, with the log's tail, when the child has exited."""
        if self.proc is not None and self.proc.poll() is not None:
            raise RuntimeError(f"{self.label} exited with status {self.proc.returncode}:\n{self.log_tail()}")

    def wait_for_port(self, port: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.check()
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise TimeoutError(f"{self.label}: nothing listens on {port} after {timeout:.0f} s:\n{self.log_tail()}")

    def send(self, sig: int) -> None:
        """``sig`` to the child's group, or to the child alone (see ``group``)."""
        assert self.proc is not None
        try:
            if self.group:
                os.killpg(self.proc.pid, sig)
            else:
                self.proc.send_signal(sig)
        except ProcessLookupError:
            pass

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (as in a crash or an OOM kill)."""
        self.send(signal.SIGKILL)
        assert self.proc is not None
        self.proc.wait(timeout=30)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> None:
        """``sig``, SIGKILL after ``timeout``."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.send(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.send(signal.SIGKILL)
                self.proc.wait()
        else:  # the child is gone; a grandchild left in its group (a job process) is not
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
