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

Binaries: ``redis-server`` from PATH, ``minio`` from $NBVH_MINIO, PATH or build/tools/bin (.ci/run builds it),
PostgreSQL's ``initdb``/``postgres`` from /usr/lib/postgresql/*/bin or PATH. PostgreSQL refuses to run as root: as
root the server runs as the ``postgres`` user (Debian's package creates it) or a system user made for it.
"""
from __future__ import annotations

import ctypes
import glob
import json
import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]
PG_FALLBACK_USER = "nbvhbench"
PG_SUPERUSER = "nbvh"
PG_DATABASE = "nbvh_bench"
BUCKET = "nbvh-bench"
S3_USER, S3_PASSWORD = "nbvhbench", "nbvhbench-secret-key"


class MissingBinary(RuntimeError):
    pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _parent_death_signal() -> None:
    """preexec_fn: SIGTERM this child when the bench process dies, even by SIGKILL (Linux prctl PR_SET_PDEATHSIG).
    Runs after subprocess changed the user, which would otherwise clear it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)
    except OSError:
        pass


def exit_on_sigterm() -> None:
    """SIGTERM / SIGHUP raise SystemExit in the main thread, so ``finally`` blocks and ``with`` exits run."""
    def handler(signum, _frame):
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


class Child:
    """One child process in a session of its own (Ctrl-C reaches only the bench, which stops children in order),
    logging to a file."""

    def __init__(self, name: str, log: Path):
        self.name, self.log = name, log
        self.proc: Optional[subprocess.Popen] = None

    def spawn(self, args: list[str], env: Optional[dict] = None, cwd: Optional[Path] = None, **kwargs) -> None:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env=env, cwd=cwd, start_new_session=True,
                                         preexec_fn=_parent_death_signal, **kwargs)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, chars: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"

    def check(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise RuntimeError(f"{self.name} exited with status {self.proc.returncode}:\n{self.log_tail()}")

    def wait_for_port(self, port: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.check()
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise TimeoutError(f"{self.name}: nothing listens on {port} after {timeout:.0f} s:\n{self.log_tail()}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> None:
        """``sig`` to the child's process group (it and whatever it started), SIGKILL after ``timeout``."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait()
        else:  # the child is gone; a grandchild left in its group (a job process) is not
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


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
        fields = stat[stat.rfind(")") + 2:].split()  # after "pid (comm) ": state ppid ... utime stime cutime cstime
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


# -- backing services ------------------------------------------------------------------------------------------------
class RedisServer(Child):
    """Broker and event stream; append-only file as in deploy/compose.yaml (fsync every second)."""

    def __init__(self, folder: Path):
        super().__init__("redis-server", folder / "redis.log")
        self.binary = shutil.which("redis-server")
        if self.binary is None:
            raise MissingBinary("redis-server is not installed (.ci/run installs Debian's redis-server)")
        self.folder, self.port = folder, free_port()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> "RedisServer":
        self.folder.mkdir(parents=True, exist_ok=True)
        self.spawn([self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
                    "--appendonly", "yes", "--save", "", "--protected-mode", "no"])
        self.wait_for_port(self.port)
        return self


class MinioServer(Child):
    """S3-compatible blob store with one bucket."""

    def __init__(self, folder: Path):
        super().__init__("minio", folder / "minio.log")
        candidates = [os.environ.get("NBVH_MINIO"), shutil.which("minio"), str(REPO / "build/tools/bin/minio")]
        self.binary = next((c for c in candidates if c and Path(c).is_file()), None)
        if self.binary is None:
            raise MissingBinary("minio not found ($NBVH_MINIO, PATH, build/tools/bin; .ci/run builds it)")
        self.folder, self.port = folder, free_port()

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def env(self) -> dict[str, str]:
        """What the server replicas need to reach the bucket."""
        return {"AWS_ACCESS_KEY_ID": S3_USER, "AWS_SECRET_ACCESS_KEY": S3_PASSWORD, "AWS_DEFAULT_REGION": "us-east-1"}

    def start(self) -> "MinioServer":
        data = self.folder / "data"
        data.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "MINIO_ROOT_USER": S3_USER, "MINIO_ROOT_PASSWORD": S3_PASSWORD, "MINIO_BROWSER": "off",
               "MINIO_UPDATE": "off"}
        self.spawn([self.binary, "server", str(data), "--address", f"127.0.0.1:{self.port}", "--quiet"], env=env)
        self.wait_for_port(self.port)
        import boto3
        from botocore.config import Config

        client = boto3.client("s3", endpoint_url=self.endpoint, aws_access_key_id=S3_USER,
                              aws_secret_access_key=S3_PASSWORD, region_name="us-east-1",
                              config=Config(s3={"addressing_style": "path"}))
        deadline = time.monotonic() + 60
        while True:
            try:
                client.create_bucket(Bucket=BUCKET)
                return self
            except Exception:
                self.check()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)


def _pg_bindir() -> Optional[Path]:
    def version(path: str) -> tuple[int, ...]:
        return tuple(int(p) for p in Path(path).parent.name.split(".") if p.isdigit())

    for bindir in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=version, reverse=True):
        if (Path(bindir) / "initdb").is_file() and (Path(bindir) / "postgres").is_file():
            return Path(bindir)
    initdb = shutil.which("initdb")
    if initdb and (Path(initdb).resolve().parent / "postgres").is_file():
        return Path(initdb).resolve().parent
    return None


def _pg_user() -> tuple[int, int]:
    if os.geteuid() != 0:
        return os.getuid(), os.getgid()
    for name in ("postgres", PG_FALLBACK_USER):
        try:
            entry = pwd.getpwnam(name)
            return entry.pw_uid, entry.pw_gid
        except KeyError:
            continue
    subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", PG_FALLBACK_USER],
                   check=True, capture_output=True)
    entry = pwd.getpwnam(PG_FALLBACK_USER)
    return entry.pw_uid, entry.pw_gid


class PostgresServer(Child):
    """The job store. Durable settings (fsync, full page writes: a production server's), in a ``mkdtemp`` folder
    the server's user can reach (not under the bench folder, which may be private to root)."""

    def __init__(self):
        self.bindir = _pg_bindir()
        if self.bindir is None:
            raise MissingBinary("PostgreSQL server binaries (initdb, postgres) not found in /usr/lib/postgresql/*/bin "
                                "or on PATH: install the 'postgresql' package (.ci/run does)")
        self.root = Path(tempfile.mkdtemp(prefix="nbvh-bench-pg-"))
        super().__init__("postgres", self.root / "server.log")
        self.uid, self.gid = _pg_user()
        self.password = secrets.token_hex(16)
        self.port = 0

    def _as_user(self) -> dict:
        return {"user": self.uid, "group": self.gid, "extra_groups": []} if os.geteuid() == 0 else {}

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://{PG_SUPERUSER}:{self.password}@127.0.0.1:{self.port}/{PG_DATABASE}"

    def start(self) -> "PostgresServer":
        pwfile = self.root / "pwfile"
        pwfile.write_text(self.password + "\n")
        if os.geteuid() == 0:
            os.chown(self.root, self.uid, self.gid)
            os.chown(pwfile, self.uid, self.gid)
        subprocess.run([str(self.bindir / "initdb"), "-D", str(self.root / "data"), "-U", PG_SUPERUSER,
                        f"--pwfile={pwfile}", "--auth=scram-sha-256", "--encoding=UTF8", "--locale=C", "--no-sync"],
                       check=True, capture_output=True, **self._as_user())
        pwfile.unlink()
        for _ in range(3):  # the port may be taken between choosing it and the server binding it
            self.port = free_port()
            self.spawn([str(self.bindir / "postgres"), "-D", str(self.root / "data"), "-c", "listen_addresses=127.0.0.1",
                        "-c", f"port={self.port}", "-c", f"unix_socket_directories={self.root}",
                        "-c", "max_connections=200"], **self._as_user())
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and self.alive():
                try:
                    self._execute("postgres", "SELECT 1")
                    self._execute("postgres", f'CREATE DATABASE "{PG_DATABASE}"')
                    return self
                except Exception:
                    time.sleep(0.05)
            self.stop(signal.SIGINT)
        raise RuntimeError(f"PostgreSQL did not start:\n{self.log_tail()}")

    def create_database(self, name: str) -> str:
        """A new empty database on this server; its URL."""
        self._execute("postgres", f'CREATE DATABASE "{name}"')
        return self.url.rsplit("/", 1)[0] + f"/{name}"

    def _execute(self, database: str, sql: str) -> None:
        import psycopg

        with psycopg.connect(host="127.0.0.1", port=self.port, user=PG_SUPERUSER, password=self.password,
                             dbname=database, autocommit=True, connect_timeout=5) as conn:
            conn.execute(sql)

    def cleanup(self) -> None:
        self.stop(signal.SIGINT)  # "fast" shutdown: disconnects clients without waiting on them
        shutil.rmtree(self.root, ignore_errors=True)


# -- nbvh processes ----------------------------------------------------------------------------------------------
class ServerReplica(Child):
    """``nbvh-server serve`` in distributed mode (or embedded, without ``distributed`` arguments)."""

    def __init__(self, folder: Path, name: str, args: list[str], env: dict[str, str]):
        super().__init__(name, folder / "server.log")
        self.folder, self.args, self.env = folder, args, env
        self.target = self.url = ""

    def start(self, timeout: float = 120.0) -> "ServerReplica":
        import httpx

        ports = self.folder / "ports.json"
        ports.unlink(missing_ok=True)
        self.spawn([sys.executable, "-m", "nbvh.server.cli", "serve", "--data-dir", str(self.folder / "data"),
                    "--grpc-port", "0", "--http-port", "0", "--ports-file", str(ports), *self.args],
                   env={**os.environ, **self.env}, cwd=REPO)
        deadline = time.monotonic() + timeout
        while not ports.exists():
            self.check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} did not start in {timeout:.0f} s:\n{self.log_tail()}")
            time.sleep(0.05)
        bound = json.loads(ports.read_text())
        self.target, self.url = f"127.0.0.1:{bound['grpc']}", f"http://127.0.0.1:{bound['http']}"
        while True:  # ready: store, blob store and broker reachable
            self.check()
            try:
                if httpx.get(f"{self.url}/readyz", timeout=5).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} never became ready:\n{self.log_tail()}")
            time.sleep(0.1)

    def metrics(self) -> dict[str, float]:
        """The replica's Prometheus samples, "name{label=value,...}" -> value."""
        import httpx
        from prometheus_client.parser import text_string_to_metric_families

        out = {}
        for family in text_string_to_metric_families(httpx.get(f"{self.url}/metrics", timeout=10).text):
            for s in family.samples:
                labels = ",".join(f"{k}={v}" for k, v in sorted(s.labels.items()))
                out[f"{s.name}{{{labels}}}" if labels else s.name] = s.value
        return out


class WorkerProcess(Child):
    """``nbvh-worker serve --queues cpu --threads 1`` (production heartbeat and claim settings)."""

    def __init__(self, folder: Path, broker_url: str, name: str, queues: str = "cpu", threads: int = 1):
        super().__init__(f"worker {name}", folder / "worker.log")
        self.folder, self.broker_url, self.worker_name, self.queues, self.threads = \
            folder, broker_url, name, queues, threads
        self.spawned_at = self.ready_at = 0.0

    def start(self) -> "WorkerProcess":
        self.folder.mkdir(parents=True, exist_ok=True)
        self.spawned_at = time.time()
        self.spawn([sys.executable, "-m", "nbvh.worker.cli", "serve", "--broker-url", self.broker_url, "--queues",
                    self.queues, "--threads", str(self.threads), "--scratch-dir", str(self.folder / "scratch"),
                    "--name", self.worker_name], env=dict(os.environ), cwd=REPO)
        return self

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Until Celery says the worker consumes (its "ready." log line); the time that took, from the spawn."""
        deadline = time.monotonic() + timeout
        marker = f"nbvh@{self.worker_name} ready."
        while marker not in self.log_tail(1 << 20):
            self.check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} not ready after {timeout:.0f} s:\n{self.log_tail()}")
            time.sleep(0.05)
        self.ready_at = time.time()
        return self.ready_at - self.spawned_at

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60.0) -> None:
        super().stop(sig, timeout)  # warm shutdown: a running job finishes first (there is none at the end)


class Cluster:
    def __init__(self, folder: Path, heartbeat_timeout_s: Optional[float] = None, preview: bool = True):
        self.folder = folder
        self.heartbeat_timeout_s, self.preview = heartbeat_timeout_s, preview
        self.redis: Optional[RedisServer] = None
        self.minio: Optional[MinioServer] = None
        self.postgres: Optional[PostgresServer] = None
        self.servers: list[ServerReplica] = []
        self.workers: list[WorkerProcess] = []
        self.startup_s: dict[str, float] = {}

    def __enter__(self) -> "Cluster":
        try:
            for name, make in (("redis", lambda: RedisServer(self.folder / "redis")),
                               ("minio", lambda: MinioServer(self.folder / "minio")),
                               ("postgres", PostgresServer)):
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

    def start_servers(self, n: int, database_url: Optional[str] = None, prefix: str = "bench") -> list[ServerReplica]:
        """``n`` replicas on ``database_url`` (default: the server's first database) and ``s3://BUCKET/prefix``."""
        assert self.redis and self.minio and self.postgres
        self.stop_servers()
        args = ["--database-url", database_url or self.postgres.url, "--blob-url", f"s3://{BUCKET}/{prefix}",
                "--s3-endpoint-url", self.minio.endpoint, "--broker-url", self.redis.url,
                "--max-active-jobs-per-tenant", "100000"]
        if not self.preview:
            args.append("--no-preview")
        env = dict(self.minio.env)
        if self.heartbeat_timeout_s is not None:
            env["NBVH_SERVER_HEARTBEAT_TIMEOUT_S"] = str(self.heartbeat_timeout_s)
        t = time.perf_counter()
        # one at a time: the first creates the schema (migrations), the others find it
        for i in range(n):
            replica = ServerReplica(self.folder / f"{prefix}-server{i}", f"server replica {i}", args, env)
            self.servers.append(replica)
            replica.start()
        self.startup_s["servers"] = time.perf_counter() - t
        return self.servers

    def start_workers(self, n: int, threads: int = 1) -> list[float]:
        """``n`` fresh worker processes (names w0, w1, ...); returns each one's spawn-to-ready seconds."""
        assert self.redis
        self.stop_workers()
        self.workers = [WorkerProcess(self.folder / f"worker{i}-{secrets.token_hex(2)}", self.redis.url, f"w{i}",
                                      threads=threads) for i in range(n)]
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

        return {"server replicas": pids(*self.servers), "workers (incl. job processes)": pids(*self.workers),
                "postgres": pids(self.postgres), "redis": pids(self.redis), "minio": pids(self.minio)}

    def check_alive(self) -> None:
        for part in (self.redis, self.minio, self.postgres, *self.servers, *self.workers):
            if part is not None:
                part.check()

    def logs(self) -> str:
        parts = [p for p in (*self.workers, *self.servers, self.postgres, self.minio, self.redis) if p is not None]
        return "\n".join(f"--- {p.name} ({p.log}):\n{p.log_tail(1500)}" for p in parts)

    def close(self) -> None:
        """Workers, then servers, then backing services; never raises (it runs while an error propagates)."""
        for part in (*self.workers, *self.servers, self.minio, self.redis):
            if part is not None:
                try:
                    part.stop()
                except BaseException as exc:  # keep stopping the others
                    print(f"stopping {part.name}: {exc}", file=sys.stderr)
        self.workers, self.servers = [], []
        if self.postgres is not None:
            try:
                self.postgres.cleanup()
            except BaseException as exc:
                print(f"stopping postgres: {exc}", file=sys.stderr)
        self.postgres = None
