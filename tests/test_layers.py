"""No module reaches up a layer: proto <- client <- worker <- server."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["proto", "client", "worker", "server"]


def imported_layers(path: Path) -> set[str]:
    layers = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        for name in names:
            parts = name.split(".")
            if len(parts) >= 2 and parts[0] == "nbvh" and parts[1] in ORDER:
                layers.add(parts[1])
    return layers


@pytest.mark.parametrize("layer", ORDER)
def test_layer_imports_only_downward(layer):
    allowed = set(ORDER[:ORDER.index(layer) + 1])
    offenders = {str(p.relative_to(ROOT)): sorted(imported_layers(p) - allowed)
                 for p in (ROOT / layer).rglob("*.py") if imported_layers(p) - allowed}
    assert not offenders, f"{layer} imports from layers above it: {offenders}"


def test_no_generic_top_level_packages():
    import nbvh.client
    import nbvh.worker

    assert Path(nbvh.client.__file__).parent == ROOT / "client"
    assert Path(nbvh.worker.__file__).parent == ROOT / "worker"
