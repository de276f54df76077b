"""A loopback HTTP proxy in front of a real object store (MinIO), for fault tests: every request is forwarded as
it came (its ``Host`` header too, so presigned SigV4 URLs made for the proxy's address verify at the store), and
``on_response`` sees each forwarded request with the store's answer before the client gets it, so a test can act
at an exact moment, e.g. kill the worker whose staging upload the store has just accepted.

Give the server the proxy's ``endpoint`` as ``--s3-public-endpoint-url``: the presigned URLs that workers get then
go through the proxy, while the server's own S3 calls still go straight to the store.
"""

from __future__ import annotations

import http.client
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass(frozen=True)
class Forwarded:
    method: str
    path: str
    """The request's path, query included."""
    status: int
    """The store's answer."""


HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "te", "trailer", "upgrade", "proxy-connection"}


class ObjectStoreProxy:
    """``with ObjectStoreProxy(upstream_port, on_response) as proxy: proxy.endpoint``. ``forwarded`` lists every
    request in order."""

    def __init__(self, upstream_port: int, on_response: Callable[[Forwarded], None] | None = None):
        self.upstream_port = upstream_port
        self.on_response = on_response
        self.forwarded: list[Forwarded] = []
        self._lock = threading.Lock()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *_args) -> None:  # presigned URLs are credentials: keep them out of logs
                pass

            def _forward(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(length) if length else b""
                upstream = http.client.HTTPConnection("127.0.0.1", proxy.upstream_port, timeout=120)
                try:
                    upstream.putrequest(self.command, self.path, skip_host=True, skip_accept_encoding=True)
                    for name, value in self.headers.items():
                        if name.lower() not in HOP_BY_HOP:
                            upstream.putheader(name, value)
                    upstream.endheaders(body or None)
                    response = upstream.getresponse()
                    data = response.read()
                    headers = [(k, v) for k, v in response.getheaders() if k.lower() not in HOP_BY_HOP]
                    status = response.status
                finally:
                    upstream.close()
                seen = Forwarded(self.command, self.path, status)
                with proxy._lock:
                    proxy.forwarded.append(seen)
                if proxy.on_response is not None:
                    proxy.on_response(seen)
                self.send_response(status)
                for name, value in headers:
                    if name.lower() != "content-length":
                        self.send_header(name, value)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(data)

            def _handle(self) -> None:
                try:
                    self._forward()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client is gone (a test killed it): nothing to answer

            do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _handle

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="s3-proxy", daemon=True)

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def __enter__(self) -> ObjectStoreProxy:
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=10)
