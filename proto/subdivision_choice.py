"""The job spec's subdivision choice in words ("refine", "cage") and its tolerance's range: what the client's flags,
the server's validation and the importer's options share. Stdlib and the generated contract only."""

from __future__ import annotations

from nbvh.proto.enum_words import word_of
from nbvh.proto.nbvh.v1 import service_pb2 as pb

MODES = {"refine": pb.SUBDIVISION_REFINE, "cage": pb.SUBDIVISION_CAGE}
"""The words of the Subdivision enum; UNSPECIFIED reads as "refine"."""
DEFAULT_TOLERANCE = 0.002
"""Largest distance to the limit surface as a fraction of the bounding-box diagonal, when the spec sets none."""
MIN_TOLERANCE, MAX_TOLERANCE = 1e-6, 0.1
"""Finer would ask every mesh for the deepest level; coarser than a tenth of the asset is no refinement at all."""


def mode_word(value: int) -> str:
    """ "refine" or "cage" for a Subdivision enum value (UNSPECIFIED: "refine"); ValueError for an unknown one."""
    return word_of(value, MODES, "refine", "subdivision")


def tolerance_problem(tolerance: float) -> str:
    """Why ``tolerance`` is refused ("" when it is 0, the default, or in range)."""
    if tolerance == 0 or MIN_TOLERANCE <= tolerance <= MAX_TOLERANCE:
        return ""
    bounds = f"[{MIN_TOLERANCE:g}, {MAX_TOLERANCE:g}]"
    return f"must be in {bounds} (a fraction of the bounding-box diagonal), got {tolerance:g}"
