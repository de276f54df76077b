"""Throwaway distributed-mode cluster on loopback for the benchmarks: Redis, MinIO (+ bucket), PostgreSQL, server
replicas and ``nbvh-worker serve`` processes, each a child process in a temporary folder.

    with Cluster(folder) as cluster:                # Redis, MinIO, PostgreSQL
        cluster.start_servers(2)                    # nbvh-server replicas on one database, bucket and broker
        cluster.start_workers(2)                    # nbvh-worker serve --queues cpu --threads 1, waits until ready
        ...
        cluster.stop_workers()

Everything a ``Cluster`` starts is stopped when the ``with`` block ends, however it ends (exception, Ctrl-C,
SIGTERM turned into SystemExit by ``exit_on_sigterm``): workers first (SIGTERM to the process group: the worker and
its job process), then servers, then the backing services; the PostgreSQL folder (``mkdtemp``, owned by the server's
user) is deleted. Each child also gets a parent-death signal, so a bench killed with SIGKILL does not leave them
running either.

The parts are the tests' harnesses (``tests.support``: ``backends`` for Redis, MinIO and PostgreSQL, ``service``
for the nbvh processes), which say where each binary is looked for; one that is missing raises ``MissingBinary``.
"""

from __future__ import annotations

import os
import secrets
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # for tests.support, the harnesses the tests use too

from tests.support.backends import MinioServer, PostgresServer, RedisServer  # noqa: E402
from tests.support.service import ServerProcess, WorkerProcess  # noqa: E402

PG_DATABASE = "nbvh_bench"
BUCKET = "nbvh-bench"


def exit_on_sigterm() -> None:
    """SIGTERM / SIGHUP raise SystemExit in the main thread, so ``finally`` blocks and ``with`` exits run."""

    def handler(signum, _frame):
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


# -- CPU accounting --------------------------------------------------------------------------------------------------
CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _processes() -> dict[int, tuple[int, float]]:
    """pid -> (parent pid, CPU seconds of the process and of its children it has reaped), from /proc."""
    table = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) ": state ppid ... utime stime cutime cstime
        table[int(name)] = (int(fields[1]), sum(int(x) for x in fields[11:15]) / CLOCK_TICKS)
    return table


