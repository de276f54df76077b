"""Naming the culprit of a refused upload: the upload itself, or one member of it. Every message starts with
the culprit's label, so whoever uploaded the file can act on it without further context."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import PackageError


@dataclass(frozen=True)
class Culprit:
    """Who an error is about: the upload, or one file inside it. Every message starts with ``label``."""

    label: str
    source: str
    where: str | None = None

    @staticmethod
    def upload(filename: str) -> Culprit:
        return Culprit(label=repr(filename) if filename else "the upload", source=filename)

    def member(self, name: str) -> Culprit:
        return Culprit(label=f"{self.label} member {name!r}", source=self.source, where=name)

    def error(self, code: str, message: str, *, where: str | None = None) -> PackageError:
        return PackageError(code, f"{self.label}: {message}", source=self.source, where=where or self.where)


def listing(names: list[str], most: int = 8) -> str:
    shown = ", ".join(repr(n) for n in names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")
