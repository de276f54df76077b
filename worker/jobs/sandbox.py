"""The sandbox of one job process: resource limits, no network, an unprivileged user, a private folder.

A job parses an untrusted upload with large native libraries (usd-core, trimesh/PIL, Embree). Whoever starts the
job (the embedded server's slots, ``nbvh-worker serve``) says what the sandbox is (:class:`Sandbox`, in
``job.json``); the job process enters it first thing (:func:`enter`, from ``runner.main``, in the fresh
interpreter and in a warm fork alike), before it opens the upload:

* ``RLIMIT_DATA`` (memory), ``RLIMIT_CPU`` (CPU seconds, SIGXCPU at the soft limit, SIGKILL a margin later),
  ``RLIMIT_FSIZE`` (largest file it may write) and ``RLIMIT_NOFILE`` (open files). ``RLIMIT_DATA`` rather than
  ``RLIMIT_AS``: PyTorch and oneDNN reserve large ``PROT_NONE`` ranges that a normal job never touches, which
  ``RLIMIT_AS`` counts and ``RLIMIT_DATA`` (private writable mappings: heap and anonymous mmaps) does not.
* A network namespace of its own (``unshare(CLONE_NEWNET)``: only a loopback device that is down). The job
  process does no network I/O in either mode: the distributed worker downloads the upload and uploads the
  results itself (``remote._run``), around the job process.
* With root, ``setgid``/``setuid`` to the job user (``nobody`` by default), the job folder chowned to it, and its
  working folder, ``TMPDIR`` and ``HOME`` inside the job folder, so it can write nowhere else the user cannot.

What a starter asks for is first checked against what this machine allows (:func:`effective`): a part the
kernel or the privileges refuse is logged once and left out, and the job runs without it.

How a limit shows at the end, and what the job's error then says (:func:`limit_of_exception`,
:func:`limit_of_exit`): ``RESOURCE_EXHAUSTED`` and which limit, from a ``MemoryError`` (or an allocator's
ENOMEM), SIGXCPU, EFBIG (Python ignores SIGXFSZ, so a write past ``RLIMIT_FSIZE`` fails with EFBIG) or EMFILE.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import functools
import logging
import os
import pwd
import resource
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("nbvh.worker.sandbox")

RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"
"""The job error code of a job that hit one of its sandbox's limits."""
CLONE_NEWNET = 0x40000000
CPU_MARGIN_S = 30
"""Seconds between SIGXCPU (the soft limit, which a job reports) and SIGKILL (the hard one)."""


