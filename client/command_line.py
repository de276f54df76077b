"""The global flags of the three command lines (``nbvh``, ``nbvh-worker``, ``nbvh-server``): the same flags, with
the same meaning, accepted before or after any subcommand name (``nbvh -q submit ...`` and
``nbvh submit -q ...`` alike), at any depth (``nbvh jobs list -q``)."""

from __future__ import annotations

import argparse
from importlib import metadata
from typing import Any

QUIET_HELP = "less output: no progress bars, only results (and errors)"


def _version() -> str:
    try:
        return metadata.version("nbvh")
    except metadata.PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


class _Subcommand(argparse.ArgumentParser):
    """A subcommand's parser: takes the global flags too. SUPPRESS keeps a value given before the subcommand name
    when it is not repeated after it."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help=QUIET_HELP)

    def add_subparsers(self, **kwargs: Any):
        kwargs.setdefault("parser_class", _Subcommand)
        return super().add_subparsers(**kwargs)


class CommandLine(argparse.ArgumentParser):
    """The top-level parser of a command line: ``-q/--quiet`` and ``--version`` here and (``-q``) in every
    subcommand created through :meth:`add_subparsers`."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
        self.add_argument("--version", action="version", version=f"%(prog)s {_version()}")

    def add_subparsers(self, **kwargs: Any):
        kwargs.setdefault("parser_class", _Subcommand)
        return super().add_subparsers(**kwargs)
