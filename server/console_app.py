"""The web console on the REST app: its built files (``server/console/dist``, from ``npm run build``) at ``/ui``,
and ``GET /v1/whoami``, the tenant a token belongs to, which the console's sign-in shows.

The console is a static single-page app that calls the same ``/v1`` API with the same bearer token, so serving
it needs no session of its own: the files are public (they hold no data), every call they make is authenticated
as any other client's. Routing inside the app is in the URL fragment (``/ui/#/jobs/<id>``), so the server never
has to guess which unknown path is a page and which is a missing file. See docs/console.md.
"""

from __future__ import annotations

import mimetypes
import os
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response

from nbvh.server.auth import Authenticator

CONSOLE_DIST_ENV = "NBVH_CONSOLE_DIST"
"""Overrides where the built console is read from (a folder holding index.html)."""
DEFAULT_DIST = Path(__file__).resolve().parent / "console" / "dist"
"""In a checkout: server/console/dist; in the wheel: nbvh/server/console/dist (package data, setup.py)."""
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".map": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
    ".txt": "text/plain; charset=utf-8",
    ".wasm": "application/wasm",  # WebAssembly.instantiateStreaming refuses any other type
}
"""Fixed here rather than taken from the system's mime.types, which differs between machines (some map .mjs to
nothing, or .js to application/javascript); browsers refuse module scripts and streamed WASM of the wrong type."""
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; worker-src 'self' blob:; img-src 'self' blob: data:; "
    "style-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
"""The page runs only its own files (and WebAssembly, for onnxruntime-web); the token it holds cannot be sent
anywhere but this origin, and the page cannot be framed."""
BUILD_HINT = (
    "build it with `npm ci && npm run build` in server/console (scripts/bootstrap.sh does this when npm exists)"
)


def console_dist() -> Path:
    return Path(os.environ.get(CONSOLE_DIST_ENV) or DEFAULT_DIST)


def media_type(path: Path) -> str:
    return MEDIA_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"


def resolve(dist: Path, relative: str) -> Path | None:
    """The file under ``dist`` that ``relative`` names, or None: a name that leaves ``dist`` (``..``, an absolute
    path, a link pointing out) or names no regular file is simply not there."""
    if "\\" in relative or "\0" in relative:
        return None
    root = dist.resolve()
    candidate = (root / relative).resolve()
    if candidate != root and root not in candidate.parents:
        return None
    if candidate.is_dir():
        candidate = candidate / "index.html"
    return candidate if candidate.is_file() else None


def _problem(status: int, title: str, detail: str, code: str) -> JSONResponse:
    from nbvh.server.rest_api import problem

    return problem(status, title, detail, code)


def mount_console(app: FastAPI, auth: Authenticator, dist: Path | None = None) -> None:
    """Add ``/ui`` and ``/v1/whoami`` to the REST app. ``dist`` defaults to :func:`console_dist`, read on each
    request, so a build made while the server runs is served without a restart."""

    @app.get(
        "/v1/whoami",
        summary="The tenant of the caller's token",
        description="What the console's sign-in checks a token with: 401 for an unknown or revoked token.",
    )
    async def whoami(request: Request) -> dict:
        known = getattr(request.state, "nbvh_tenant", None)  # authenticated already by the rate limit
        tenant = known if known is not None else auth.tenant_for(request.headers.get("authorization"))
        return {"tenant": tenant, "open_mode": auth.open_mode()}

    @app.get("/ui", include_in_schema=False)
    async def ui_root() -> Response:
        return RedirectResponse("/ui/", status_code=308)

    @app.get("/ui/{path:path}", include_in_schema=False)
    async def ui_file(path: str) -> Response:
        folder = dist or console_dist()
        if not (folder / "index.html").is_file():
            return _problem(
                503, "Console not built", f"the web console is not built at {folder}: {BUILD_HINT}", "CONSOLE_NOT_BUILT"
            )
        found = resolve(folder, path or "index.html")
        if found is None:
            return _problem(404, "Not found", f"no console file at /ui/{path}", "NOT_FOUND")
        # Vite names the files under assets/ by their content hash, so they never change; anything else (index.html,
        # which names them) is checked afresh each time.
        hashed = found.parent.name == "assets"
        headers = {
            "Cache-Control": "public, max-age=31536000, immutable" if hashed else "no-cache",
            "X-Content-Type-Options": "nosniff",
        }
        if found.suffix == ".html":
            headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
        return FileResponse(found, media_type=media_type(found), headers=headers)
