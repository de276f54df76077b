"""One server process: the service core, its gRPC face and its REST face on one asyncio loop."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import uvicorn

from nbvh.server.auth import Authenticator, is_loopback
from nbvh.server.config import ServerConfig
from nbvh.server.core import ServiceCore
from nbvh.server.grpc_api import build_grpc_server
from nbvh.server.rate_limit import RateLimiter
from nbvh.server.rest_api import build_rest_app
from nbvh.server.webhook_api import WebhookApi
from nbvh.server.webhook_sender import WebhookSender

log = logging.getLogger("nbvh.server")


class _RestServer(uvicorn.Server):
    """uvicorn without signal handling of its own: signals belong to :func:`serve_forever`, which stops gRPC and
    REST together. (uvicorn >= 0.29 captures SIGINT/SIGTERM for the whole of ``serve``; the override this
    replaced, of ``install_signal_handlers``, had silently stopped applying when that method went away.)"""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


class ConfigurationError(RuntimeError):
    pass


def check_bind(config: ServerConfig, auth: Authenticator) -> None:
    """An open server (no tokens) is only ever reachable from this machine."""
    if auth.open_mode() and not is_loopback(config.host):
        raise ConfigurationError(
            f"refusing to serve on {config.host} without API tokens: create one with "
            "`nbvh-server token create --tenant NAME` (or bind 127.0.0.1)"
        )
    if bool(config.tls_cert) != bool(config.tls_key):
        raise ConfigurationError("TLS needs both --tls-cert and --tls-key")


@dataclass
class Endpoints:
    grpc_port: int
    http_port: int
    host: str
    tls: bool

    @property
    def grpc_target(self) -> str:
        return f"{self.host}:{self.grpc_port}"

    @property
    def http_url(self) -> str:
        return f"{'https' if self.tls else 'http'}://{self.host}:{self.http_port}"


class Server:
    """``await start()`` binds and serves; ``await stop()`` stops accepting, kills running workers (their jobs are
    queued again, without using up an attempt) and closes the stores."""

    def __init__(self, config: ServerConfig):
        self.config = config
        self.core = ServiceCore(config)
        self.auth = Authenticator(self.core.store, config.require_auth)
        self.limiter = RateLimiter(config, self.core.metrics)
        self.webhooks = WebhookSender(self.core.store, config, self.core.metrics)  # before any event is written
        self._grpc: grpc.aio.Server | None = None
        self._http: uvicorn.Server | None = None
        self._http_task: asyncio.Task | None = None
        self.endpoints: Endpoints | None = None

    async def start(self) -> Endpoints:
        config = self.config
        check_bind(config, self.auth)
        credentials = None
        if config.tls:
            credentials = grpc.ssl_server_credentials(
                [(Path(config.tls_key).read_bytes(), Path(config.tls_cert).read_bytes())]
            )
        await self.core.start()
        await self.webhooks.start()
        self._grpc, grpc_port, self._health = await build_grpc_server(
            self.core,
            self.auth,
            config.host,
            config.grpc_port,
            credentials,
            config.grpc_max_message_bytes,
            limiter=self.limiter,
            webhooks=WebhookApi(self.webhooks.hooks, config),
        )
        await self._grpc.start()
        self._health_task = asyncio.create_task(self._follow_readiness(), name="nbvh-health")
        http_port = -1
        if config.http_port >= 0:
            sock = socket.socket(socket.AF_INET6 if ":" in config.host else socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((config.host, config.http_port))
            http_port = sock.getsockname()[1]
            uv = uvicorn.Config(
                build_rest_app(self.core, self.auth, self.limiter, WebhookApi(self.webhooks.hooks, config)),
                log_level="warning",
                lifespan="off",
                ssl_certfile=config.tls_cert or None,
                ssl_keyfile=config.tls_key or None,
                timeout_graceful_shutdown=5,
            )
            self._http = _RestServer(uv)
            self._http_task = asyncio.create_task(self._http.serve(sockets=[sock]))
            while not self._http.started and not self._http_task.done():
                await asyncio.sleep(0.01)
        self.endpoints = Endpoints(
            grpc_port, http_port, "127.0.0.1" if config.host in ("0.0.0.0", "") else config.host, config.tls
        )
        return self.endpoints

    async def _follow_readiness(self, interval_s: float = 5.0) -> None:
        """gRPC health mirrors /readyz: NOT_SERVING while the job store, blob store or broker is unreachable, so
        load balancers and Kubernetes probes route around a replica that cannot do its work."""
        from grpc_health.v1 import health_pb2

        from nbvh.server.grpc_api import SERVICE_NAME

        serving = True
        while True:
            await asyncio.sleep(interval_s)
            ready = await asyncio.to_thread(self.core.ready)
            if ready != serving:
                serving = ready
                status = health_pb2.HealthCheckResponse.SERVING if ready else health_pb2.HealthCheckResponse.NOT_SERVING
                for name in ("", SERVICE_NAME):
                    await self._health.set(name, status)
                log.warning("readiness changed: %s", "ready" if ready else "not ready")

    async def stop(self) -> None:
        if getattr(self, "_health_task", None) is not None:
            self._health_task.cancel()
        if self._http is not None:
            self._http.should_exit = True
            if self._http_task is not None:
                await asyncio.gather(self._http_task, return_exceptions=True)
        if self._grpc is not None:
            await self._grpc.stop(grace=2.0)
        await self.limiter.close()
        await self.webhooks.stop()
        await self.core.stop()


async def serve_forever(config: ServerConfig, ports_file: Path | None = None) -> None:
    server = Server(config)
    endpoints = await server.start()
    if ports_file is not None:
        tmp = ports_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"grpc": endpoints.grpc_port, "http": endpoints.http_port}))
        tmp.replace(ports_file)
    mode = "open (no tokens, loopback only)" if server.auth.open_mode() else "bearer tokens"
    print(
        f"nbvh-server: gRPC on {config.host}:{endpoints.grpc_port}, REST on {config.host}:{endpoints.http_port}"
        f", data in {config.data_dir}, auth: {mode}",
        flush=True,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    print("nbvh-server: shutting down (running jobs are queued again)", flush=True)
    await server.stop()


class BackgroundServer:
    """A server on a thread of its own, for synchronous callers (the demo command, tests, notebooks)."""

    def __init__(self, config: ServerConfig):
        self.config = config
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="nbvh-server", daemon=True)
        self.server: Server | None = None

    def __enter__(self) -> Endpoints:
        self._thread.start()
        self.server = Server(self.config)
        return asyncio.run_coroutine_threadsafe(self.server.start(), self._loop).result(timeout=60)

    def __exit__(self, *_exc) -> None:
        if self.server is not None:
            asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(timeout=60)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
        self._loop.close()
