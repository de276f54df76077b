"""The extras of the nbvh distribution (pyproject.toml): which are installed, and a clear error instead of an
ImportError traceback when a command of a missing one runs (``nbvh-worker`` needs ``nbvh[engine]``,
``nbvh-server`` ``nbvh[server]``).

What an extra holds is read from the installed distribution's own metadata, so the one list stays pyproject.toml's.
A requirement with a marker other than its extra (``meshopt; python_version >= '3.11'``) is not checked here."""

from __future__ import annotations

import importlib
import re
import sys
from collections.abc import Callable, Sequence
from importlib import metadata

DISTRIBUTION = "nbvh"
_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)(\[[^\]]*\])?")
_EXTRA = re.compile(r"""^\s*extra\s*==\s*["']([^"']+)["']\s*$""")


def _requirements() -> list[tuple[str, set[str], str]] | None:
    """(name, its extras, the extra that asks for it) per requirement of an extra; None without nbvh's metadata
    (a source checkout on sys.path, not installed)."""
    try:
        requires = metadata.requires(DISTRIBUTION) or []
    except metadata.PackageNotFoundError:
        return None
    out = []
    for requirement in requires:
        spec, _, marker = requirement.partition(";")
        extra = _EXTRA.match(marker)
        name = _NAME.match(spec)
        if extra is None or name is None:  # a base requirement, or a marker beyond the extra
            continue
        extras = {e.strip() for e in (name.group(2) or "[]")[1:-1].split(",") if e.strip()}
        out.append((name.group(1), extras, extra.group(1)))
    return out


def missing(extra: str) -> list[str]:
    """The distributions that ``nbvh[extra]`` needs and this environment lacks (nbvh[engine] inside [server]
    counted too); empty when nothing is missing or nbvh is not installed."""
    requirements = _requirements()
    if requirements is None:
        return []
    lacking: list[str] = []
    seen: set[str] = set()
    todo = [extra]
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        seen.add(current)
        for name, extras, wanted_by in requirements:
            if wanted_by != current:
                continue
            if name.lower().replace("_", "-") == DISTRIBUTION:
                todo.extend(extras)
                continue
            try:
                metadata.distribution(name)
            except metadata.PackageNotFoundError:
                lacking.append(name)
    return lacking


def install_hint(extras: Sequence[str]) -> str:
    return f"pip install 'nbvh[{','.join(extras)}]'"


def launch(command: str, extras: Sequence[str], module: str, argv: Sequence[str] | None = None) -> int:
    """Run ``module.main(argv)`` for ``command`` when ``extras`` are installed; otherwise say which to install."""
    lacking = sorted({name for extra in extras for name in missing(extra)}, key=str.lower)
    if lacking:
        more = f" and {len(lacking) - 6} more" if len(lacking) > 6 else ""
        return _refuse(command, extras, ", ".join(lacking[:6]) + more)
    try:
        main: Callable[..., int] = importlib.import_module(module).main
    except ModuleNotFoundError as exc:  # nbvh not installed through pip (no metadata), or a broken environment
        if (exc.name or "nbvh").split(".")[0] == DISTRIBUTION:
            raise
        return _refuse(command, extras, exc.name or str(exc))
    return main(argv)


def _refuse(command: str, extras: Sequence[str], lacking: str) -> int:
    print(
        f"{command} needs nbvh[{','.join(extras)}], which is not installed here (missing: {lacking}).\n"
        f"Install it with: {install_hint(extras)}",
        file=sys.stderr,
    )
    return 1
