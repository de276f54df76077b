"""Command-line flags of the JobSpec knobs, derived from their declaration in the contract
(``service.proto``, read by :mod:`nbvh.proto.job_spec`); ``nbvh submit`` and ``nbvh-worker compress`` both use
them, so the two command lines take the same flags with the same help."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Collection
from typing import Any

from nbvh.proto import subdivision_choice
from nbvh.proto.job_spec import KNOBS, Knob, SpecError
from nbvh.proto.variants import VariantSyntaxError, parse_variant

VARIANT_HELP = (
    "variant selection, repeatable, later ones winning: SET=NAME (every prim whose set SET has NAME) or "
    "/Prim/Path{SET=NAME} (that prim only); a glTF's material variants are the set KHR_materials_variants. "
    "Sets not named keep the asset's own selection"
)


def _checked(knob: Knob) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        value = knob.kind(text)  # a ValueError here reads "invalid int value" in argparse's message
        try:
            knob.check(value)
        except SpecError as exc:
            raise argparse.ArgumentTypeError(exc.description) from None
        return value

    parse.__name__ = knob.kind.__name__
    return parse


def add_knob_flags(parser: argparse.ArgumentParser, *, check_ranges: bool, skip: Collection[str] = ()) -> None:
    """One flag per knob (not those in ``skip``), each defaulting to None ("the preset's"), stored under the
    JobSpec field name. ``check_ranges`` refuses out-of-range numbers at parse time (the engine's own command
    line); a service client leaves that to the server, which may accept more than this client knows."""
    for knob in KNOBS:
        if knob.field in skip:
            continue
        options: dict[str, Any] = {"dest": knob.field, "default": None, "help": knob.doc}
        if knob.kind is bool:
            options["action"] = argparse.BooleanOptionalAction
        elif knob.choices:
            options["choices"] = knob.choices
        else:
            options["type"] = _checked(knob) if check_ranges else knob.kind
        parser.add_argument(f"--{knob.flag}", **options)


def _variant(text: str) -> str:
    try:
        parse_variant(text)
    except VariantSyntaxError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


_variant.__name__ = "variant selection"


def add_variant_flag(parser: argparse.ArgumentParser) -> None:
    """``--variant SET=NAME`` (repeatable), checked at parse time, stored as ``variants`` (a list, maybe empty)."""
    parser.add_argument(
        "--variant", dest="variants", action="append", default=[], type=_variant, metavar="SET=NAME", help=VARIANT_HELP
    )


def _tolerance(text: str) -> float:
    value = float(text)
    problem = subdivision_choice.tolerance_problem(value)
    if problem or value == 0:
        raise argparse.ArgumentTypeError(problem or "must be positive")
    return value


_tolerance.__name__ = "tolerance"


def add_import_flags(parser: argparse.ArgumentParser) -> None:
    """The flags that choose what an import reads, as ``make_spec`` takes them: ``--variant`` (repeatable),
    ``--subdivision {refine,cage}`` and ``--subdivision-tolerance`` (None where not given: the default)."""
    add_variant_flag(parser)
    parser.add_argument(
        "--subdivision",
        choices=tuple(subdivision_choice.MODES),
        default=None,
        help="USD subdivision surfaces: refine with OpenSubdiv to the tolerance (default, what USD's renderers draw) "
        "or keep the control cage",
    )
    parser.add_argument(
        "--subdivision-tolerance",
        type=_tolerance,
        default=None,
        metavar="FRACTION",
        help="largest distance of the refined surface to the limit surface, as a fraction of the asset's "
        f"bounding-box diagonal (default {subdivision_choice.DEFAULT_TOLERANCE:g}); each mesh gets the coarsest "
        "level, at most 3, within it",
    )


def import_values(args: argparse.Namespace) -> dict[str, Any]:
    """``make_spec`` keywords of the import flags ``args`` holds."""
    return {
        "variants": getattr(args, "variants", []),
        "subdivision": getattr(args, "subdivision", None),
        "subdivision_tolerance": getattr(args, "subdivision_tolerance", None),
    }


def knob_values(args: argparse.Namespace) -> dict[str, Any]:
    """{JobSpec field: value} of the knob flags ``args`` holds (None where not given)."""
    return {k.field: getattr(args, k.field) for k in KNOBS if hasattr(args, k.field)}
