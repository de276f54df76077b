"""Variant selections as a job spec, the CLI and the importer spell them: ``SET=NAME`` or ``/Prim/Path{SET=NAME}``.

The second form is USD's own path syntax for a selection on one prim; the first selects on every prim that has a
variant set of that name (the usual case: a kit whose assets all carry ``modelingVariant``). A glTF asset's
``KHR_materials_variants`` is one variant set of that name. Stdlib only: the client checks the syntax before an
upload, the service validates specs, the importer applies them.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

MAX_VARIANTS = 64
"""Selections a job spec may carry."""
MAX_VARIANT_CHARS = 512
"""Characters in one selection."""
GLTF_VARIANT_SET = "KHR_materials_variants"
"""The set name a glTF asset's material variants go by."""

_NAME = r"[^\s{}=]+"
_SCOPED = re.compile(rf"(/[^{{}}=\s]*)\{{({_NAME})=([^{{}}=\n]+)\}}")
_GLOBAL = re.compile(rf"({_NAME})=([^{{}}=\n]+)")


class VariantSyntaxError(ValueError):
    """A selection that is not ``SET=NAME`` or ``/Prim/Path{SET=NAME}``."""


@dataclass(frozen=True)
class VariantChoice:
    """One requested selection."""

    variant_set: str
    """The variant set's name."""
    variant: str
    """The variant to select in it."""
    prim_path: str = ""
    """The one prim to select on (an absolute path), or "" for every prim that has the set."""

    def __str__(self) -> str:
        if self.prim_path:
            return f"{self.prim_path}{{{self.variant_set}={self.variant}}}"
        return f"{self.variant_set}={self.variant}"


def parse_variant(text: str) -> VariantChoice:
    """The choice ``text`` spells; raises :class:`VariantSyntaxError` naming the expected forms."""
    if len(text) > MAX_VARIANT_CHARS:
        raise VariantSyntaxError(f"variant selection longer than {MAX_VARIANT_CHARS} characters")
    scoped = _SCOPED.fullmatch(text)
    if scoped:
        path, variant_set, variant = scoped.groups()
        if path == "/" or path.endswith("/") or "//" in path:
            raise VariantSyntaxError(f"variant selection {text!r}: {path!r} is not a prim path")
        if variant.strip():
            return VariantChoice(variant_set, variant.strip(), path)
    plain = _GLOBAL.fullmatch(text)
    if plain and plain.group(2).strip():
        return VariantChoice(plain.group(1), plain.group(2).strip())
    raise VariantSyntaxError(
        f"variant selection {text!r}: expected SET=NAME (every prim with the set) or /Prim/Path{{SET=NAME}}"
    )


def parse_variants(texts: Iterable[str]) -> list[VariantChoice]:
    """Every selection of a spec, checked (count and syntax)."""
    texts = list(texts)
    if len(texts) > MAX_VARIANTS:
        raise VariantSyntaxError(f"at most {MAX_VARIANTS} variant selections, got {len(texts)}")
    return [parse_variant(t) for t in texts]
