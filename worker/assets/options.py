"""What an import is asked to read, as opposed to how much it may read (:mod:`.limits`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from nbvh.proto.variants import VariantChoice, parse_variants

from .subdivision import SubdivisionOptions


@dataclass(frozen=True)
class ImportOptions:
    """Choices a user makes about an asset's content. Every field is part of what a job builds."""

    variants: tuple[VariantChoice, ...] = ()
    """Variant selections applied before anything is read (``SET=NAME`` or ``/Prim/Path{SET=NAME}``, later entries
    winning); sets not named keep the asset's authored selection. A set or variant the asset lacks raises
    ``AssetError(code="unknown_variant")``."""
    subdivision: SubdivisionOptions = field(default_factory=SubdivisionOptions)
    """How USD subdivision surfaces are imported: refined with OpenSubdiv to a tolerance (the default), or as their
    control cage (docs/assets.md, "Subdivision surfaces")."""

    @classmethod
    def with_variants(cls, texts: Iterable[str]) -> ImportOptions:
        """Options selecting the variants ``texts`` spell (raises ``VariantSyntaxError`` for a malformed one)."""
        return cls(variants=tuple(parse_variants(texts)))
