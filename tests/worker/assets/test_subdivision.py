"""USD subdivision surfaces refined with OpenSubdiv (worker/assets/subdivision.py, native/subdivision.cpp).

Meshes are built by code; expectations are OpenSubdiv's own refinement rules: a cage of F quads at level L has
F * 4**L quads (2 * F * 4**L triangles), infinitely sharp creases keep a cube a cube, a smooth cube's limit surface
lies between known radii, a sharp corner stays where it is, holes drop their faces' children.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from asset_builders import bind, preview_material, usd_mesh  # noqa: E402
from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: E402

from nbvh.worker.assets import ImportOptions, load_asset  # noqa: E402
from nbvh.worker.assets import subdivision as sd  # noqa: E402

if not sd.available():
    if os.environ.get("NBVH_REQUIRE_OPENSUBDIV"):  # CI installs libosd-dev: the extension must be there
        raise RuntimeError("nbvh.worker.assets._subdivision is not built (is libosd-dev installed?)")
    pytestmark = pytest.mark.skip(reason="built without OpenSubdiv (apt-get install libosd-dev, reinstall nbvh)")

# A cube of side 2 centred on the origin: 8 corners, 6 outward-facing (counter-clockwise) quads.
CUBE_POINTS = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
CUBE_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]], np.int64)
CUBE_EDGES = sorted({tuple(sorted((f[i], f[(i + 1) % 4]))) for f in CUBE_FACES.tolist() for i in range(4)})
# A regular octahedron: 6 points, 8 outward triangles.
OCTA_POINTS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], float)
OCTA_FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int64
)


def cube(level: int, *, limit: bool = True, **topology) -> sd.Surface:
    topo = sd.Topology(scheme=topology.pop("scheme", "catmullClark"), **topology)
    return sd.Surface(topo, CUBE_POINTS, np.full(6, 4), CUBE_FACES.reshape(-1), level, limit=limit)


def sharp_edges(sharpness: float = 10.0) -> dict:
    return dict(
        crease_indices=np.array(CUBE_EDGES, np.int32).reshape(-1),
        crease_lengths=np.full(len(CUBE_EDGES), 2, np.int32),
        crease_sharpnesses=np.full(len(CUBE_EDGES), sharpness, np.float32),
    )


def outward(surface: sd.Surface) -> bool:
    """Every triangle faces away from the origin (the cage's counter-clockwise winding is kept)."""
    p = surface.positions[surface.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return bool((np.einsum("ij,ij->i", n, p.mean(axis=1)) > 0).all())


# --- the extension: topology and positions ----------------------------------------------------------------------


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_catmull_clark_cube_has_6_times_4_to_the_level_quads(level):
    s = cube(level)
    assert len(s.triangles) == 12 * 4**level
    assert len(s.positions) == 6 * 4**level + 2  # a closed genus-0 quad mesh: V = F + 2
    assert np.bincount(s.base_faces, minlength=6).tolist() == [2 * 4**level] * 6
    assert outward(s)


def test_smooth_cube_limit_lies_between_known_radii():
    # Catmull-Clark's limit of the cube: a rounded shape whose corner points sit at (0.5, 0.5, 0.5) * sqrt(3)
    # radius 0.866 and whose face centres sit at radius 0.8395; every limit point lies between the two.
    r = np.linalg.norm(cube(3).positions, axis=1)
    assert r.min() == pytest.approx(0.8395, abs=1e-3) and r.max() == pytest.approx(np.sqrt(0.75), abs=1e-6)
    refined = np.linalg.norm(cube(3, limit=False).positions, axis=1)
    assert refined.max() > r.max()  # refined (not limit) points approach the limit from outside at the corners


def test_infinitely_sharp_creases_keep_the_cube():
    s = cube(3, **sharp_edges())
    assert np.abs(s.positions).max(axis=1) == pytest.approx(1.0, abs=1e-6)  # every point on a face of the cube
    assert np.abs(s.positions).max() == pytest.approx(1.0, abs=1e-6)


def test_semi_sharp_creases_lie_between_smooth_and_sharp():
    smooth, semi, sharp = (
        np.abs(cube(3, **e).positions).max(axis=1).min() for e in ({}, sharp_edges(2.0), sharp_edges())
    )
    assert smooth < semi < sharp


def test_corner_sharpness_keeps_the_corner_vertex():
    topo = dict(corner_indices=np.array([7], np.int32), corner_sharpnesses=np.array([10.0], np.float32))
    p = cube(3, **topo).positions
    assert np.linalg.norm(p - CUBE_POINTS[7], axis=1).min() < 1e-9  # (1, 1, 1) is still a surface point
    assert np.linalg.norm(p - CUBE_POINTS[0], axis=1).min() > 0.5  # the smooth corners are pulled in


def test_holes_drop_their_refined_faces():
    s = cube(2, hole_indices=np.array([2], np.int32))
    assert len(s.triangles) == 5 * 2 * 16 and 2 not in set(s.base_faces.tolist())


def test_interpolate_boundary_none_drops_the_boundary_faces_of_an_open_mesh():
    grid = _grid(3)
    for boundary, expected in (("none", 2 * 16), ("edgeOnly", 9 * 2 * 16), ("edgeAndCorner", 9 * 2 * 16)):
        s = sd.Surface(sd.Topology("catmullClark", interpolate_boundary=boundary), *grid, 2)
        assert len(s.triangles) == expected, boundary  # only the middle face of 3x3 is interior
    corner = (0.0, 0.0, 0.0)
    corners = {
        b: np.linalg.norm(
            sd.Surface(sd.Topology("catmullClark", interpolate_boundary=b), *grid, 2).positions - corner, axis=1
        ).min()
        for b in ("edgeOnly", "edgeAndCorner")
    }
    assert corners["edgeAndCorner"] < 1e-9 < corners["edgeOnly"]  # edgeAndCorner keeps the grid's corners sharp


def test_loop_octahedron_refines_triangles_into_four():
    topo = sd.Topology("loop")
    for level in (1, 2):
        s = sd.Surface(topo, OCTA_POINTS, np.full(8, 3), OCTA_FACES.reshape(-1), level)
        assert len(s.triangles) == 8 * 4**level and outward(s)
        r = np.linalg.norm(s.positions, axis=1)
        # Loop's limit of a valence-4 vertex v with neighbours summing to 0: (1 - 4 chi) v, chi = 1 / (3 / (8 beta)
        # + 4), beta = (5/8 - (3/8 + cos(pi/2) / 4)^2) / 4: radius 24/55, the farthest limit point from the centre.
        assert r.max() == pytest.approx(24 / 55, abs=1e-9) and r.min() > 0.4


def test_loop_refuses_quads():
    with pytest.raises(ValueError, match="OpenSubdiv"):
        cube(1, scheme="loop")


def test_bilinear_keeps_planar_faces_and_splits_quads_to_quads():
    s = cube(2, scheme="bilinear")
    assert len(s.triangles) == 12 * 16
    assert np.abs(s.positions).max(axis=1) == pytest.approx(1.0, abs=1e-12)
    assert sd.level_errors(sd.Topology("bilinear"), CUBE_POINTS, np.full(6, 4), CUBE_FACES.reshape(-1)) == (0, 0)


def test_triangle_subdivision_rule_smooth_changes_catmull_clark_triangles():
    args = (OCTA_POINTS, np.full(8, 3), OCTA_FACES.reshape(-1), 2)
    a = sd.Surface(sd.Topology("catmullClark"), *args).positions
    b = sd.Surface(sd.Topology("catmullClark", triangle_subdivision_rule="smooth"), *args).positions
    assert a.shape == b.shape and np.abs(a - b).max() > 1e-3


# --- face-varying data -------------------------------------------------------------------------------------------


def _grid(n: int):
    """An n x n quad grid on [0, n]^2 (z = 0): points, counts, indices."""
    pts = np.array([(x, y, 0.0) for y in range(n + 1) for x in range(n + 1)])
    faces = [
        [y * (n + 1) + x, y * (n + 1) + x + 1, (y + 1) * (n + 1) + x + 1, (y + 1) * (n + 1) + x]
        for y in range(n)
        for x in range(n)
    ]
    return pts, np.full(n * n, 4), np.array(faces).reshape(-1)


def test_continuous_face_varying_uvs_follow_the_positions():
    # UVs equal to the points' x, y and the same boundary rules for both (edgeOnly / none): the refined UVs of
    # every triangle corner equal the refined position's x, y, which checks the corner-to-vertex correspondence.
    pts, counts, indices = _grid(3)
    topo = sd.Topology("catmullClark", interpolate_boundary="edgeOnly", face_varying_linear_interpolation="none")
    s = sd.Surface(topo, pts, counts, indices, 2)
    uv = s.face_varying(pts[indices, :2])
    np.testing.assert_allclose(uv, s.positions[s.triangles.reshape(-1), :2], atol=1e-9)


def test_face_varying_seams_stay_apart_and_linear_rule_is_bilinear():
    # Every cube face maps to the whole [0, 1]^2: six UV islands, seams along every edge.
    square = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    uv = np.tile(square, (6, 1))
    s = cube(1, face_varying_linear_interpolation="all")
    out = s.face_varying(uv).reshape(-1, 3, 2)
    assert out.min() >= 0 and out.max() <= 1
    # "all" is bilinear: each face's refined corners are its island's corners, edge midpoints and centre
    grid = {(a, b) for a in (0, 0.5, 1) for b in (0, 0.5, 1)}
    for face in range(6):
        assert {tuple(v) for v in out[s.base_faces == face].reshape(-1, 2).tolist()} == grid
    smooth = cube(1, face_varying_linear_interpolation="none").face_varying(uv).reshape(-1, 2)
    assert not np.allclose(smooth, out.reshape(-1, 2))  # the island boundaries are smoothed instead


# --- the level chosen from a tolerance -----------------------------------------------------------------------------


def test_level_from_tolerance():
    errors = sd.level_errors(sd.Topology("catmullClark"), CUBE_POINTS, np.full(6, 4), CUBE_FACES.reshape(-1))
    assert errors[0] == pytest.approx(np.sqrt(0.75), abs=1e-6)  # corner (1,1,1) -> limit (0.5, 0.5, 0.5)
    assert 0.15 < errors[1] < 0.25
    assert sd.choose_level(errors, 1.0, 3) == 0
    assert sd.choose_level(errors, errors[1], 3) == 1
    assert sd.choose_level(errors, errors[1] / 4, 3) == 2
    assert sd.choose_level(errors, errors[1] / 16, 3) == 3
    assert sd.choose_level(errors, 1e-9, 3) == 3  # max_level wins
    sharp = sd.level_errors(
        sd.Topology("catmullClark", **sharp_edges()), CUBE_POINTS, np.full(6, 4), CUBE_FACES.reshape(-1)
    )
    assert sharp == pytest.approx((0, 0), abs=1e-6)  # a sharp cube is its own limit: level 0


def test_options_are_checked():
    with pytest.raises(ValueError, match="mode"):
        sd.SubdivisionOptions(mode="smooth")
    with pytest.raises(ValueError, match="tolerance"):
        sd.SubdivisionOptions(tolerance=0)


# --- USD import --------------------------------------------------------------------------------------------------


def usd_cube(stage, path="/Cube", **attrs):
    return usd_mesh(
        stage, path, CUBE_POINTS, [4] * 6, CUBE_FACES.reshape(-1), subdivisionScheme="catmullClark", **attrs
    )


def load(path, **subdivision):
    return load_asset(path, options=ImportOptions(subdivision=sd.SubdivisionOptions(**subdivision)))


def test_usd_cube_is_refined_and_reported(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "c.usda"))
    usd_cube(stage)
    stage.Save()
    # diagonal 2 sqrt(3); estimated errors 0.866 (cage), 0.199 (level 1), 0.199 / 4 ** (L - 1) (level L)
    for tolerance, level in ((0.3, 0), (0.1, 1), (0.02, 2), (0.005, 3), (0.0001, 3)):
        r = load(tmp_path / "c.usda", tolerance=tolerance)
        assert r.report.subdivided == [{"prim": "/Cube", "scheme": "catmullClark", "level": level}]
        assert r.report.triangles == 12 * 4**level and r.report.subdivision_cages == []
    r = load(tmp_path / "c.usda", mode="cage")
    assert r.report.triangles == 12 and r.report.subdivision_cages == ["/Cube"] and r.report.subdivided == []


def test_usd_creases_corners_and_world_scale(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "c.usda"))
    mesh = usd_cube(stage)
    mesh.CreateCreaseIndicesAttr(Vt.IntArray(np.array(CUBE_EDGES).reshape(-1).tolist()))
    mesh.CreateCreaseLengthsAttr(Vt.IntArray([2] * 12))
    mesh.CreateCreaseSharpnessesAttr(Vt.FloatArray([10.0]))  # one chain value ... for 12 chains: malformed
    stage.Save()
    r = load(tmp_path / "c.usda", tolerance=0.01)
    assert any("creases ignored" in w for w in r.report.warnings)
    mesh.GetCreaseSharpnessesAttr().Set(Vt.FloatArray([10.0] * 12))
    stage.Save()
    r = load(tmp_path / "c.usda", tolerance=0.01)
    assert np.abs(r.scene.positions).max(axis=1) == pytest.approx(1.0, abs=1e-6)  # still the cube
    assert r.report.subdivided[0]["level"] == 0  # and its own limit surface: no refinement needed

    mesh.GetCreaseSharpnessesAttr().Block()
    mesh.CreateCornerIndicesAttr(Vt.IntArray([7]))
    mesh.CreateCornerSharpnessesAttr(Vt.FloatArray([10.0]))
    small = UsdGeom.Mesh.Define(stage, "/Small")  # the same cube, referenced at 1/10 the size, far away
    small.GetPrim().GetReferences().AddInternalReference("/Cube")
    small.AddTranslateOp().Set((20, 0, 0))
    small.AddScaleOp().Set((0.1, 0.1, 0.1))
    stage.Save()
    r = load(tmp_path / "c.usda", tolerance=0.005)
    levels = {d["prim"]: d["level"] for d in r.report.subdivided}
    assert levels["/Cube"] > levels["/Small"]  # the tolerance is a fraction of the whole scene, in world units
    p = r.scene.positions.astype(np.float64)
    assert np.linalg.norm(p - (1, 1, 1), axis=1).min() < 1e-6  # the sharp corner


