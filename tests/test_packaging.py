"""The `nbvh` distribution along the layers (pyproject.toml): the wheel installs the SDK alone, with the C++
runtime inside it, and the extras' commands say what to install; requires-python tells the truth.

The slow tests build the wheel from the package sources (an isolated build, as `pip wheel` does for a user),
install it alone into a fresh virtual environment (its base dependencies from the package index) and use it there:
`nbvh inspect`, `nbvh query` on the native backend, `nbvh submit` against a server run from the development
environment. About two minutes, most of it the build and the install."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("proto", "client", "worker", "server")
RUNTIME_IN_WHEEL = "nbvh/client/query/lib/libnbvh_runtime.so"
PACKAGE_SOURCES = ("pyproject.toml", "setup.py", "README.md", *LAYERS)


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _minimum_python() -> tuple[int, int]:
    spec = _pyproject()["project"]["requires-python"]
    match = re.fullmatch(r">=\s*(\d+)\.(\d+)", spec.strip())
    assert match, f"requires-python {spec!r}: expected '>=X.Y'"
    return int(match.group(1)), int(match.group(2))


# ---- fast: requires-python ---------------------------------------------------------------------------------------


def _python_files() -> list[Path]:
    return [
        p
        for layer in LAYERS
        for p in sorted((ROOT / layer).rglob("*.py"))
        if not p.name.endswith(("_pb2.py", "_pb2_grpc.py"))
    ]


def test_the_checkers_target_the_promised_python():
    major, minor = _minimum_python()
    config = _pyproject()["tool"]
    assert config["mypy"]["python_version"] == f"{major}.{minor}"
    assert config["ruff"]["target-version"] == f"py{major}{minor}"


def _imports(tree: ast.AST, name: str) -> list[ast.AST]:
    return [
        node
        for node in ast.walk(tree)
        if (isinstance(node, ast.Import) and any(a.name.split(".")[0] == name for a in node.names))
        or (isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == name)
    ]


def _guarded_tomllib(tree: ast.AST) -> set[int]:
    """The tomllib imports with a tomli fallback beside them: ``try: import tomllib / except ...: import tomli``,
    or ``if sys.version_info >= (3, 11): import tomllib / else: import tomli``."""
    guarded = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(_imports(h, "tomli") for h in node.handlers):
            body = node.body
        elif (
            isinstance(node, ast.If)
            and "version_info" in ast.unparse(node.test)
            and _imports(ast.Module(body=node.orelse, type_ignores=[]), "tomli")
        ):
            body = node.body
        else:
            continue
        guarded |= {id(i) for stmt in body for i in _imports(stmt, "tomllib")}
    return guarded


def test_tomllib_has_its_fallback_where_python_310_is_promised():
    """tomllib is 3.11+: under a 3.10 promise every import of it has a tomli fallback beside it, and tomli is a
    base dependency for Python < 3.11."""
    if _minimum_python() >= (3, 11):
        pytest.skip("requires-python is 3.11+: tomllib is always there")
    unguarded = []
    for path in _python_files():
        tree = ast.parse(path.read_text(), str(path))
        guarded = _guarded_tomllib(tree)
        unguarded += [f"{path.relative_to(ROOT)}:{n.lineno}" for n in _imports(tree, "tomllib") if id(n) not in guarded]
    assert not unguarded, f"tomllib imported without a tomli fallback: {unguarded}"
    base = _pyproject()["project"]["dependencies"]
    assert any(re.match(r"tomli\b.*python_version\s*<\s*['\"]3\.11['\"]", d) for d in base), base


def _python(version: tuple[int, int]) -> str | None:
    """An interpreter of exactly ``version`` on this machine (PATH, then pyenv's versions), or None."""
    name = f"python{version[0]}.{version[1]}"
    pyenv = sorted(Path.home().glob(f".pyenv/versions/{version[0]}.{version[1]}*/bin/{name}"))
    candidates = [shutil.which(name), *pyenv]
    for candidate in candidates:
        if candidate is None:
            continue
        probe = subprocess.run([str(candidate), "-c", "import sys; print(sys.version_info[:2])"], capture_output=True)
        if probe.returncode == 0 and probe.stdout.decode().strip() == str(version):
            return str(candidate)
    return None


def test_the_layers_compile_under_the_oldest_promised_python():
    """Syntax newer than requires-python (except*, PEP 695 generics, ...) fails here: compiled by that interpreter
    where the machine has it, else parsed with ast's feature_version (best effort)."""
    oldest = _minimum_python()
    interpreter = _python(oldest)
    files = [str(p) for p in _python_files()]
    if interpreter is None:
        bad = []
        for path in files:
            try:
                ast.parse(Path(path).read_text(), path, feature_version=oldest)
            except SyntaxError as exc:
                bad.append(f"{path}: {exc}")
        assert not bad, bad
        return
    code = "import sys\nfor p in sys.argv[1:]:\n    compile(open(p, encoding='utf-8').read(), p, 'exec')\n"
    out = subprocess.run([interpreter, "-c", code, *files], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"{interpreter} cannot compile the layers:\n{out.stderr[-3000:]}"


# ---- slow: the wheel, installed alone ----------------------------------------------------------------------------


def _run(args, *, timeout: float, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kwargs)


def _sources() -> list[str]:
    """The package sources (tracked or new, not ignored), as the images' build context holds them, plus the C++
    runtime."""
    out = _run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", *PACKAGE_SOURCES],
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    return [f for f in out.stdout.splitlines() if (ROOT / f).is_file()]


class Installed:
    """The wheel, and a fresh virtual environment with it installed alone."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.timings: dict[str, float] = {}
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("NBVH_", "PYTHON", "VIRTUAL_ENV"))}
        self.env["HOME"] = str(folder / "home")  # no client profile of the developer's
        (folder / "home").mkdir()

    def build(self) -> None:
        src = self.folder / "src"
        for rel in _sources():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
        started = time.monotonic()
        # From a copy: a clean build folder (nothing stale from the checkout's build/), and no race with the
        # developer's own builds. NBVH_REQUIRE_RUNTIME: a wheel without the C++ runtime fails here.
        env = {**self.env, "NBVH_REQUIRE_RUNTIME": "1"}
        out = _run(
            [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", self.folder / "dist", src],
            timeout=600,
            env=env,
        )
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        self.timings["wheel build"] = time.monotonic() - started
        (self.wheel,) = (self.folder / "dist").glob("nbvh-*.whl")

    def install(self) -> None:
        started = time.monotonic()
        venv = self.folder / "venv"
        out = _run([sys.executable, "-m", "venv", venv], timeout=120)
        assert out.returncode == 0, out.stderr
        self.bin = venv / "bin"
        out = _run(
            [self.bin / "python", "-m", "pip", "install", "-q", "--disable-pip-version-check", self.wheel],
            timeout=600,
            env=self.env,
        )
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        self.timings["install"] = time.monotonic() - started

    def run(self, command: str, *args, timeout: float = 120) -> subprocess.CompletedProcess:
        """A command of the venv, from a folder outside the checkout (so nothing of it is on sys.path)."""
        return _run([self.bin / command, *args], timeout=timeout, env=self.env, cwd=self.folder)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    if shutil.which("cmake") is None:
        pytest.skip("cmake not found: the wheel would have no C++ runtime")
    box = Installed(tmp_path_factory.mktemp("packaging"))
    box.build()
    box.install()
    print(
        f"\n{box.wheel.name}: {box.wheel.stat().st_size / 1e6:.2f} MB; "
        + ", ".join(f"{k} {v:.0f} s" for k, v in box.timings.items())
    )
    return box


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    """A tiny trained bundle, made by the development environment's engine."""
    from tests.support.assets import write_test_glb

    folder = tmp_path_factory.mktemp("bundle")
    asset = write_test_glb(folder / "parts.glb")
    out = folder / "parts.nbvh"
    proc = _run(
        [
            sys.executable,
            "-m",
            "nbvh.worker.cli",
            "-q",
            "compress",
            asset,
            "-o",
            out,
            "--preset",
            "tiny",
            "--steps",
            "40",
        ],
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out


@pytest.mark.slow
def test_the_wheel_carries_the_runtime_and_the_engine_does_not_come_with_it(installed):
    names = zipfile.ZipFile(installed.wheel).namelist()
    assert RUNTIME_IN_WHEEL in names
    metadata = zipfile.ZipFile(installed.wheel).read("nbvh-0.1.0.dist-info/METADATA").decode()
    base = [line for line in metadata.splitlines() if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert not [line for line in base if "torch" in line], base
    for module in ("torch", "trimesh", "embreex", "pxr", "fastapi", "sqlalchemy", "celery"):
        out = installed.run("python", "-c", f"import {module}")
        assert out.returncode != 0 and "ModuleNotFoundError" in out.stderr, f"{module} is importable: {out}"
    out = installed.run(
        "python", "-c", "import nbvh.client.query, nbvh.client.api, nbvh.client.cli, nbvh.proto.job_spec"
    )
    assert out.returncode == 0, out.stderr
    # The extras' commands refuse with what to install, not with a traceback.
    for command, extra in (("nbvh-worker", "engine"), ("nbvh-server", "server")):
        out = installed.run(command, "--help")
        assert out.returncode == 1, out
        assert f"pip install 'nbvh[{extra}]'" in out.stderr and "Traceback" not in out.stderr, out.stderr


@pytest.mark.slow
def test_inspect_and_query_on_the_native_runtime_of_the_wheel(installed, bundle, tmp_path):
    out = installed.run("nbvh", "inspect", bundle, "--json")
    assert out.returncode == 0, out.stderr
    assert '"manifest"' in out.stdout or '"sections"' in out.stdout, out.stdout[:500]
    # The runtime the wheel carries, not the checkout's build/runtime.
    out = installed.run("python", "-c", "from nbvh.client.query import native; print(native.library_path())")
    assert out.returncode == 0, out.stderr
    site = installed.folder / "venv"
    assert out.stdout.strip().startswith(str(site)) and out.stdout.strip().endswith(RUNTIME_IN_WHEEL), out.stdout
    rng = np.random.default_rng(0)
    target = rng.uniform(-0.3, 0.3, (512, 3)) + np.array([0.4, 0.0, 0.0])
    direction = rng.normal(size=(512, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    rays = np.hstack([target - 3.0 * direction, direction]).astype(np.float32)
    np.save(tmp_path / "rays.npy", rays)
    hits = {}
    for backend in ("native", "onnxruntime"):
        result = tmp_path / f"{backend}.npy"
        out = installed.run(
            "nbvh", "query", bundle, "--rays", tmp_path / "rays.npy", "-o", result, "--backend", backend
        )
        assert out.returncode == 0, out.stderr
        assert f"({backend})" in out.stderr, out.stderr
        hits[backend] = np.load(result)["hit"].astype(bool)
    assert hits["native"].mean() > 0.3, hits["native"].mean()
    assert (hits["native"] == hits["onnxruntime"]).mean() > 0.97


@pytest.mark.slow
def test_submit_from_the_wheel_to_a_running_server(installed, tmp_path):
    from tests.support.assets import write_test_glb
    from tests.support.service import ONE_SLOT, ServerProcess

    asset = write_test_glb(tmp_path / "parts.glb", seed=7)
    server = ServerProcess(tmp_path / "data", *ONE_SLOT).start(ready=True)
    try:
        out = installed.run(
            "nbvh",
            "-q",
            "submit",
            asset,
            "--server",
            server.target,
            "--preset",
            "tiny",
            "--steps",
            "40",
            "-o",
            tmp_path / "parts.nbvh",
            timeout=300,
        )
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:] + server.log_tail()
    finally:
        server.stop()
    out = installed.run("nbvh", "inspect", tmp_path / "parts.nbvh")
    assert out.returncode == 0, out.stderr
