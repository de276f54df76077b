"""The README's "Where things are" table names every module of the four layers (or the folder it is in)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("proto", "client", "worker", "server")


def test_every_module_is_in_the_feature_table():
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Where things are") :]
    table = table[: table.index("\n## ", 4)]
    named = set(re.findall(r"`([\w./-]+)`", table))
    missing = []
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if path.name == "__init__.py" or path.name.endswith(("_pb2.py", "_pb2_grpc.py")) or "versions" in rel.parts:
                continue
            folders = {f"{p.as_posix()}/" for p in rel.parents if p != Path(".")}
            if rel.as_posix() not in named and not folders & named:
                missing.append(rel.as_posix())
    assert not missing, f"README.md's feature table names neither these modules nor their folders: {missing}"
