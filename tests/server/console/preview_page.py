"""The bundle preview's harness page (server/console/src/preview/harness.html) in headless Chromium, for the preview
tests: a build of the console into a test folder (so a build the console tests or a developer run at the same time
is left alone), a loopback HTTP server for that build and the bundles, Playwright on Debian's ``chromium``, and the
preview's camera rays computed here the way docs/console-preview.md writes them. Chromium is found and launched
as for the console tests (tests/support/browser.py).

Without Chromium, Playwright, node or server/console/node_modules the tests are skipped saying which is missing;
under CI=true they fail instead."""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, ClassVar, NoReturn

import numpy as np
import pytest

from tests.support.browser import SCREENSHOTS, chromium_path, launch
from tests.support.processes import REPO, MissingBinary

CONSOLE = REPO / "server" / "console"
RESULTS = SCREENSHOTS
"""Where the preview tests leave their images: beside the console tests' screenshots (out/ is ignored by git)."""
HARNESS = "/ui/src/preview/harness.html"
"""The harness page's path: the build's base is /ui/ (as nbvh-server serves it) and Vite keeps the page's folder."""


def missing(reason: str) -> NoReturn:
    """Skip, or fail under CI=true, where everything the tests need is installed."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true but {reason}")
    pytest.skip(reason)


def chromium() -> str:
    try:
        return chromium_path()
    except MissingBinary as exc:
        missing(str(exc))


def build_console(out: Path) -> Path:
    """``vite build`` of server/console into ``out`` (the harness page, its scripts, onnxruntime-web's files)."""
    vite = CONSOLE / "node_modules" / ".bin" / "vite"
    if shutil.which("node") is None:
        missing("no node on PATH (apt-get install nodejs npm)")
    if not vite.exists():
        missing(f"{vite} is missing: run npm ci in server/console")
    subprocess.run(
        [str(vite), "build", "--outDir", str(out), "--emptyOutDir", "--logLevel", "error"],
        cwd=CONSOLE,
        check=True,
        timeout=300,
    )
    if not (out / HARNESS.removeprefix("/ui/")).is_file():
        raise AssertionError(f"the build has no {HARNESS}: is src/preview/harness.html a Vite input?")
    return out


class _Handler(SimpleHTTPRequestHandler):
    """/ui/... from the console build, /bundles/... from the bundle folder; module scripts and WebAssembly with the
    media types browsers insist on."""

    extensions_map: ClassVar[dict[str, str]] = {
        **SimpleHTTPRequestHandler.extensions_map,
        ".js": "text/javascript",
        ".mjs": "text/javascript",
        ".wasm": "application/wasm",
        ".nbvh": "application/octet-stream",
    }
    roots: ClassVar[dict[str, Path]] = {}

    def translate_path(self, path: str) -> str:
        path = path.split("?", 1)[0].split("#", 1)[0]
        for prefix, root in self.roots.items():
            if path.startswith(prefix):
                target = (root / path[len(prefix) :]).resolve()
                if target.is_relative_to(root.resolve()):
                    return str(target)
        return str(Path("/nonexistent"))

    def log_message(self, format: str, *args: Any) -> None:  # quiet: pytest shows failures, not every GET
        pass


@dataclass
class Site:
    """The loopback server: ``url(path)`` for a page, ``bundle_url(name)`` for a file of ``bundles``."""

    port: int
    bundles: Path

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def bundle_url(self, name: str) -> str:
        return f"/bundles/{name}"


@contextmanager
def serve(build: Path, bundles: Path) -> Iterator[Site]:
    """``build`` at /ui/ and ``bundles`` at /bundles/ on a loopback port, until the block ends."""
    handler = type("PreviewHandler", (_Handler,), {"roots": {"/ui/": build, "/bundles/": bundles}})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield Site(server.server_address[1], bundles)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


@functools.cache
def built_console() -> Path:
    """The console built once per test process into a temporary folder (removed at exit)."""
    chromium()
    folder = Path(tempfile.mkdtemp(prefix="nbvh-console-build-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return build_console(folder / "dist")


@contextmanager
def launch_chromium() -> Iterator[Any]:
    """Headless Chromium through Playwright (tests/support/browser.py: Debian's binary, no Playwright download)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing("Playwright is not installed in the venv (pip install playwright)")
    with sync_playwright() as p:
        try:
            browser = launch(p)
        except MissingBinary as exc:
            missing(str(exc))
        try:
            yield browser
        finally:
            browser.close()


class Preview:
    """One harness page with one bundle loaded; the methods call window.nbvhPreview."""

    def __init__(self, page) -> None:
        self.page = page
        self.console: list[str] = []
        page.on("console", lambda message: self.console.append(f"{message.type}: {message.text}"))
        page.on("pageerror", lambda error: self.console.append(f"pageerror: {error}"))

    def call(self, expression: str, *args: Any) -> Any:
        return self.page.evaluate(f"(args) => window.nbvhPreview.{expression}(...args)", list(args))


def open_preview(browser, site: Site, bundle_name: str, timeout_ms: int = 60_000) -> Preview:
    """The harness page showing ``site.bundles / bundle_name``, its network loaded."""
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    preview = Preview(page)
    page.goto(site.url(f"{HARNESS}?bundle={site.bundle_url(bundle_name)}"))
    page.wait_for_function("() => window.nbvhPreview !== undefined", timeout=timeout_ms)
    try:
        page.evaluate("() => window.nbvhPreview.ready")
    except Exception as exc:
        raise AssertionError(f"the preview did not load: {exc}\n" + "\n".join(preview.console)) from exc
    return preview


# -- the preview's camera (server/console/src/preview/camera.ts), written again from docs/console-preview.md ----------
@dataclass
class View:
    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_y_degrees: float

    def js(self) -> dict:
        return {
            "eye": self.eye.tolist(),
            "target": self.target.tolist(),
            "up": self.up.tolist(),
            "fovYDegrees": self.fov_y_degrees,
        }


def orbit_view(bmin, bmax, yaw: float = 0.6, pitch: float = 0.35, fov_y_degrees: float = 40.0) -> View:
    """The orbit camera's view of a box (Y up): centred, backed off until the bounding sphere fills the view."""
    lo, hi = np.asarray(bmin, np.float64), np.asarray(bmax, np.float64)
    target = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    distance = radius / np.sin(np.radians(fov_y_degrees) / 2) * 1.05
    offset = np.array([np.cos(pitch) * np.sin(yaw), np.sin(pitch), np.cos(pitch) * np.cos(yaw)])
    return View(target + distance * offset, target, np.array([0.0, 1.0, 0.0]), fov_y_degrees)


def camera_rays(view: View, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 origins and unit directions, row 0 at the top, pixel centres."""
    forward = view.target - view.eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, view.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    half = np.tan(np.radians(view.fov_y_degrees) / 2)
    i, j = np.meshgrid(np.arange(width), np.arange(height))
    x = (((i + 0.5) / width) * 2 - 1) * half * (width / height)
    y = (1 - ((j + 0.5) / height) * 2) * half
    d = forward + x.reshape(-1, 1) * right + y.reshape(-1, 1) * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = np.broadcast_to(view.eye, d.shape)
    return origins.astype(np.float32), d.astype(np.float32)


def write_png(path: Path, rgb: np.ndarray, scale: int = 4) -> Path:
    """An (H, W, 3) uint8 image, enlarged ``scale`` times (nearest), as PNG."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(np.ascontiguousarray(rgb, np.uint8))
    image.resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.Resampling.NEAREST).save(path)
    return path


# -- bundles built without training: the format's features, with random weights ---------------------------------------
def random_bundle(
    path: Path,
    tree,
    *,
    seed: int = 0,
    int8: bool = False,
    point_normals: bool = False,
    constant_albedo: tuple[float, float, float] | None = None,
) -> Path:
    """A bundle over ``tree`` (a CutTree) with the real ONNX graph and random weights: fp16, or int8 grid and layers
    with their scales (1.2); optionally the point-normal MLP (1.2) and a constant albedo (1.1)."""
    from nbvh.client.bundle import format as fmt
    from nbvh.client.bundle import write_bundle
    from nbvh.worker.engine.export_onnx import build_graph
    from tests.support.bundles import small_manifest, tiny_model_header

    lo, hi = tree.bmin[0].astype(np.float64), tree.bmax[0].astype(np.float64)
    margin = 0.05 * (hi - lo)
    dtype = fmt.DTYPE_INT8 if int8 else fmt.DTYPE_FP16
    header = tiny_model_header(
        node_count=tree.node_count,
        lod_count=tree.lod_count,
        norm_min=(lo - margin).astype(np.float32),
        norm_max=(hi + margin).astype(np.float32),
        grid_dtype=dtype,
        mlp_dtype=dtype,
        point_normal_width=8 if point_normals else 0,
        point_normal_layers=1 if point_normals else 0,
        constant_albedo=None if constant_albedo is None else np.array(constant_albedo, np.float32),
    )
    rng = np.random.default_rng(seed)
    tensors = []
    for t in header.tensors:
        if t.dtype == fmt.DTYPE_FP16:
            tensors.append(rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16))
        elif t.dtype == fmt.DTYPE_INT8:
            tensors.append(rng.integers(-127, 128, (t.rows, t.cols)).astype(np.int8))
        else:  # the scales of the int8 tensors: q * scale spans about [-1, 1]
            tensors.append(rng.uniform(0.5, 1.0, (t.rows, t.cols)).astype(np.float32) / 127)
    nodes = np.zeros(tree.node_count, fmt.NODE_DTYPE)
    nodes["bmin"], nodes["bmax"] = tree.bmin, tree.bmax
    nodes["child"], nodes["lod"] = tree.child, tree.lod
    manifest = small_manifest(header)
    manifest.node_count = tree.node_count
    del manifest.lods[:]
    write_bundle(path, manifest, header, nodes, tensors, build_graph(header).SerializeToString())
    return path