@dataclass(frozen=True)
class Sandbox:
    """What a job process is confined to; a zero limit (or empty user) is not applied."""

    memory_mb: int = 0
    """``RLIMIT_DATA``, MiB."""
    cpu_s: int = 0
    """``RLIMIT_CPU`` soft limit, CPU seconds of all the job's threads together."""
    file_size_mb: int = 0
    """``RLIMIT_FSIZE``, MiB: the largest file the job may write."""
    open_files: int = 0
    """``RLIMIT_NOFILE``."""
    network: bool = False
    """Cut the network (a network namespace of its own)."""
    user: str = ""
    """Run as this user (name or uid) when started as root."""
    memory_cgroup: bool = False
    """Also hold ``memory_mb`` with a memory cgroup leaf of the job's own (:mod:`.cgroup_leaf`), where this machine
    lets the starter make one: it counts what ``RLIMIT_DATA`` does not (shared memory, child processes, native
    mappings), and an OOM kill then ends the job RESOURCE_EXHAUSTED instead of reading as a crash."""
    cgroup: str = ""
    """Set by :func:`effective`: the folder the job's leaf is made in ("" for none)."""
    cgroup_version: int = 0
    """Set by :func:`effective`: 1 or 2, the cgroup version of ``cgroup``."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Sandbox:
        return cls(**data)


def memory_share_mb(slots: int) -> int:
    """The default memory limit of one job: three quarters of the machine's memory, shared among ``slots`` jobs
    running at the same time (the rest is the server's, the page cache's and the fork server's)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return max(256, int(total * 0.75 / max(1, slots)) >> 20)


def cpu_budget_s(timeout_s: float, threads: int) -> int:
    """The default CPU limit: every thread busy for the whole job timeout, plus a minute."""
    return int(timeout_s * max(1, threads)) + 60


def effective(wanted: Sandbox, work_dir: Path) -> Sandbox:
    """``wanted`` less what this machine refuses (each refusal logged once per process): the network namespace
    where ``unshare`` is not permitted, the user where this process is not root, the user is unknown, or it
    could not reach ``work_dir``."""
    network, user = wanted.network, wanted.user
    if network and not network_namespace_allowed():
        _warn_once(
            "job sandbox: this kernel or these privileges refuse a network namespace (unshare CLONE_NEWNET needs "
            "CAP_SYS_ADMIN or user namespaces); job processes run with the network"
        )
        network = False
    if user:
        reason = _user_refused(user, work_dir)
        if reason:
            _warn_once(f"job sandbox: job processes run as this process's user: {reason}")
            user = ""
    cgroup, version = "", 0
    if wanted.memory_cgroup and wanted.memory_mb:
        parent = _leaf_parent()
        if isinstance(parent, str):
            _warn_once(f"job sandbox: job memory is held by RLIMIT_DATA alone: {parent}")
        else:
            cgroup, version = parent.path, parent.version
    applied = dataclasses.replace(wanted, network=network, user=user, cgroup=cgroup, cgroup_version=version)
    held = f"RLIMIT_DATA + cgroup v{version} {cgroup}" if cgroup else "RLIMIT_DATA"
    _say_once(
        logging.INFO,
        f"job sandbox: memory {applied.memory_mb or 'unlimited'} MiB ({held}), cpu {applied.cpu_s or 'unlimited'} s, "
        f"files up to {applied.file_size_mb or 'unlimited'} MiB, {applied.open_files or 'inherited'} open files, "
        f"network {'cut' if applied.network else 'kept'}, user {applied.user or 'unchanged'}",
    )
    return applied


_said: set[str] = set()


def _warn_once(message: str) -> None:
    _say_once(logging.WARNING, message)


def _say_once(level: int, message: str) -> None:
    if message not in _said:
        _said.add(message)
        log.log(level, "%s", message)


@functools.lru_cache(maxsize=1)
def _leaf_parent():
    """Where this starter's job leaves go (once per process: v2 moves the starter itself), or why none."""
    from nbvh.worker.jobs import cgroup_leaf  # not at the top: job processes load this module under a bare Python

    try:
        parent = cgroup_leaf.leaf_parent()
    except cgroup_leaf.CgroupUnavailable as exc:
        return exc.strerror or str(exc)
    cgroup_leaf.sweep_stale_leaves(parent)
    return parent


@functools.lru_cache(maxsize=1)
def network_namespace_allowed() -> bool:
    """Whether a child of this process may unshare its network namespace (tried in a throwaway child)."""
    probe = "from nbvh.worker.jobs.sandbox import _unshare_net; _unshare_net()"
    try:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def _user_refused(user: str, work_dir: Path) -> str:
    if os.geteuid() != 0:
        return f"not started as root, so it cannot switch to {user!r}"
    try:
        entry = _passwd(user)
    except KeyError:
        return f"no user {user!r} on this machine"
    # The job user must reach the job folder and the interpreter it imports from (a Python under /root is not).
    for needed in (work_dir, Path(sys.base_prefix), Path(sys.prefix), Path(os.__file__).parent):
        for folder in [needed, *needed.parents]:  # each must let the user through (x for others or its group)
            try:
                info = folder.stat()
            except FileNotFoundError:
                continue
            mode = info.st_mode
            if info.st_uid == entry.pw_uid or mode & 0o001 or (info.st_gid == entry.pw_gid and mode & 0o010):
                continue
            return f"{user!r} cannot reach {needed} ({folder} is mode {mode & 0o777:o})"
    return ""


def _passwd(user: str) -> pwd.struct_passwd:
    return pwd.getpwuid(int(user)) if user.isdigit() else pwd.getpwnam(user)


def _unshare_net() -> None:
    if hasattr(os, "unshare"):  # Python 3.12+
        os.unshare(CLONE_NEWNET)
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"unshare(CLONE_NEWNET): {os.strerror(code)}")


