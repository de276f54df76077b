"""``/ui``, the console's files (server/console_app.py), over HTTP on loopback but without a browser or a build:
the media types browsers insist on (module scripts, streamed WebAssembly), a clear 503 while the console is not
built, nothing outside the build folder reachable, and ``/v1/whoami``."""

from __future__ import annotations

import http.client
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import uvicorn
from fastapi import FastAPI

from nbvh.server.auth import Authenticator, create_token
from nbvh.server.console_app import CONSOLE_DIST_ENV, console_dist, mount_console, resolve
from nbvh.server.store.jobs import JobStore
from tests.support.service import fast_config


@dataclass
class Answer:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self):
        return json.loads(self.body)


class Loopback:
    """An ASGI app served by uvicorn on a thread; requests go out as written (http.client does not tidy paths,
    so ``..`` reaches the server as a client that means harm would send it)."""

    def __init__(self, app):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        while not self.server.started:
            time.sleep(0.005)

    def get(self, path: str, headers: dict[str, str] | None = None) -> Answer:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        try:
            conn.request("GET", path, headers=headers or {})
            r = conn.getresponse()
            return Answer(r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
        finally:
            conn.close()

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


@pytest.fixture
def store(tmp_path) -> Iterator[JobStore]:
    s = JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite'}")
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def serve() -> Iterator:
    started: list[Loopback] = []

    def start(app) -> Loopback:
        started.append(Loopback(app))
        return started[-1]

    yield start
    for s in started:
        s.close()


def built(folder: Path) -> Path:
    """A console build as Vite lays it out, plus onnxruntime-web's copied runtime."""
    (folder / "assets").mkdir(parents=True)
    (folder / "ort").mkdir()
    (folder / "index.html").write_text("<!doctype html><title>nbvh console</title>")
    (folder / "assets" / "main-abc123.js").write_text("export {};")
    (folder / "assets" / "main-abc123.css").write_text("body{}")
    (folder / "ort" / "ort-wasm-simd-threaded.wasm").write_bytes(b"\0asm\1\0\0\0")
    (folder / "ort" / "ort-wasm-simd-threaded.mjs").write_text("export default 1;")
    return folder


def console(store: JobStore, dist: Path | None) -> FastAPI:
    app = FastAPI()
    mount_console(app, Authenticator(store), dist)
    return app


def test_files_are_served_with_the_types_browsers_require(tmp_path, store, serve):
    http = serve(console(store, built(tmp_path / "dist")))
    assert http.get("/ui").headers["location"] == "/ui/"
    page = http.get("/ui/")
    assert page.status == 200 and page.headers["content-type"].startswith("text/html")
    assert "wasm-unsafe-eval" in page.headers["content-security-policy"]
    assert page.headers["cache-control"] == "no-cache"  # it names the hashed files of the current build
    for path, media_type in (
        ("assets/main-abc123.js", "text/javascript"),
        ("assets/main-abc123.css", "text/css"),
        ("ort/ort-wasm-simd-threaded.mjs", "text/javascript"),
        ("ort/ort-wasm-simd-threaded.wasm", "application/wasm"),
    ):
        got = http.get(f"/ui/{path}")
        assert got.status == 200, path
        assert got.headers["content-type"].split(";")[0] == media_type, path
        assert got.headers["x-content-type-options"] == "nosniff"
    assert "immutable" in http.get("/ui/assets/main-abc123.js").headers["cache-control"]
    assert http.get("/ui/ort/ort-wasm-simd-threaded.wasm").body == b"\0asm\1\0\0\0"


def test_an_unbuilt_console_answers_503_saying_how_to_build_it(tmp_path, store, serve):
    http = serve(console(store, tmp_path / "nothing-here"))
    for path in ("/ui/", "/ui/assets/main.js"):
        got = http.get(path)
        assert got.status == 503
        assert got.headers["content-type"] == "application/problem+json"
        body = got.json()
        assert body["code"] == "CONSOLE_NOT_BUILT" and "npm run build" in body["detail"]


def test_nothing_outside_the_build_is_reachable(tmp_path, store, serve):
    dist = built(tmp_path / "dist")
    (tmp_path / "secret.txt").write_text("jobs.sqlite's neighbour")
    (dist / "assets" / "link.txt").symlink_to(tmp_path / "secret.txt")
    http = serve(console(store, dist))
    for path in (
        "/ui/../secret.txt",
        "/ui/%2e%2e/secret.txt",
        "/ui/..%2fsecret.txt",
        "/ui/assets/..%2f..%2fsecret.txt",
        "/ui/assets/link.txt",
        "/ui/%2fetc%2fpasswd",
        "/ui/..%5csecret.txt",
        "/ui/missing.js",
    ):
        got = http.get(path)
        assert got.status in (400, 404), path  # 400: the HTTP server refuses the request line itself
        assert b"neighbour" not in got.body, path
    assert resolve(dist, "../secret.txt") is None and resolve(dist, "/etc/passwd") is None
    assert resolve(dist, "assets") is None  # a folder without index.html is no file
    assert resolve(dist, "") == (dist / "index.html").resolve()


def test_whoami_names_the_tokens_tenant_and_is_documented(tmp_path, serve):
    from nbvh.server.core import ServiceCore
    from nbvh.server.rest_api import build_rest_app

    core = ServiceCore(fast_config(tmp_path / "data"))
    try:
        app = build_rest_app(core, Authenticator(core.store))
        http = serve(app)
        assert http.get("/v1/whoami").json() == {"tenant": "default", "open_mode": True}
        token = create_token(core.store, "studio-a").secret
        refused = http.get("/v1/whoami")  # a token exists now: anonymous callers are refused
        assert refused.status == 401 and refused.json()["code"] == "UNAUTHENTICATED"
        me = http.get("/v1/whoami", headers={"Authorization": f"Bearer {token}"})
        assert me.json() == {"tenant": "studio-a", "open_mode": False}
        documented = app.openapi()["paths"]["/v1/whoami"]["get"]
        assert documented["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/Whoami")
        assert "/ui/{path}" not in app.openapi()["paths"]  # the console's files are no API
    finally:
        core.store.close()


def test_the_build_folder_can_be_moved(tmp_path, monkeypatch):
    monkeypatch.setenv(CONSOLE_DIST_ENV, str(tmp_path))
    assert console_dist() == tmp_path
    monkeypatch.delenv(CONSOLE_DIST_ENV)
    assert console_dist().parts[-2:] == ("console", "dist") and os.path.isabs(console_dist())
