"""USD variant sets: applying the requested selections before the import reads a prim, and listing every set.

Selections are authored on the stage's session layer, so the asset's files are never touched and composition does
the rest (a selection can bring in references, payloads and prims of its own). A selection can also reveal variant
sets nested inside the chosen variant, so choices are applied in rounds until nothing changes.

Only prims the stage traverses can take a selection: the inside of a native instance is its prototype's, shared by
every instance, and USD does not allow editing it per instance. The instance prim itself (``instanceable = true``)
can take one, which changes the prototype it uses.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from pxr import Sdf, Usd

from nbvh.proto.variants import VariantChoice
from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .report import WarningLog

MAX_ROUNDS = 16
"""Rounds of selection (each may reveal nested sets); a deeper nesting than this is not a real asset."""
MAX_LISTED = 1000
"""Variant sets listed in the report; a kit of thousands of assets gets a count for the rest."""


def select_variants(stage: Usd.Stage, choices: Sequence[VariantChoice], source: str) -> None:
    """Author ``choices`` on the session layer of ``stage``.

    A choice with a prim path applies to that prim; one without applies to every prim whose set of that name has
    the variant (kits reuse set names: a vehicle's ``wheels`` picks a vehicle, each wheel's ``wheels`` a rim).
    Raises ``unknown_variant`` for a choice that selects nothing: a prim that does not exist or lacks the set or
    the variant, or a set no selectable prim has with that variant."""
    if not choices:
        return
    offered: list[set[str] | None] = [None] * len(choices)  # per choice: the variants its set offered; None: no set
    applied = [False] * len(choices)
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for _ in range(MAX_ROUNDS):
            edits: list[tuple[Sdf.Path, str, str]] = []
            for prim in _prims_with_sets(stage):
                edits.extend(_edits_for(prim, choices, offered, applied))
            if not edits:
                break
            # Outermost first: a selection recomposes the prim's subtree, so the prims found below it may be gone
            # (the next round finds what replaced them).
            for path, set_name, variant in sorted(edits, key=lambda e: e[0].pathElementCount):
                prim = stage.GetPrimAtPath(path)
                if prim:
                    prim.GetVariantSets().GetVariantSet(set_name).SetVariantSelection(variant)
    for choice, variants, done in zip(choices, offered, applied):
        if done:
            continue
        if variants is None:
            message = _no_set_message(stage, choice, source)
        else:
            has = ", ".join(sorted(variants)) or "none"
            if choice.prim_path:
                what = f"{choice.prim_path}'s variant set '{choice.variant_set}' has no variant '{choice.variant}'"
                message = f"{source}: variant selection {choice}: {what} (it has: {has})"
            else:
                what = f"no variant set '{choice.variant_set}' has a variant '{choice.variant}'"
                message = f"{source}: variant selection {choice}: {what} (between them they have: {has})"
        raise AssetError(errors.UNKNOWN_VARIANT, message, source=source)


def list_variant_sets(stage: Usd.Stage, log: WarningLog, source: str) -> list[dict[str, Any]]:
    """Every variant set of the composed stage: prim, set, selection ("" when none is authored) and variants."""
    listed: list[dict[str, Any]] = []
    total = 0
    for prim in _prims_with_sets(stage):
        sets = prim.GetVariantSets()
        for name in sets.GetNames():
            total += 1
            if len(listed) < MAX_LISTED:
                vset = sets.GetVariantSet(name)
                listed.append(
                    {
                        "prim": str(prim.GetPath()),
                        "set": name,
                        "selection": vset.GetVariantSelection(),
                        "variants": list(vset.GetVariantNames()),
                    }
                )
    if total > len(listed):
        log.warn(f"{source}: {total} variant sets; the report lists the first {len(listed)}")
    return listed


def _prims_with_sets(stage: Usd.Stage) -> Iterator[Usd.Prim]:
    for prim in Usd.PrimRange(stage.GetPseudoRoot()):
        if prim.HasVariantSets():
            yield prim


def _edits_for(
    prim: Usd.Prim, choices: Sequence[VariantChoice], offered: list[set[str] | None], applied: list[bool]
) -> Iterator[tuple[Sdf.Path, str, str]]:
    """The selections ``prim`` needs changed (later choices win over earlier ones for one set), recording in
    ``offered`` and ``applied`` what each choice met."""
    path = str(prim.GetPath())
    sets = prim.GetVariantSets()
    names = set(sets.GetNames())
    wanted: dict[str, VariantChoice] = {}
    for i, choice in enumerate(choices):
        if choice.variant_set not in names or choice.prim_path not in ("", path):
            continue
        variants = set(sets.GetVariantSet(choice.variant_set).GetVariantNames())
        offered[i] = (offered[i] or set()) | variants
        if choice.variant in variants:
            wanted[choice.variant_set] = choice
            applied[i] = True
    for set_name, choice in wanted.items():
        if sets.GetVariantSet(set_name).GetVariantSelection() != choice.variant:
            yield prim.GetPath(), set_name, choice.variant


def _no_set_message(stage: Usd.Stage, choice: VariantChoice, source: str) -> str:
    if choice.prim_path:
        prim = stage.GetPrimAtPath(choice.prim_path)
        if not prim:
            return f"{source}: variant selection {choice}: the stage has no prim {choice.prim_path}"
        if prim.IsInstanceProxy():
            return (
                f"{source}: variant selection {choice}: {choice.prim_path} lies inside a native instance, whose "
                "contents its prototype decides for every instance; select on the instance prim instead"
            )
        names = prim.GetVariantSets().GetNames()
        return (
            f"{source}: variant selection {choice}: {choice.prim_path} has no variant set '{choice.variant_set}' "
            f"(its sets: {', '.join(names) or 'none'})"
        )
    everywhere = sorted({name for prim in _prims_with_sets(stage) for name in prim.GetVariantSets().GetNames()})
    inside_instances = any(
        choice.variant_set in prim.GetVariantSets().GetNames()
        for proto in stage.GetPrototypes()
        for prim in Usd.PrimRange(proto)
        if prim.HasVariantSets()
    )
    where = " (only inside native instances, which cannot take a selection per instance)" if inside_instances else ""
    return (
        f"{source}: variant selection {choice}: no prim has a variant set '{choice.variant_set}'{where}; "
        f"the asset's sets: {', '.join(everywhere) or 'none'}"
    )
