"""``scene.nbvh.usda``: a USD layer over the original stage that puts each compressed prototype's bundle in place
of its meshes, switchably, without touching the original files.

The layer sublayers the asset's entry file (a path relative to the package folder) and, over every prim that
places a compressed prototype (a native instance prim, a PointInstancer's prototype prim, a mesh prim), authors

- ``asset nbvh:bundle`` (the bundle, relative to the layer), ``float3[] nbvh:extent`` (its bounds in the prim's own
  frame), ``int nbvh:lodCount``, ``token nbvh:prototype`` (the manifest's prototype name);
- a variant set ``nbvhRepresentation`` on its top-level ancestor (``/World``) selecting ``neural`` (the default:
  ``purpose = proxy`` on the prim, so the original meshes drop out of renders and stay for proxy views;
  ``nbvh:representation = "neural"``) or ``triangles`` (``purpose = default``, ``nbvh:representation =
  "triangles"``: the stage as it was). On the ancestor, not on the instance prims: a variant authored on an instance
  prim is part of its instancing key and would give every instance its own USD prototype (a top-level instance
  prim, which has no ancestor to carry it, does get its own).

Prims of prototypes kept as triangles get ``nbvh:representation = "triangles"`` only. These are plain namespaced
attributes, not a registered API schema (usd-core has no nbvh plugin to register one with). A variant's opinion is
weaker than a local one, so a prim whose original layers author ``purpose`` keeps that purpose in both variants."""

from __future__ import annotations

import os
from pathlib import Path

from pxr import Gf, Sdf

from nbvh.proto.scene import PROTOTYPE_REPRESENTATION_NEURAL, SceneManifest

LAYER_NAME = "scene.nbvh.usda"
VARIANT_SET = "nbvhRepresentation"


def anchor_path(instance_path: str) -> str:
    """The prim an instance's path names (a PointInstancer instance, ``/Proto[3]``, is its prototype prim)."""
    return instance_path.split("[", 1)[0]


def write_usd_layer(manifest: SceneManifest, package: Path, asset: Path, package_root: Path | None = None) -> Path:
    """Write the layer into ``package`` (see the module docstring); ``package_root``: where the package's files
    will be when the layer is used (a .zip's folder once unpacked), for the sublayer's relative path."""
    path = package / LAYER_NAME
    layer = Sdf.Layer.CreateNew(str(path))
    layer.comment = "nbvh scene package: bundles in place of the prototypes' meshes (variant set nbvhRepresentation)"
    layer.subLayerPaths.append(os.path.relpath(os.path.abspath(asset), os.path.abspath(package_root or package)))
    original = Sdf.Layer.FindOrOpen(str(asset))
    if original is not None and original.defaultPrim:  # so the layer can be referenced as the asset is
        layer.defaultPrim = original.defaultPrim
    anchors: dict[str, int] = {}
    for inst in manifest.instances:
        anchors.setdefault(anchor_path(inst.path), inst.prototype)
    switched: dict[str, list[str]] = {}  # top-level prim -> the neural anchors under it (or itself)
    for prim_path, index in anchors.items():
        if not prim_path.startswith("/") or not Sdf.Path.IsValidPathString(prim_path):
            continue
        proto = manifest.prototypes[index]
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(prim_path))
        spec.specifier = Sdf.SpecifierOver
        if proto.representation != PROTOTYPE_REPRESENTATION_NEURAL:
            _attr(spec, "nbvh:representation", Sdf.ValueTypeNames.Token, "triangles", uniform=True)
            continue
        _attr(spec, "nbvh:bundle", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(f"./{proto.file}"))
        lo, hi = proto.bounds.min, proto.bounds.max
        extent = [Gf.Vec3f(lo.x, lo.y, lo.z), Gf.Vec3f(hi.x, hi.y, hi.z)]
        _attr(spec, "nbvh:extent", Sdf.ValueTypeNames.Float3Array, extent)
        _attr(spec, "nbvh:lodCount", Sdf.ValueTypeNames.Int, int(proto.lod_count))
        _attr(spec, "nbvh:prototype", Sdf.ValueTypeNames.Token, proto.name, uniform=True)
        switched.setdefault("/" + prim_path.split("/")[1], []).append(prim_path)
    # The switch sits on the top-level ancestor: a variant set authored on each instance prim would give every
    # instance its own USD prototype (a local variant arc is part of the instancing key; an ancestral one is not).
    for top, paths in switched.items():
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(top))
        spec.specifier = Sdf.SpecifierOver
        variants = Sdf.VariantSetSpec(spec, VARIANT_SET)
        for name, purpose in (("neural", "proxy"), ("triangles", "default")):
            Sdf.VariantSpec(variants, name)
            for prim_path in paths:
                inside = Sdf.Path(f"{top}{{{VARIANT_SET}={name}}}{prim_path[len(top) + 1 :]}")  # "": top itself
                inner = Sdf.CreatePrimInLayer(layer, inside)
                inner.specifier = Sdf.SpecifierOver
                _attr(inner, "purpose", Sdf.ValueTypeNames.Token, purpose, uniform=True)
                _attr(inner, "nbvh:representation", Sdf.ValueTypeNames.Token, name, uniform=True)
        spec.variantSetNameList.Prepend(VARIANT_SET)
        spec.variantSelections[VARIANT_SET] = "neural"
    layer.Save()
    return path


def _attr(spec: Sdf.PrimSpec, name: str, type_name, value, uniform: bool = False) -> None:
    variability = Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying
    attr = Sdf.AttributeSpec(spec, name, type_name, variability)
    attr.default = value
