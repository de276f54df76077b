"""Run one Python fuzz target under atheris (libFuzzer's engine, Python coverage of the nbvh.* modules):

    python fuzz/run_python.py TARGET [libFuzzer flags] [CORPUS_DIR ...]

e.g. ``python fuzz/run_python.py obj -max_total_time=60 build/fuzz/corpus/obj``. Prefer ``scripts/fuzz.sh``, which
writes the seed corpus first and keeps crash inputs as regression files. Given files instead of folders, the
inputs are run once each (how a regression is replayed)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests.support

import importlib
import pkgutil

import atheris

with atheris.instrument_imports(include=["nbvh"]):
    from tests.support.fuzz_targets import python_targets

    TARGETS = python_targets()


def import_all(package: str) -> None:
    """Import ``package`` and every module below it (native extensions and generated code are skipped by
    atheris's instrumentation, which covers Python bytecode only)."""
    root = importlib.import_module(package)
    for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
        if info.name.rsplit(".", 1)[-1].startswith("_"):
            continue  # native extensions (_sah, _subdivision): nothing to instrument
        importlib.import_module(info.name)


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: run_python.py TARGET [libFuzzer flags]; targets: {', '.join(TARGETS)}")
    target = TARGETS[sys.argv[1]]
    assert target.run is not None
    with atheris.instrument_imports(include=["nbvh"]):
        for package in target.packages:
            import_all(package)

    def one_input(data: bytes) -> None:
        try:
            target.run(data)
        except target.refusals:
            pass

    atheris.Setup([sys.argv[0], *sys.argv[2:]], one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