def test_usd_holes_subsets_and_left_handed(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "h.usda"))
    mesh = usd_cube(stage, holeIndices=[2], orientation="leftHanded")
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(CUBE_FACES[:, ::-1].reshape(-1).tolist()))  # clockwise
    subset = UsdGeom.Subset.CreateGeomSubset(mesh, "top", UsdGeom.Tokens.face, Vt.IntArray([3]), "materialBind")
    bind(subset.GetPrim(), preview_material(stage, "/M", diffuse=(1, 0, 0)))
    stage.Save()
    r = load(tmp_path / "h.usda", tolerance=0.01)
    level = r.report.subdivided[0]["level"]
    s = r.scene
    assert s.triangle_count == 5 * 2 * 4**level
    red = [i for i, m in enumerate(s.materials) if np.allclose(m.base_color, (1, 0, 0))]
    assert np.isin(s.material_ids, red).sum() == 2 * 4**level  # the subset's face, refined
    p = s.positions[s.triangles].astype(np.float64)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert (np.einsum("ij,ij->i", n, p.mean(axis=1)) > 0).all()  # leftHanded, flipped: still outward


def test_usd_face_varying_uvs_are_refined(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "uv.usda"))
    pts, counts, indices = _grid(2)
    mesh = usd_mesh(stage, "/Grid", pts, counts, indices, subdivisionScheme="catmullClark")
    mesh.CreateInterpolateBoundaryAttr("edgeOnly")
    mesh.CreateFaceVaryingLinearInterpolationAttr("none")
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([tuple(p[:2] / 2) for p in pts]))  # indexed: one value per point
    st.SetIndices(Vt.IntArray(indices.tolist()))
    stage.Save()
    r = load(tmp_path / "uv.usda", tolerance=0.001)
    assert r.report.subdivided[0]["level"] >= 1
    np.testing.assert_allclose(r.scene.uvs, r.scene.positions[:, :2] / 2, atol=1e-5)  # UVs follow the surface


