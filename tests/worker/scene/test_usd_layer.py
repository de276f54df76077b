"""The scene package's USD layer (worker/scene/usd_layer.py): usd-core composes it over the original stage, the
bundle attributes are where the instances are, and the representation variant switches the meshes out and in."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom  # noqa: E402
from scene_builders import write_scene  # noqa: E402

from nbvh.proto.manifest import Bounds, Vec3  # noqa: E402
from nbvh.proto.scene import (  # noqa: E402
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    SceneInstance,
    SceneManifest,
    ScenePrototype,
)
from nbvh.worker.assets import ImportOptions, load_asset  # noqa: E402
from nbvh.worker.assets.instancing import load_instanced  # noqa: E402
from nbvh.worker.scene.usd_layer import LAYER_NAME, VARIANT_SET, write_usd_layer  # noqa: E402


def manifest_for(asset: Path) -> SceneManifest:
    """The manifest a job would write, with the ball (5 native instances) neural and the boxes kept."""
    instanced = load_instanced(asset)
    m = SceneManifest()
    for k, proto in enumerate(instanced.prototypes):
        neural = proto.found_by == ["usd_instance"]
        lo, hi = proto.scene.bounds()
        m.prototypes.append(
            ScenePrototype(
                name=proto.name,
                representation=PROTOTYPE_REPRESENTATION_NEURAL if neural else PROTOTYPE_REPRESENTATION_TRIANGLES,
                file=f"bundles/p{k:03d}.nbvh" if neural else f"meshes/p{k:03d}.glb",
                lod_count=2 if neural else 0,
                bounds=Bounds(min=Vec3(x=lo[0], y=lo[1], z=lo[2]), max=Vec3(x=hi[0], y=hi[1], z=hi[2])),
            )
        )
    for which, path in zip(instanced.instance_prototype, instanced.instance_paths):
        m.instances.append(SceneInstance(prototype=int(which), path=path))
    return m


def test_layer_composes_over_the_original_stage_and_switches_representations(tmp_path):
    asset = write_scene(tmp_path / "scene.usda", ball_subdivisions=1)
    package = tmp_path / "pkg"
    package.mkdir()
    before = asset.read_bytes()
    layer = write_usd_layer(manifest_for(asset), package, asset)
    assert layer == package / LAYER_NAME and asset.read_bytes() == before  # the original is never written

    stage = Usd.Stage.Open(str(layer))
    assert stage.GetRootLayer().subLayerPaths == ["../scene.usda"]
    switch = stage.GetPrimAtPath("/World").GetVariantSets().GetVariantSet(VARIANT_SET)
    assert switch.GetVariantSelection() == "neural" and switch.GetVariantNames() == ["neural", "triangles"]
    balls = [stage.GetPrimAtPath(f"/World/Ball{k}") for k in range(5)]
    for prim in balls:
        assert prim.IsInstance()
        assert prim.GetAttribute("nbvh:representation").Get() == "neural"
        assert UsdGeom.Imageable(prim).ComputePurpose() == UsdGeom.Tokens.proxy
        bundle = prim.GetAttribute("nbvh:bundle").Get()
        assert bundle.path == "./bundles/p000.nbvh"
        assert Path(bundle.resolvedPath or layer.parent / bundle.path).parent.name == "bundles"
        assert prim.GetAttribute("nbvh:lodCount").Get() == 2
        extent = np.array(prim.GetAttribute("nbvh:extent").Get())
        np.testing.assert_allclose(extent, [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], atol=1e-6)
    assert len({p.GetPrototype() for p in balls}) == 1  # the switch on /World keeps them one USD prototype
    box = stage.GetPrimAtPath("/World/Box0")
    assert box.GetAttribute("nbvh:representation").Get() == "triangles" and not box.HasAttribute("nbvh:bundle")
    assert UsdGeom.Imageable(box).ComputePurpose() == UsdGeom.Tokens.default_

    stage.SetEditTarget(stage.GetSessionLayer())  # switch for this session: the layer stays as written
    switch.SetVariantSelection("triangles")
    assert {UsdGeom.Imageable(p).ComputePurpose() for p in balls} == {UsdGeom.Tokens.default_}
    assert {p.GetAttribute("nbvh:representation").Get() for p in balls} == {"triangles"}
    assert len({p.GetPrototype() for p in balls}) == 1

    # The importer honours purpose: the neural prototypes' meshes drop out, and the variant brings them back.
    original = load_asset(asset).scene.triangle_count
    neural = load_asset(layer, asset_root=tmp_path).scene.triangle_count
    assert neural == 2 * 12
    switched = load_asset(
        layer, asset_root=tmp_path, options=ImportOptions.with_variants([f"{VARIANT_SET}=triangles"])
    ).scene.triangle_count
    assert switched == original == 5 * 80 + 2 * 12
