"""What an import is asked to read, as opposed to how much it may read (:mod:`.limits`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from nbvh.proto import subdivision_choice
from nbvh.proto.nbvh.v1 import manifest_pb2
from nbvh.proto.nbvh.v1 import service_pb2 as pb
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

    @classmethod
    def from_spec(cls, spec: pb.JobSpec) -> ImportOptions:
        """What a job with ``spec`` reads (raises ``VariantSyntaxError`` / ``ValueError`` for a refused field; the
        service has validated it already)."""
        return cls._of(spec.variants, subdivision_choice.mode_word(spec.subdivision), spec.subdivision_tolerance)

    @classmethod
    def from_manifest(cls, source: manifest_pb2.SourceAsset) -> ImportOptions:
        """What the import of a bundle's asset read, from its manifest (a bundle older than these fields: the
        defaults of then, which are today's)."""
        return cls._of(source.variants, source.subdivision or "refine", source.subdivision_tolerance)

    @classmethod
    def _of(cls, variants: Iterable[str], mode: str, tolerance: float) -> ImportOptions:
        """The options the contract's fields spell (a tolerance of 0: the default)."""
        subdivision = SubdivisionOptions(mode=mode, tolerance=tolerance or subdivision_choice.DEFAULT_TOLERANCE)
        return cls(variants=tuple(parse_variants(variants)), subdivision=subdivision)
