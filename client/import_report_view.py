"""An import report (``nbvh-worker inspect-asset --json``, a dry-run job's ``import_report``) as table rows.

It lives in the SDK because both sides show it: ``nbvh submit --dry-run`` prints what the service's import found,
and ``nbvh-worker inspect-asset`` what a local import found, in the same words. It reads the report as plain JSON
data, so the client needs none of the engine.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

SHOWN_VARIANT_SETS = 40
"""Variant sets in the table; the JSON lists every one."""


def report_rows(report: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(label, text) rows: counts, units, bounds, bytes, textures, subdivision, variant sets, then warnings."""
    lo, hi = report.get("bounds") or ([0.0] * 3, [0.0] * 3)
    dropped = int(report.get("degenerate_triangles", 0))
    triangles = f"{int(report.get('triangles', 0)):,}" + (f" ({dropped:,} zero-area dropped)" if dropped else "")
    units = f"{float(report.get('meters_per_unit', 1.0)):g} m per unit, {report.get('up_axis', 'Y')} up"
    rows = [
        ("format", str(report.get("format", ""))),
        ("triangles", triangles),
        ("vertices", f"{int(report.get('vertices', 0)):,}"),
        ("meshes / instances", f"{int(report.get('meshes', 0)):,} / {int(report.get('instances', 0)):,}"),
        ("units, up axis", units),
        ("bounds", f"{_rounded(lo)} .. {_rounded(hi)}"),
        ("in memory (without its BVH)", f"{int(report.get('bytes', 0)):,} B"),
        ("textures", ", ".join(report.get("textures", [])) or "none"),
    ]
    rows += [("missing texture", name) for name in report.get("missing_textures", [])]
    rows += [("subdivision cage", path) for path in report.get("subdivision_cages", [])]
    rows += [
        ("subdivided", f"{d.get('prim', '')} ({d.get('scheme', '')}, level {d.get('level', '')})")
        for d in report.get("subdivided", [])
    ]
    variant_sets = list(report.get("variant_sets", []))
    rows += [_variant_row(v) for v in variant_sets[:SHOWN_VARIANT_SETS]]
    if len(variant_sets) > SHOWN_VARIANT_SETS:
        rows.append(("variant sets", f"... and {len(variant_sets) - SHOWN_VARIANT_SETS} more (--json)"))
    rows += [("warning", w) for w in report.get("warnings", [])]
    return rows


def _rounded(values) -> list[float]:
    return [round(float(v), 4) for v in values]


def _variant_row(v: Mapping[str, Any]) -> tuple[str, str]:
    where = f"{v['prim']}{{{v['set']}}}" if v.get("prim") else str(v["set"])
    others = [name for name in v.get("variants", []) if name != v.get("selection")]
    return ("variant set", f"{where} = {v.get('selection') or '(none)'}; others: {', '.join(others) or 'none'}")
