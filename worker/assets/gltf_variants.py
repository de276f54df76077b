"""KHR_materials_variants: the variant names a glTF file offers and the material each primitive gets under one.

The default (no variant chosen) is each primitive's own ``material``, as the extension specifies. A chosen
variant replaces it wherever one of the primitive's mappings lists that variant; primitives without such a mapping
keep their own material.
"""

from __future__ import annotations

from typing import Any

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

EXTENSION = "KHR_materials_variants"


def variant_names(doc: dict[str, Any] | None) -> list[str]:
    """The names of the document's variants, in file order (empty when it has none)."""
    ext = ((doc or {}).get("extensions") or {}).get(EXTENSION)
    variants = ext.get("variants") if isinstance(ext, dict) else None
    if not isinstance(variants, list):
        return []
    return [str(v.get("name", f"variant{i}")) if isinstance(v, dict) else f"variant{i}" for i, v in enumerate(variants)]


def variant_set(doc: dict[str, Any] | None, selection: str | None) -> dict[str, Any] | None:
    """The report's record of the file's variants (``ImportReport.variant_sets`` shape: prim "" for glTF, set
    named after the extension), or None when the file has none."""
    names = variant_names(doc)
    if not names:
        return None
    return {"prim": "", "set": EXTENSION, "selection": selection or "", "variants": names}


def variant_index(doc: dict[str, Any], name: str, source: str) -> int:
    """The index of variant ``name``; ``unknown_variant`` naming the ones that exist otherwise."""
    names = variant_names(doc)
    if name in names:
        return names.index(name)
    offered = ", ".join(repr(n) for n in names) if names else "none (the file has no KHR_materials_variants)"
    raise AssetError(
        errors.UNKNOWN_VARIANT,
        f"{source}: no material variant named {name!r}; the file's variants: {offered}",
        source=source,
        where=name,
    )


def apply_variant(doc: dict[str, Any], variant: int) -> int:
    """Set every primitive's ``material`` to its mapping for ``variant`` (in place); how many changed."""
    changed = 0
    for mesh in doc.get("meshes") or []:
        for prim in (mesh or {}).get("primitives") or []:
            ext = ((prim or {}).get("extensions") or {}).get(EXTENSION)
            for mapping in (ext or {}).get("mappings") or []:
                if isinstance(mapping, dict) and variant in (mapping.get("variants") or []):
                    material = mapping.get("material")
                    if isinstance(material, int):
                        changed += prim.get("material") != material
                        prim["material"] = material
                    break
    return changed