def test_usd_loop_on_quads_warns_and_keeps_the_cage(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "l.usda"))
    usd_cube(stage).GetSubdivisionSchemeAttr().Set("loop")
    usd_mesh(stage, "/Octa", OCTA_POINTS, [3] * 8, OCTA_FACES.reshape(-1), subdivisionScheme="loop")
    stage.Save()
    r = load(tmp_path / "l.usda", tolerance=0.01).report
    assert r.subdivision_cages == ["/Cube"] and [d["prim"] for d in r.subdivided] == ["/Octa"]
    assert any("/Cube" in w and "control cage" in w for w in r.warnings)


def test_without_the_extension_the_cage_is_kept_with_a_warning(tmp_path):
    # A machine without libosd-dev builds nbvh without the extension; this runs the import in a fresh interpreter
    # where importing it fails the same way.
    stage = Usd.Stage.CreateNew(str(tmp_path / "c.usda"))
    usd_cube(stage)
    stage.Save()
    code = (
        "import sys, json; sys.modules['nbvh.worker.assets._subdivision'] = None\n"
        "from nbvh.worker.assets import load_asset\n"
        f"r = load_asset({str(tmp_path / 'c.usda')!r}).report\n"
        "print(json.dumps([r.triangles, r.subdivision_cages, r.subdivided, r.warnings]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    triangles, cages, subdivided, warnings = json.loads(out.splitlines()[-1])
    assert (triangles, cages, subdivided) == (12, ["/Cube"], [])
    assert any("without OpenSubdiv" in w for w in warnings)


def test_inspect_asset_subdivision_flag(tmp_path, capsys):
    from nbvh.worker.cli import main

    stage = Usd.Stage.CreateNew(str(tmp_path / "c.usda"))
    usd_cube(stage)
    stage.Save()
    assert main(["inspect-asset", str(tmp_path / "c.usda"), "--json"]) == 0
    refined = json.loads(capsys.readouterr().out)
    assert refined["subdivided"] == [{"prim": "/Cube", "scheme": "catmullClark", "level": 3}]  # default tolerance
    assert refined["triangles"] == 12 * 4**3
    assert main(["inspect-asset", str(tmp_path / "c.usda"), "--json", "--subdivision", "cage"]) == 0
    cage = json.loads(capsys.readouterr().out)
    assert (cage["triangles"], cage["subdivision_cages"], cage["subdivided"]) == (12, ["/Cube"], [])
    assert main(["inspect-asset", str(tmp_path / "c.usda")]) == 0
    assert "level 3" in capsys.readouterr().out
