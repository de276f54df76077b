"""A memory cgroup of its own for each job process: the kernel's memory ceiling over the whole job (native
allocations, shared memory, any process it starts), and an OOM kill the service can tell from a crash.

``RLIMIT_DATA`` (:mod:`.sandbox`) bounds one process's private writable memory; it does not count shared memory,
child processes or what a native library maps outside it, and a job it does not stop is ended by the machine's
OOM killer, which reads as a crashed worker. A cgroup leaf per job counts all of that, and its OOM-kill counter
says afterwards that the kernel ended the job for its memory.

Where leaves go, found once per starting process (:func:`leaf_parent`):

* **cgroup v2** (a ``cgroup2`` mount whose controllers include ``memory``): leaves beside this process, under
  the cgroup it was started in. v2 forbids processes in a cgroup that hands the memory controller to children, so
  the starter first moves itself into a leaf of its own, ``nbvh-supervisor``, then enables ``+memory`` in its
  cgroup's ``cgroup.subtree_control``. That is the delegation contract systemd's ``Delegate=yes`` and container
  runtimes with a private cgroup namespace give a service. Where another process shares the cgroup, the kernel
  refuses (EBUSY); the starter moves back and says so.
* **cgroup v1** (a ``cgroup`` mount with the ``memory`` controller, e.g. hybrid hosts): leaves under this process's
  memory cgroup, which v1 allows to hold processes and children alike.

Each job process creates its leaf, ``nbvh-job-<pid>``, sets the limit and moves itself in (:func:`enter_leaf`,
from ``sandbox.enter``, as root, before it drops privileges); whoever started it reads the OOM-kill counter and
the peak once the process is gone, and removes the leaf (:func:`collect_leaf`).

Only the standard library, like ``sandbox.py``: a job process imports it before anything else."""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass
from pathlib import Path

MOUNTINFO = "/proc/self/mountinfo"
LEAF_PREFIX = "nbvh-job-"
SUPERVISOR_LEAF = "nbvh-supervisor"


@dataclass(frozen=True)
class LeafParent:
    """The folder job leaves are made in, and its cgroup version."""

    path: str
    version: int
    """1 or 2."""


@dataclass(frozen=True)
class LeafUsage:
    """What a finished job's leaf recorded."""

    oom_kills: int
    """Processes of the job the kernel killed for the leaf's memory limit."""
    peak_bytes: int
    """The most memory the leaf held at once (0 where the kernel does not say: v2 before Linux 5.19)."""


class CgroupUnavailable(OSError):
    """No memory cgroup this process may make leaves in; the message says why."""


def leaf_parent() -> LeafParent:
    """Where this process's job leaves go (see the module docstring); raises :class:`CgroupUnavailable`."""
    mounts = _cgroup_mounts()
    v2 = next((m for m in mounts if m[0] == "cgroup2" and "memory" in _words(Path(m[1]) / "cgroup.controllers")), None)
    if v2 is not None:
        return _v2_parent(v2[1], v2[2])
    v1 = next((m for m in mounts if m[0] == "cgroup" and "memory" in m[3].split(",")), None)
    if v1 is not None:
        return _v1_parent(v1[1], v1[2])
    raise CgroupUnavailable(errno.ENOENT, "no memory cgroup is mounted (neither cgroup v2 with memory nor v1 memory)")


def _cgroup_mounts() -> list[tuple[str, str, str, str]]:
    """(fstype, mount point, the hierarchy path it shows, super options) of every cgroup mount."""
    out = []
    try:
        with open(MOUNTINFO, encoding="utf-8") as lines:
            for line in lines:
                head, _, tail = line.partition(" - ")
                fields, rest = head.split(), tail.split()
                if len(fields) >= 5 and len(rest) >= 3 and rest[0] in ("cgroup", "cgroup2"):
                    out.append((rest[0], _unescape(fields[4]), _unescape(fields[3]), rest[2]))
    except OSError:
        pass
    return out


def _unescape(field: str) -> str:
    return field.replace("\\040", " ").replace("\\011", "\t").replace("\\012", "\n").replace("\\134", "\\")


def _own_cgroup(version: int) -> str:
    """This process's cgroup path in the v2 hierarchy, or in v1's memory hierarchy."""
    with open("/proc/self/cgroup", encoding="utf-8") as lines:
        for line in lines:
            number, controllers, path = line.rstrip("\n").split(":", 2)
            if (version == 2 and number == "0" and controllers == "") or (
                version == 1 and "memory" in controllers.split(",")
            ):
                return path
    raise CgroupUnavailable(errno.ENOENT, f"this process is in no cgroup v{version} memory hierarchy")


def _on_disk(mount_point: str, mount_root: str, cgroup: str) -> Path:
    """A cgroup path as a folder: the mount shows the hierarchy from ``mount_root`` down (a cgroup namespace)."""
    if mount_root != "/" and (cgroup == mount_root or cgroup.startswith(mount_root + "/")):
        cgroup = cgroup[len(mount_root) :] or "/"
    return Path(mount_point) / cgroup.lstrip("/")


def _v1_parent(mount_point: str, mount_root: str) -> LeafParent:
    own = _on_disk(mount_point, mount_root, _own_cgroup(1))
    _probe(own)
    return LeafParent(str(own), 1)