def tree_cpu_s(root: int, table: dict[int, tuple[int, float]]) -> float:
    """CPU seconds of ``root`` and every live descendant (each one's reaped children included, so a job process
    that ended is counted in its worker's total)."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    total, stack = 0.0, [root]
    while stack:
        pid = stack.pop()
        if pid in table:
            total += table[pid][1]
            stack += children.get(pid, [])
    return total


def machine_busy_s() -> float:
    """CPU seconds all processes on this machine used since boot (every state but idle and iowait)."""
    with open("/proc/stat") as f:
        values = [int(x) for x in f.readline().split()[1:8]]
    return (sum(values) - values[3] - values[4]) / CLOCK_TICKS


def cpu_snapshot(parts: dict[str, list[int]]) -> dict[str, float]:
    """CPU seconds so far: the machine's, this process tree's ("bench"), and each named group of child pids."""
    table = _processes()
    out = {"machine": machine_busy_s(), "bench": tree_cpu_s(os.getpid(), table)}
    for name, pids in parts.items():
        out[name] = sum(tree_cpu_s(pid, table) for pid in pids)
    return out


def cpu_delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """CPU seconds spent between two snapshots, by part; "clients and bench" is this process tree less the named
    parts, "other processes" the machine less this tree (other sessions on a shared machine)."""
    d = {k: after[k] - before.get(k, 0.0) for k in after}
    named = sum(v for k, v in d.items() if k not in ("machine", "bench"))
    d["clients and bench"] = d["bench"] - named
    d["other processes"] = d["machine"] - d["bench"]
    return d


class Cluster:
    def __init__(self, folder: Path, heartbeat_timeout_s: float | None = None, preview: bool = True):
        self.folder = folder
        self.heartbeat_timeout_s, self.preview = heartbeat_timeout_s, preview
        self.redis: RedisServer | None = None
        self.minio: MinioServer | None = None
        self.postgres: PostgresServer | None = None
        self.servers: list[ServerProcess] = []
        self.workers: list[WorkerProcess] = []
        self.startup_s: dict[str, float] = {}

    def __enter__(self) -> Cluster:
        try:
            # The bench's Redis fsyncs every second, as deploy/compose.yaml's does; its PostgreSQL is durable.
            for name, make in (
                ("redis", lambda: RedisServer(self.folder / "redis")),
                ("minio", lambda: MinioServer(self.folder / "minio", bucket=BUCKET)),
                (
                    "postgres",
                    lambda: PostgresServer(
                        durable=True, database=PG_DATABASE, prefix="nbvh-bench-pg-", fallback_user="nbvhbench"
                    ),
                ),
            ):
                t = time.perf_counter()
                part = make()
                setattr(self, name, part)  # before start: a half-started part is stopped too
                part.start()
                self.startup_s[name] = time.perf_counter() - t
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start_servers(self, n: int, database_url: str | None = None, prefix: str = "bench") -> list[ServerProcess]:
        """``n`` replicas on ``database_url`` (default: the server's first database) and ``s3://BUCKET/prefix``."""
        assert self.redis and self.minio and self.postgres
        self.stop_servers()
        args = [
            "--database-url",
            database_url or self.postgres.url(),
            "--blob-url",
            f"s3://{BUCKET}/{prefix}",
            "--s3-endpoint-url",
            self.minio.endpoint,
            "--broker-url",
            self.redis.url,
            "--max-active-jobs-per-tenant",
            "100000",
        ]
        if not self.preview:
            args.append("--no-preview")
        env = dict(self.minio.env)
        if self.heartbeat_timeout_s is not None:
            env["NBVH_SERVER_HEARTBEAT_TIMEOUT_S"] = str(self.heartbeat_timeout_s)
        t = time.perf_counter()
        # one at a time: the first creates the schema (migrations), the others find it
        for i in range(n):
            replica = ServerProcess(self.folder / f"{prefix}-server{i}", *args, env=env, label=f"server replica {i}")
            self.servers.append(replica)
            replica.start(timeout=120, ready=True)
        self.startup_s["servers"] = time.perf_counter() - t
        return self.servers

    def start_workers(self, n: int, threads: int = 1) -> list[float]:
        """``n`` fresh worker processes (names w0, w1, ...); returns each one's spawn-to-ready seconds."""
        assert self.redis
        self.stop_workers()
        self.workers = [
            WorkerProcess(self.folder / f"worker{i}-{secrets.token_hex(2)}", self.redis.url, f"w{i}", threads=threads)
            for i in range(n)
        ]
        for w in self.workers:
            w.start()
        return [w.wait_ready() for w in self.workers]

    def stop_servers(self) -> None:
        for s in self.servers:
            s.stop()
        self.servers = []

    def stop_workers(self) -> None:
        for w in self.workers:
            w.stop()
        self.workers = []

    def cpu_parts(self) -> dict[str, list[int]]:
        """Pids of each kind of child, for ``cpu_snapshot``."""

        def pids(*parts) -> list[int]:
            return [p.proc.pid for p in parts if p is not None and p.proc is not None]

        return {
            "server replicas": pids(*self.servers),
            "workers (incl. job processes)": pids(*self.workers),
            "postgres": pids(self.postgres),
            "redis": pids(self.redis),
            "minio": pids(self.minio),
        }

    def check_alive(self) -> None:
        for part in (self.redis, self.minio, self.postgres, *self.servers, *self.workers):
            if part is not None:
                part.check()

    def logs(self) -> str:
        parts = [p for p in (*self.workers, *self.servers, self.postgres, self.minio, self.redis) if p is not None]
        return "\n".join(f"--- {p.label} ({p.log}):\n{p.log_tail(1500)}" for p in parts)

    def close(self) -> None:
        """Workers, then servers, then backing services; never raises (it runs while an error propagates)."""
        for part in (*self.workers, *self.servers, self.minio, self.redis):
            if part is not None:
                try:
                    part.stop()
                except BaseException as exc:  # keep stopping the others
                    print(f"stopping {part.label}: {exc}", file=sys.stderr)
        self.workers, self.servers = [], []
        if self.postgres is not None:
            try:
                self.postgres.cleanup()
            except BaseException as exc:
                print(f"stopping postgres: {exc}", file=sys.stderr)
        self.postgres = None
