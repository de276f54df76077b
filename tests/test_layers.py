"""No module reaches up a layer: proto <- client <- worker <- server; the light modules stay light."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["proto", "client", "worker", "server"]


def imported_layers(path: Path) -> set[str]:
    layers = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else ([node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        )
        for name in names:
            parts = name.split(".")
            if len(parts) >= 2 and parts[0] == "nbvh" and parts[1] in ORDER:
                layers.add(parts[1])
    return layers


@pytest.mark.parametrize("layer", ORDER)
def test_layer_imports_only_downward(layer):
    allowed = set(ORDER[: ORDER.index(layer) + 1])
    offenders = {
        str(p.relative_to(ROOT)): sorted(imported_layers(p) - allowed)
        for p in (ROOT / layer).rglob("*.py")
        if imported_layers(p) - allowed
    }
    assert not offenders, f"{layer} imports from layers above it: {offenders}"


def test_no_generic_top_level_packages():
    import nbvh.client
    import nbvh.worker

    assert Path(nbvh.client.__file__).parent == ROOT / "client"
    assert Path(nbvh.worker.__file__).parent == ROOT / "worker"


HEAVY = ("torch", "trimesh", "pxr", "embreex", "onnx", "celery")
"""The engine's dependencies: what a module that does not train or import assets must not pull in."""


@pytest.mark.parametrize(
    "module",
    [
        "nbvh.client.query",  # the runtime SDK: numpy and onnxruntime only
        "nbvh.client.api",  # the API client
        "nbvh.server.core",  # the service answers, validates specs and inspects uploads without the engine
        "nbvh.worker.intake",  # the upload intake: standard library only
        "nbvh.proto.job_spec",
    ],
)
def test_light_modules_do_not_import_the_engine(module):
    # A fresh interpreter: this one has long imported torch for other tests.
    code = f"import sys, {module}\nprint(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert not out.stdout.strip(), f"importing {module} imports {out.stdout.strip()}"


def test_intake_does_not_import_the_importer():
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, nbvh.worker.intake\n"
            "print(' '.join(m for m in sys.modules if m.startswith('nbvh.worker.assets')))",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and not out.stdout.strip(), out.stdout + out.stderr