def _v2_parent(mount_point: str, mount_root: str) -> LeafParent:
    own = _on_disk(mount_point, mount_root, _own_cgroup(2))
    if own.name == SUPERVISOR_LEAF and "memory" in _words(own.parent / "cgroup.subtree_control"):
        return LeafParent(str(own.parent), 2)  # moved there earlier (by this process or the one that started it)
    if "memory" not in _words(own / "cgroup.subtree_control"):
        supervisor = own / SUPERVISOR_LEAF
        try:
            supervisor.mkdir(exist_ok=True)
            _write(supervisor / "cgroup.procs", str(os.getpid()))
        except OSError as exc:
            raise CgroupUnavailable(
                exc.errno or errno.EACCES, f"{own} is not delegated to this process: {exc}"
            ) from exc
        try:
            _write(own / "cgroup.subtree_control", "+memory")
        except OSError as exc:
            _write(own / "cgroup.procs", str(os.getpid()))  # back where it was: leave the host as found
            try:
                supervisor.rmdir()
            except OSError:
                pass
            why = "other processes share it" if exc.errno == errno.EBUSY else str(exc)
            raise CgroupUnavailable(exc.errno or errno.EBUSY, f"{own} cannot hand memory to job leaves: {why}") from exc
    _probe(own)
    return LeafParent(str(own), 2)


def _probe(parent: Path) -> None:
    """Make and remove a leaf, so that a parent this process may not write is found now, not per job."""
    leaf = parent / f"{LEAF_PREFIX}probe-{os.getpid()}"
    try:
        leaf.mkdir()
        leaf.rmdir()
    except OSError as exc:
        raise CgroupUnavailable(exc.errno or errno.EACCES, f"cannot make job cgroups in {parent}: {exc}") from exc


def leaf_of(parent: LeafParent, pid: int) -> Path:
    return Path(parent.path) / f"{LEAF_PREFIX}{pid}"


def enter_leaf(parent: LeafParent, limit_bytes: int) -> Path:
    """Make this process's leaf with ``limit_bytes`` (swap included: no swapping past it) and move into it."""
    leaf = leaf_of(parent, os.getpid())
    leaf.mkdir(exist_ok=True)
    if parent.version == 2:
        _write(leaf / "memory.max", str(limit_bytes))
        if (leaf / "memory.swap.max").exists():
            _write(leaf / "memory.swap.max", "0")
        if (leaf / "memory.oom.group").exists():
            _write(leaf / "memory.oom.group", "1")  # the job's processes go together: no half-killed job
    else:
        _write(leaf / "memory.limit_in_bytes", str(limit_bytes))
        if (leaf / "memory.memsw.limit_in_bytes").exists():  # memory + swap: the same ceiling
            _write(leaf / "memory.memsw.limit_in_bytes", str(limit_bytes))
    _write(leaf / "cgroup.procs", "0")  # "0": the writing process
    return leaf


def collect_leaf(parent: LeafParent, pid: int, attempts: int = 50) -> LeafUsage | None:
    """What the leaf of the (finished) job process ``pid`` recorded, the leaf then removed; None when it has no
    leaf (the job never made one)."""
    leaf = leaf_of(parent, pid)
    if not leaf.is_dir():
        return None
    usage = read_usage(leaf, parent.version)
    remove_leaf(leaf, attempts)
    return usage


def read_usage(leaf: Path, version: int) -> LeafUsage:
    if version == 2:
        events = parse_flat_keyed(_read(leaf / "memory.events"))
        peak = _read(leaf / "memory.peak").strip()
        return LeafUsage(events.get("oom_kill", 0), int(peak) if peak.isdigit() else 0)
    control = parse_flat_keyed(_read(leaf / "memory.oom_control"))
    peak = _read(leaf / "memory.max_usage_in_bytes").strip()
    return LeafUsage(control.get("oom_kill", 0), int(peak) if peak.isdigit() else 0)


def parse_flat_keyed(text: str) -> dict[str, int]:
    """A cgroup "flat keyed" file (``memory.events``, ``memory.oom_control``): one ``key value`` per line."""
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(" ")
        if value.strip().lstrip("-").isdigit():
            out[key] = int(value)
    return out


def remove_leaf(leaf: Path, attempts: int = 50) -> None:
    """Remove an empty leaf; the kernel may take a moment to let a just-killed process go (EBUSY meanwhile)."""
    for attempt in range(attempts):
        try:
            leaf.rmdir()
            return
        except FileNotFoundError:
            return
        except OSError as exc:
            if exc.errno != errno.EBUSY or attempt == attempts - 1:
                raise
            time.sleep(0.02)


def sweep_stale_leaves(parent: LeafParent) -> int:
    """Remove the leaves of job processes that no longer exist (a starter that died before collecting them)."""
    removed = 0
    for leaf in Path(parent.path).glob(f"{LEAF_PREFIX}*"):
        pid = leaf.name[len(LEAF_PREFIX) :]
        if pid.isdigit() and not _alive(int(pid)):
            try:
                remove_leaf(leaf, attempts=1)
                removed += 1
            except OSError:
                pass  # still busy (a process of that job lives on): the next sweep tries again
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _words(path: Path) -> list[str]:
    return _read(path).split()


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="ascii")
    except OSError:
        return ""


def _write(path: Path, value: str) -> None:
    with open(path, "w", encoding="ascii") as handle:
        handle.write(value)
