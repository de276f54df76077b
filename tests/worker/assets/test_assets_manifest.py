"""Every third-party asset in $NBVH_TEST_ASSETS imports with the triangle counts its MANIFEST.md lists.

The expected numbers are read from MANIFEST.md itself (meshes table: ``tris``, using the "as placed in scene"
figure where given; USD table: ``tris rendered``), so the test follows the manifest if assets are added.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

from nbvh.worker.assets import load_asset

pytestmark = pytest.mark.assets

ASSETS = os.environ.get("NBVH_TEST_ASSETS")

# Where our count deliberately differs from MANIFEST.md, and why. The manifest counts sum(faceVertexCounts - 2)
# over every composed Mesh prim; the importer applies USD's rendering rules.
DEVIATIONS = {
    "usd/OpenUSD_testUsdImagingGLGeomSubsets/testUsdImagingGLGeomSubsets.usda": (
        1712,
        "MANIFEST 314 counts control cages; its 20 subdivision meshes are refined (default tolerance: 19 of "
        "them at level 1 or 2, QuadMeshPtex at 0), 1,712 triangles. As cages (--subdivision cage) it is "
        "314 - 12 - 11 = 291: the meshes under /Geom/NestedInstancing/ProtoRed and ProtoGreen are "
        "visibility=invisible (2 x 6 triangles; their PointInstancer copies, whose prototype roots override "
        "visibility, are counted), and 11 triangles are faces listed in holeIndices "
        "(PolygonMeshWithHole0/1/2 and PolygonMeshTwoHoles: 1 + 2 + 3 + 5).",
    ),
    "usd/SubdivisionSurfaces/Creases_SpinningPyramids.usda": (
        6912,
        "MANIFEST 144 counts the three pyramids' control cages; refined (default tolerance) to levels 3, 2 "
        "and 3 (Pyramid_EdgeCreases' sharp edges converge faster): 6,912 triangles.",
    ),
    "usd/USD_Mini_Car_Kit/assets/vehicles/vehicleVariants.usda": (
        1988 - 10,
        "10 of its triangles have zero area (repeated or collinear corners); the importer drops and counts them "
        "(ImportReport.degenerate_triangles).",
    ),
}
SLOW = {"usd/intent-vfx_teapots/scenes/teapotScene_layout.usd"}
# The teapots stay at 2,472,000 triangles: the teapot is small beside its 1,000-teapot layout, so the default
# tolerance asks for level 0 (the cage's topology with its points moved onto the limit surface).


def _tables(text: str) -> list[list[dict[str, str]]]:
    """Markdown tables as lists of {header: cell} rows."""
    tables, rows, header = [], [], None
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells
            elif not all(set(c) <= set("-: ") for c in cells):
                rows.append(dict(zip(header, cells)))
        elif header is not None:
            tables.append(rows)
            rows, header = [], None
    return tables


def _count(cell: str) -> int | None:
    placed = re.search(r"\(([\d,]+) as placed", cell)
    first = placed or re.match(r"([\d,]+)", cell)
    return int(first.group(1).replace(",", "")) if first else None


def _cases() -> list:
    if not ASSETS:
        return [pytest.param(None, None, None, None, marks=pytest.mark.skip(reason="NBVH_TEST_ASSETS is not set"))]
    manifest = Path(ASSETS) / "MANIFEST.md"
    if not manifest.is_file():
        return [pytest.param(None, None, None, None, marks=pytest.mark.skip(reason=f"{manifest} not found"))]
    cases = []
    for table in _tables(manifest.read_text()):
        for row in table:
            if "staged path" in row and row.get("load check", "-") != "-":
                rel, expected, root, axis = row["staged path"], _count(row["tris"]), None, None
            elif "entry file" in row:
                rel, expected = row["entry file"], _count(row["tris rendered"])
                root = str(Path(*Path(rel).parts[:2]))  # usd/<asset>: entry files reference siblings via ../
                axis = row.get("upAxis, mPU")
            else:
                continue
            if expected is None:
                continue
            expected = DEVIATIONS.get(rel, (expected,))[0]
            marks = [pytest.mark.slow] if rel in SLOW else []
            cases.append(pytest.param(rel, expected, root, axis, id=rel, marks=marks))
    return cases


@pytest.mark.parametrize("rel, expected, root, axis", _cases())
def test_manifest_asset_imports_with_listed_triangle_count(rel, expected, root, axis):
    base = Path(ASSETS)
    start = time.perf_counter()
    asset = load_asset(base / rel, asset_root=base / root if root else None)
    seconds = time.perf_counter() - start
    s, r = asset.scene, asset.report
    s.validate()
    assert r.triangles == s.triangle_count == expected, (rel, r.triangles, expected)
    assert s.positions.dtype == np.float32 and s.triangles.dtype == np.int32
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-4)
    assert r.missing_textures == [], r.missing_textures
    json.dumps(r.to_dict())
    if axis:
        up, mpu = (x.strip() for x in axis.split(","))
        assert (r.up_axis, r.meters_per_unit) == (up, pytest.approx(float(mpu)))
    if rel in SLOW:
        print(f"\n{rel}: {r.triangles} triangles, {r.instances} instances in {seconds:.2f} s")
        assert seconds < 60, "instanced import should take seconds (prototypes are triangulated once)"
