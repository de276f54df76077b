"""Procedural USD scenes for the scene-job tests (named distinctively: test folders here have no __init__.py, so
module names must be unique across the test tree)."""

from __future__ import annotations

from pathlib import Path

import trimesh
from pxr import Sdf, Usd, UsdGeom


def usd_trimesh(stage, path: str, mesh: trimesh.Trimesh):
    """A UsdGeom.Mesh of a trimesh mesh's triangles (no subdivision)."""
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([tuple(map(float, p)) for p in mesh.vertices])
    m.CreateFaceVertexCountsAttr([3] * len(mesh.faces))
    m.CreateFaceVertexIndicesAttr([int(i) for i in mesh.faces.reshape(-1)])
    m.CreateSubdivisionSchemeAttr("none")
    return m


def write_scene(path: Path, ball_subdivisions: int) -> Path:
    """A ball instanced 5 times (one mirrored, one scaled) and a box placed twice as separate prims."""
    stage = Usd.Stage.CreateNew(str(path))
    stage.CreateClassPrim("/Protos")
    UsdGeom.Xform.Define(stage, "/Protos/Ball")
    usd_trimesh(stage, "/Protos/Ball/Mesh", trimesh.creation.icosphere(subdivisions=ball_subdivisions, radius=0.5))
    for k, scale in enumerate((1, 1, -1, 1.6, 0.7)):
        xf = UsdGeom.Xform.Define(stage, f"/World/Ball{k}")
        xf.AddTranslateOp().Set((1.4 * k, 0.1 * k, 0))
        xf.AddRotateZOp().Set(20.0 * k)
        xf.AddScaleOp().Set((scale, abs(scale), abs(scale)))
        xf.GetPrim().GetReferences().AddInternalReference(Sdf.Path("/Protos/Ball"))
        xf.GetPrim().SetInstanceable(True)
    for k in range(2):
        box = usd_trimesh(stage, f"/World/Box{k}", trimesh.creation.box(extents=(1.0, 0.3, 0.6)))
        box.AddTranslateOp().Set((2.5 * k, -1.0, 0.3))
    stage.Save()
    return path
