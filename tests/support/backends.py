"""The distributed mode's backing services as throwaway servers on loopback: Redis (broker and event stream),
MinIO (an S3-compatible store with one bucket) and PostgreSQL (the job store), each a ``Child`` in a folder of its
own, on a free port.

Binaries: ``redis-server`` from PATH (Debian's redis-server); ``minio`` from $NBVH_MINIO, PATH or build/tools/bin
(built from its Go module); PostgreSQL's ``initdb``/``postgres`` from /usr/lib/postgresql/*/bin or PATH
(scripts/install_services.sh, which .ci/run runs, provides all three). Without one, its server's constructor raises
``MissingBinary``, as it does for all three when ``NBVH_TEST_SERVICES=off`` (scripts/check.sh: the fast inner
loop runs without them). PostgreSQL refuses to run as root: as root the server runs as the ``postgres`` user (Debian's
package creates it) or a system user made for it.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.support.processes import REPO, Child, MissingBinary, free_port


def _refuse_when_switched_off(name: str) -> None:
    if os.environ.get("NBVH_TEST_SERVICES", "").lower() == "off":
        raise MissingBinary(f"{name}: NBVH_TEST_SERVICES=off (the fast checks run without backing services)")


# -- Redis -----------------------------------------------------------------------------------------------------------
def redis_server_binary() -> str:
    _refuse_when_switched_off("redis-server")
    binary = shutil.which("redis-server")
    if binary is None:
        raise MissingBinary("redis-server is not installed (.ci/run installs Debian's redis-server)")
    return binary


class RedisServer(Child):
    """Append-only file, fsync every second as in deploy/compose.yaml (``appendfsync="always"``: every write, so a
    stop and a start again on the same port and folder lose nothing, as a broker restart must not)."""

    def __init__(self, folder: Path, binary: str | None = None, appendfsync: str = "everysec"):
        super().__init__("redis-server", folder / "redis.log")
        self.binary = binary or redis_server_binary()
        self.folder, self.appendfsync, self.port = folder, appendfsync, free_port()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.spawn(
            [
                self.binary,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--dir",
                str(self.folder),
                "--appendonly",
                "yes",
                "--appendfsync",
                self.appendfsync,
                "--save",
                "",
                "--protected-mode",
                "no",
            ]
        )
        self.wait_for_port(self.port)
        return self


# -- MinIO -----------------------------------------------------------------------------------------------------------
def minio_binary() -> str:
    _refuse_when_switched_off("minio")
    candidates = [os.environ.get("NBVH_MINIO"), shutil.which("minio"), str(REPO / "build/tools/bin/minio")]
    binary = next((c for c in candidates if c and Path(c).is_file()), None)
    if binary is None:
        raise MissingBinary(
            "minio not found ($NBVH_MINIO, PATH, build/tools/bin): .ci/run builds it from its Go "
            "module into build/tools/bin"
        )
    return binary


class MinioServer(Child):
    """Data in ``folder``/data, one bucket (created by ``start``)."""

    def __init__(
        self,
        folder: Path,
        binary: str | None = None,
        bucket: str = "nbvh-test",
        user: str = "nbvhtest",
        password: str = "nbvhtest-secret-key",
    ):
        super().__init__("minio", folder / "minio.log")
        self.binary = binary or minio_binary()
        self.folder, self.bucket, self.user, self.password = folder, bucket, user, password
        self.port = free_port()

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def env(self) -> dict[str, str]:
        """What a server (or an S3 client) needs to reach the bucket."""
        return {
            "AWS_ACCESS_KEY_ID": self.user,
            "AWS_SECRET_ACCESS_KEY": self.password,
            "AWS_DEFAULT_REGION": "us-east-1",
        }

    def start(self) -> MinioServer:
        data = self.folder / "data"
        data.mkdir(parents=True, exist_ok=True)
        env = {
            **os.environ,
            "MINIO_ROOT_USER": self.user,
            "MINIO_ROOT_PASSWORD": self.password,
            "MINIO_BROWSER": "off",
            "MINIO_UPDATE": "off",
        }
        self.spawn([self.binary, "server", str(data), "--address", f"127.0.0.1:{self.port}", "--quiet"], env=env)
        self.wait_for_port(self.port)
        client = self.client()
        deadline = time.monotonic() + 60
        while True:
            try:
                client.create_bucket(Bucket=self.bucket)
                return self
            except Exception:
                self.check()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def client(self):
        import boto3
        from botocore.config import Config

        return boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id=self.user,
            aws_secret_access_key=self.password,
            region_name="us-east-1",
            config=Config(s3={"addressing_style": "path"}),
        )

    def keys(self, prefix: str = "") -> list[str]:
        pages = self.client().get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix)
        return [o["Key"] for page in pages for o in page.get("Contents", [])]


# -- PostgreSQL ------------------------------------------------------------------------------------------------------
def postgres_bindir() -> Path:
    """Where initdb and postgres are: Debian keeps them in a versioned folder, off PATH; newest version first."""
    _refuse_when_switched_off("PostgreSQL")

    def version(path: str) -> tuple[int, ...]:
        return tuple(int(p) for p in Path(path).parent.name.split(".") if p.isdigit())

    for bindir in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=version, reverse=True):
        if (Path(bindir) / "initdb").is_file() and (Path(bindir) / "postgres").is_file():
            return Path(bindir)
    initdb = shutil.which("initdb")
    if initdb and (Path(initdb).resolve().parent / "postgres").is_file():
        return Path(initdb).resolve().parent
    raise MissingBinary(
        "PostgreSQL server binaries (initdb, postgres) not found in /usr/lib/postgresql/*/bin or on "
        "PATH: install the 'postgresql' package (.ci/run does)"
    )


def _server_user(fallback: str) -> tuple[int, int]:
    """(uid, gid) the server runs as: ours, or as root the distribution's ``postgres`` user or ``fallback``."""
    if os.geteuid() != 0:
        return os.getuid(), os.getgid()
    for name in ("postgres", fallback):
        try:
            entry = pwd.getpwnam(name)
            return entry.pw_uid, entry.pw_gid
        except KeyError:
            continue
    subprocess.run(
        ["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", fallback],
        check=True,
        capture_output=True,
    )
    entry = pwd.getpwnam(fallback)
    return entry.pw_uid, entry.pw_gid


