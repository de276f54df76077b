"""A real, throwaway PostgreSQL server for the tests: ``postgres_url`` (session-scoped) and ``create_database``.

Test modules import the fixture explicitly (``from infra_postgres import postgres_url  # noqa: F401``), so only
the tests that need PostgreSQL pay for starting it, once per session. The server lives in a temporary folder,
listens on 127.0.0.1 on a free port (its Unix socket stays in that folder, away from a system server's), and is
stopped and deleted at the end. Without PostgreSQL's server binaries the tests that use it skip, saying so.
"""
from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

import pytest

# The user the server runs as when the tests run as root (PostgreSQL refuses to run as root).
FALLBACK_USER = "nbvhtest"
SUPERUSER = "nbvh"
DATABASE = "nbvh_test"
START_TIMEOUT_S = 60.0


def find_bindir() -> Optional[Path]:
    """Where initdb and postgres are: Debian keeps them in a versioned folder, off PATH; newest version first."""
    def version(path: str) -> tuple[int, ...]:
        name = Path(path).parent.name
        return tuple(int(p) for p in name.split(".") if p.isdigit())

    for bindir in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=version, reverse=True):
        if (Path(bindir) / "initdb").is_file() and (Path(bindir) / "postgres").is_file():
            return Path(bindir)
    initdb = shutil.which("initdb")
    if initdb:
        bindir = Path(initdb).resolve().parent
        if (bindir / "postgres").is_file():
            return bindir
    return None


@dataclass
class _RunAs:
    uid: int
    gid: int

    def kwargs(self) -> dict[str, Any]:
        """subprocess arguments that drop root for the child, or nothing when we are not root."""
        if os.geteuid() != 0:
            return {}
        return {"user": self.uid, "group": self.gid, "extra_groups": []}


def _server_user() -> _RunAs:
    if os.geteuid() != 0:
        return _RunAs(os.getuid(), os.getgid())
    for name in ("postgres", FALLBACK_USER):  # the distribution's own user when its package is installed
        try:
            entry = pwd.getpwnam(name)
            return _RunAs(entry.pw_uid, entry.pw_gid)
        except KeyError:
            continue
    subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", FALLBACK_USER],
                   check=True, capture_output=True)
    entry = pwd.getpwnam(FALLBACK_USER)
    return _RunAs(entry.pw_uid, entry.pw_gid)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    def __init__(self, bindir: Path, durable: bool = False):
        """``durable``: fsync as a production server does (for timings); the tests' server skips it."""
        self.bindir = bindir
        self.durable = durable
        self.user = _server_user()
        self.password = secrets.token_hex(16)
        # mkdtemp, not pytest's tmp_path: the server's user must be able to reach it, and pytest's folders are
        # private to the user running the tests.
        self.root = Path(tempfile.mkdtemp(prefix="nbvh-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = 0
        self.process: Optional[subprocess.Popen] = None

    def url(self, database: str = DATABASE) -> str:
        return f"postgresql+psycopg://{SUPERUSER}:{self.password}@127.0.0.1:{self.port}/{database}"

    def start(self) -> None:
        pwfile = self.root / "pwfile"
        pwfile.write_text(self.password + "\n")
        if os.geteuid() == 0:
            os.chown(self.root, self.user.uid, self.user.gid)
            os.chown(pwfile, self.user.uid, self.user.gid)
        subprocess.run([str(self.bindir / "initdb"), "-D", str(self.data), "-U", SUPERUSER, f"--pwfile={pwfile}",
                        "--auth=scram-sha-256", "--encoding=UTF8", "--locale=C", "--no-sync"],
                       check=True, capture_output=True, **self.user.kwargs())
        pwfile.unlink()
        for _ in range(3):  # the port may be taken between choosing it and the server binding it
            self.port = _free_port()
            if self._launch():
                break
        else:
            raise RuntimeError(f"PostgreSQL did not start; its log:\n{self._log_tail()}")
        self._execute_autocommit("postgres", f'CREATE DATABASE "{DATABASE}"')

    def _launch(self) -> bool:
        settings = {
            "listen_addresses": "127.0.0.1",
            "port": str(self.port),
            "unix_socket_directories": str(self.root),
            "max_connections": "200",
        }
        if not self.durable:
            # The data is thrown away at the end: crash safety costs time and is not what these tests are about.
            settings.update(fsync="off", full_page_writes="off")
        args = [str(self.bindir / "postgres"), "-D", str(self.data)]
        for key, value in settings.items():
            args += ["-c", f"{key}={value}"]
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            **self.user.kwargs())
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                return False
            try:
                self._execute_autocommit("postgres", "SELECT 1")
                return True
            except Exception:
                time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"PostgreSQL did not accept connections in {START_TIMEOUT_S:.0f} s:\n{self._log_tail()}")

    def _execute_autocommit(self, database: str, sql: str) -> None:
        import psycopg

        with psycopg.connect(host="127.0.0.1", port=self.port, user=SUPERUSER, password=self.password,
                             dbname=database, autocommit=True, connect_timeout=5) as conn:
            conn.execute(sql)

    def _log_tail(self) -> str:
        try:
            return self.log.read_text(errors="replace")[-4000:]
        except OSError:
            return "(no log)"

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)  # "fast" shutdown: disconnect clients, no waiting on them
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)


_server: Optional[PostgresServer] = None


def create_database(postgres_url: str, name: str) -> str:
    """A new empty database on the session's server; its URL."""
    if _server is None or not postgres_url.startswith(_server.url("")):
        raise RuntimeError("create_database needs the postgres_url fixture's server")
    _server._execute_autocommit(DATABASE, f'CREATE DATABASE "{name}"')
    return _server.url(name)


def drop_database(postgres_url: str, name: str) -> None:
    """Drops it even while a connection is still open (FORCE, PostgreSQL 13+)."""
    assert _server is not None
    _server._execute_autocommit(DATABASE, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """URL (``postgresql+psycopg://``) of an empty database on a PostgreSQL server started for this session."""
    global _server
    bindir = find_bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries (initdb, postgres) not found in /usr/lib/postgresql/*/bin or on "
                    "PATH: install the 'postgresql' package (.ci/run does)")
    server = PostgresServer(bindir)
    try:
        server.start()
        _server = server
        yield server.url()
    finally:
        _server = None
        server.cleanup()