def enter(sandbox: Sandbox, job_dir: Path) -> None:
    """Confine this process (the job process, before it reads its upload). Raises OSError when a part
    :func:`effective` allowed fails now: a job must not run with less than its starter was told."""
    job_dir = Path(job_dir).resolve()  # a relative folder (a server on a relative data dir) is gone after chdir
    if sandbox.cgroup:  # first, as root: the leaf must hold everything the job allocates from here on
        from nbvh.worker.jobs import cgroup_leaf

        cgroup_leaf.enter_leaf(cgroup_leaf.LeafParent(sandbox.cgroup, sandbox.cgroup_version), sandbox.memory_mb << 20)
    _limit(resource.RLIMIT_DATA, sandbox.memory_mb << 20)
    if sandbox.cpu_s:
        used = resource.getrusage(resource.RUSAGE_SELF)  # a fresh interpreter's imports count against it too
        spent = int(used.ru_utime + used.ru_stime)
        _limit(resource.RLIMIT_CPU, spent + sandbox.cpu_s, spent + sandbox.cpu_s + CPU_MARGIN_S)
        signal.signal(signal.SIGXCPU, signal.SIG_DFL)
    _limit(resource.RLIMIT_FSIZE, sandbox.file_size_mb << 20)
    _limit(resource.RLIMIT_NOFILE, sandbox.open_files)
    if sandbox.network:
        _unshare_net()
    os.chdir(job_dir)
    tmp = job_dir / "tmp"
    tmp.mkdir(exist_ok=True)
    os.environ.update(TMPDIR=str(tmp), HOME=str(job_dir))
    if sandbox.user:
        entry = _passwd(sandbox.user)
        for folder, _, files in os.walk(job_dir):
            for name in [folder, *(os.path.join(folder, f) for f in files)]:
                os.chown(name, entry.pw_uid, entry.pw_gid, follow_symlinks=False)
        os.setgroups([])
        os.setgid(entry.pw_gid)
        os.setuid(entry.pw_uid)


def _limit(which: int, soft: int, hard: int | None = None) -> None:
    if soft <= 0:
        return
    _, current_hard = resource.getrlimit(which)
    hard = soft if hard is None else hard
    if current_hard != resource.RLIM_INFINITY:
        soft, hard = min(soft, current_hard), min(hard, current_hard)
    resource.setrlimit(which, (soft, hard))


# -- how a limit shows --------------------------------------------------------------------------------------------


def limit_of_exception(exc: BaseException, sandbox: Sandbox) -> str | None:
    """The user's message when ``exc`` (or what caused it) is this process hitting one of its limits."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        message = _limit_message(current, sandbox)
        if message:
            return message
        current = current.__cause__ or current.__context__
    return None


def _limit_message(exc: BaseException, sandbox: Sandbox) -> str | None:
    text = str(exc)
    if isinstance(exc, MemoryError) and getattr(exc, "refused_before_allocating", False):
        return f"memory limit: {text}"  # a check's own message, with the figures (this module imports nothing of ours)
    if isinstance(exc, MemoryError) or (isinstance(exc, OSError) and exc.errno == errno.ENOMEM):
        return memory_message(sandbox)
    if isinstance(exc, RuntimeError) and ("can't allocate memory" in text or "Cannot allocate memory" in text):
        return memory_message(sandbox)  # PyTorch's CPU allocator
    if isinstance(exc, OSError) and exc.errno == errno.EFBIG:
        return f"file size limit: the job tried to write a file larger than {sandbox.file_size_mb} MiB"
    if isinstance(exc, OSError) and exc.errno in (errno.EMFILE, errno.ENFILE):
        return f"open files limit: the job tried to keep more than {sandbox.open_files} files open"
    return None


def memory_message(sandbox: Sandbox) -> str:
    return (
        f"memory limit: the job needed more than its {sandbox.memory_mb} MiB (the asset or its spec needs more "
        "memory than this service gives one job)"
    )


def limit_of_leaf(usage: Any, sandbox: Sandbox) -> str | None:
    """The user's message when the job's memory cgroup leaf (a :class:`.cgroup_leaf.LeafUsage`) saw the kernel
    kill a process of the job for its limit."""
    if usage is None or not usage.oom_kills:
        return None
    peak = f", peak {usage.peak_bytes >> 20} MiB" if usage.peak_bytes else ""
    return (
        f"memory limit: the kernel ended the job at its {sandbox.memory_mb} MiB (the job's memory cgroup: native, "
        f"shared and child-process memory included{peak})"
    )


def limit_of_exit(code: int, sandbox: Sandbox, log_tail: str = "") -> str | None:
    """The user's message when the job process's exit status ``code`` (negative: killed by that signal) is the
    kernel enforcing one of its limits, or (``log_tail``) a native library aborting on a failed allocation."""
    if sandbox.memory_mb and code != 0 and any(sign in log_tail for sign in ("std::bad_alloc", "MemoryError")):
        return memory_message(sandbox)
    if sandbox.cpu_s and code == -signal.SIGXCPU:  # a SIGKILL (the hard limit) could be anything: not claimed
        return f"cpu time limit: the job used more than its {sandbox.cpu_s} CPU seconds"
    if sandbox.file_size_mb and code == -signal.SIGXFSZ:
        return f"file size limit: the job tried to write a file larger than {sandbox.file_size_mb} MiB"
    return None