class PostgresServer(Child):
    """A server with one empty database (``database``), listening on 127.0.0.1 on a free port; its Unix socket stays
    in its folder, away from a system server's. The folder comes from ``mkdtemp`` (``prefix``), not from a test's
    or bench's own folder: the server's user must be able to reach it, and those may be private to the user running
    them. ``cleanup`` stops the server and deletes the folder.

    ``durable``: fsync and full page writes as a production server does (for timings); without, crash safety is
    skipped: the data is thrown away at the end and crashes are not what the tests are about.
    """

    SUPERUSER = "nbvh"
    START_TIMEOUT_S = 60.0

    def __init__(
        self,
        bindir: Path | None = None,
        durable: bool = False,
        database: str = "nbvh_test",
        prefix: str = "nbvh-pg-",
        fallback_user: str = "nbvhtest",
    ):
        self.bindir = bindir or postgres_bindir()
        self.root = Path(tempfile.mkdtemp(prefix=prefix))
        super().__init__("postgres", self.root / "server.log", group=False)  # the postmaster stops its backends
        self.durable, self.database = durable, database
        self.uid, self.gid = _server_user(fallback_user)
        self.password = secrets.token_hex(16)
        self.port = 0

    def _as_user(self) -> dict[str, Any]:
        """subprocess arguments that drop root for the child, or nothing when we are not root."""
        return {"user": self.uid, "group": self.gid, "extra_groups": []} if os.geteuid() == 0 else {}

    def url(self, database: str | None = None) -> str:
        database = self.database if database is None else database
        return f"postgresql+psycopg://{self.SUPERUSER}:{self.password}@127.0.0.1:{self.port}/{database}"

    def start(self) -> PostgresServer:
        data, pwfile = self.root / "data", self.root / "pwfile"
        pwfile.write_text(self.password + "\n")
        if os.geteuid() == 0:
            os.chown(self.root, self.uid, self.gid)
            os.chown(pwfile, self.uid, self.gid)
        subprocess.run(
            [
                str(self.bindir / "initdb"),
                "-D",
                str(data),
                "-U",
                self.SUPERUSER,
                f"--pwfile={pwfile}",
                "--auth=scram-sha-256",
                "--encoding=UTF8",
                "--locale=C",
                "--no-sync",
            ],
            check=True,
            capture_output=True,
            **self._as_user(),
        )
        pwfile.unlink()
        for _ in range(3):  # the port may be taken between choosing it and the server binding it
            self.port = free_port()
            if self._launch(data):
                break
        else:
            raise RuntimeError(f"PostgreSQL did not start; its log:\n{self.log_tail(4000)}")
        self.execute("postgres", f'CREATE DATABASE "{self.database}"')
        return self

    def _launch(self, data: Path) -> bool:
        settings = {
            "listen_addresses": "127.0.0.1",
            "port": str(self.port),
            "unix_socket_directories": str(self.root),
            "max_connections": "200",
        }
        if not self.durable:
            settings.update(fsync="off", full_page_writes="off")
        args = [str(self.bindir / "postgres"), "-D", str(data)]
        for key, value in settings.items():
            args += ["-c", f"{key}={value}"]
        self.spawn(args, **self._as_user())
        deadline = time.monotonic() + self.START_TIMEOUT_S
        while time.monotonic() < deadline:
            if not self.alive():
                return False
            try:
                self.execute("postgres", "SELECT 1")
                return True
            except Exception:
                time.sleep(0.05)
        self.stop()
        raise RuntimeError(
            f"PostgreSQL did not accept connections in {self.START_TIMEOUT_S:.0f} s:\n{self.log_tail(4000)}"
        )

    def execute(self, database: str, sql: str) -> None:
        """One statement, autocommitted (CREATE DATABASE cannot run in a transaction)."""
        import psycopg

        with psycopg.connect(
            host="127.0.0.1",
            port=self.port,
            user=self.SUPERUSER,
            password=self.password,
            dbname=database,
            autocommit=True,
            connect_timeout=5,
        ) as conn:
            conn.execute(sql)

    def create_database(self, name: str) -> str:
        """A new empty database on this server; its URL."""
        self.execute("postgres", f'CREATE DATABASE "{name}"')
        return self.url(name)

    def drop_database(self, name: str) -> None:
        """Drops it even while a connection is still open (FORCE, PostgreSQL 13+)."""
        self.execute("postgres", f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> None:
        """SIGINT: PostgreSQL's "fast" shutdown, which disconnects clients without waiting on them."""
        super().stop(sig, timeout)

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)
