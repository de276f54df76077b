"""Settings dataclasses, declared once: every field's docstring is its documentation, and the same field is read
from an environment variable and offered as a command-line flag. Used by the engine's configuration (its
``--help``), the distributed worker's settings (``NBVH_WORKER_*``) and the server's (``NBVH_SERVER_*``).

Standard library only: the server's command line imports it without the engine.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import os
import textwrap
import typing
from collections.abc import Collection
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
TRUE_WORDS, FALSE_WORDS = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")
SCALARS = (bool, int, float, str, Path)
"""The field types that have an environment variable and a flag."""


@cache
def field_docs(cls: type) -> dict[str, str]:
    """{field name: the string literal that follows its declaration}, white space folded."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, following in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


@cache
def scalar_fields(cls: type) -> dict[str, type]:
    """{field name: type} of the fields of ``cls`` whose type is one of :data:`SCALARS`, in declaration order."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if hints[f.name] in SCALARS}


def parse_value(kind: type, raw: str, name: str = "value") -> Any:
    """``raw`` (an environment variable's text) as a ``kind``; a bool takes 1/true/yes/on and 0/false/no/off."""
    if kind is bool:
        word = raw.strip().lower()
        if word not in TRUE_WORDS + FALSE_WORDS:
            raise ValueError(f"{name}={raw!r}: expected one of {', '.join(TRUE_WORDS + FALSE_WORDS[:-1])}")
        return word in TRUE_WORDS
    try:
        return kind(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r}: expected {kind.__name__}") from None


def env_name(prefix: str, field: str) -> str:
    return f"{prefix}{field.upper()}"


def from_env(
    cls: type[T], prefix: str, overrides: dict[str, Any] | None = None, environ: typing.Mapping[str, str] | None = None
) -> T:
    """``cls``'s defaults, then every ``<prefix><FIELD>`` environment variable, then the ``overrides`` that are
    not None (a command line's given flags)."""
    environ = os.environ if environ is None else environ
    values: dict[str, Any] = {}
    for name, kind in scalar_fields(cls).items():  # type: ignore[arg-type]  # a class is hashable
        raw = environ.get(env_name(prefix, name))
        if raw is not None:
            values[name] = parse_value(kind, raw, env_name(prefix, name))
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return cls(**values)


def add_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    prefix: str,
    names: Collection[str] | None = None,
    help_overrides: dict[str, str] | None = None,
) -> None:
    """A ``--field-name`` flag for each scalar field of ``cls`` (or those in ``names``), stored under the field
    name with default None (so :func:`from_env` keeps the environment's value); bools get ``--no-...`` too. The
    help is the field's docstring and names the environment variable."""
    docs, fields = field_docs(cls), scalar_fields(cls)
    for name in names if names is not None else fields:
        kind = fields[name]
        text = (help_overrides or {}).get(name, docs.get(name, ""))
        options: dict[str, Any] = {
            "dest": name,
            "default": None,
            "help": f"{text} (env {env_name(prefix, name)})".replace("%", "%%"),
        }
        if kind is bool:
            options["action"] = argparse.BooleanOptionalAction
        else:
            options["type"] = kind
        parser.add_argument(f"--{name.replace('_', '-')}", **options)


def flag_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """{field: value} of the flags :func:`add_flags` added to ``args`` (None where not given)."""
    return {name: getattr(args, name) for name in scalar_fields(cls) if hasattr(args, name)}
