"""A MaterialX document as an in-memory USD layer: what the usdMtlx file-format plugin would compose.

usd-core from PyPI ships without that plugin, so a reference, payload or sublayer naming a .mtlx cannot compose.
The layer graph walk (usd_stage.confine_layer_graph) therefore swaps each such asset path, in the referencing
layer held in memory, for an anonymous layer built here. Its layout follows usdMtlx, so bindings written against
real usdMtlx output (``</MaterialX/Materials/Name>``) find their targets:

    /MaterialX                  Scope, the layer's defaultPrim
      Materials/<material>      UsdShade.Material, ``outputs:mtlx:surface`` -> its surface shader
        <shader node>           UsdShade.Shader, ``info:id`` = the MaterialX node definition (ND_standard_surface_...)
        <node graph>            UsdShade.NodeGraph holding its nodes as Shaders, outputs connected as in the document

Values keep their MaterialX types; filenames become absolute asset paths (``fileprefix`` applied, anchored at the
document) carrying the document's effective colour space as ``colorSpace`` metadata. The shading network is then
read by the ordinary UsdShade resolver (usd_materials.py / usd_mtlx_network.py), exactly as if the MaterialX
shaders had been authored in USD, which is how Houdini and Maya export them anyway.
"""

from __future__ import annotations

import os
from typing import Any

from pxr import Sdf, Tf, Usd, UsdShade

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .materialx_doc import anchored, read_document
from .paths import AssetRoot
from .report import WarningLog

MATERIALX_EXTENSIONS = (".mtlx",)
MAX_REWRITES = 100_000
"""Bound on the fields rewritten in one layer (every prim referencing the document is one)."""

# MaterialX value types -> USD value types. Types missing here (matrices, arrays, closures) are not written: no
# base-colour evaluation reads them.
_VALUE_TYPES = {
    "float": Sdf.ValueTypeNames.Float,
    "integer": Sdf.ValueTypeNames.Int,
    "boolean": Sdf.ValueTypeNames.Bool,
    "string": Sdf.ValueTypeNames.String,
    "color3": Sdf.ValueTypeNames.Color3f,
    "color4": Sdf.ValueTypeNames.Color4f,
    "vector2": Sdf.ValueTypeNames.Float2,
    "vector3": Sdf.ValueTypeNames.Float3,
    "vector4": Sdf.ValueTypeNames.Float4,
    "filename": Sdf.ValueTypeNames.Asset,
}
_SHADER_TYPES = ("surfaceshader", "volumeshader", "displacementshader", "lightshader", "material")


def is_materialx(path: str) -> bool:
    """Whether a composition asset path names a MaterialX document (by extension, as Sdf picks file formats)."""
    base = path[: path.rfind("]")] if path.endswith("]") else path
    return base.lower().endswith(MATERIALX_EXTENSIONS)


def substitute_materialx(
    layer: Sdf.Layer,
    dep: str,
    resolved: str,
    root: AssetRoot,
    log: WarningLog | None,
    cache: dict[str, Sdf.Layer],
) -> Sdf.Layer:
    """Replace composition dependency ``dep`` of ``layer`` (resolving to ``resolved``) by the in-memory layer
    of that MaterialX document, built once per document (``cache``). Returns the new layer, which the caller
    holds: Sdf's registry keeps a layer only while someone does.

    A document outside the root raises ``outside_reference``; a missing or unreadable one is a warning and an
    empty layer: MaterialX documents carry looks, and a lost look degrades the albedo, not the geometry.
    """
    referrer = layer.identifier
    mtlx = cache.get(resolved)
    if mtlx is None:
        root.check(resolved, referrer=referrer, what="MaterialX document")
        mtlx = Sdf.Layer.CreateAnonymous(os.path.basename(resolved.rstrip("]")) + ".usda")
        try:
            doc = read_document(resolved, root, referrer=referrer)
        except FileNotFoundError:
            _warn(log, f"{referrer}: MaterialX document {dep!r} not found; the materials it defines are missing")
            doc = None
        except AssetError as exc:
            if exc.code not in (errors.UNREADABLE, errors.TOO_LARGE):
                raise
            _warn(log, f"{exc.message}; the materials it defines are missing")
            doc = None
        if doc is not None:
            build_layer(doc, resolved, mtlx, log)
        cache[resolved] = mtlx
    # Edits the in-memory layer only (never saved); it lives as long as the stage composed from it. Each call
    # rewrites one field (the sublayer list, one prim's references ...), so repeat until no use is left.
    for _ in range(MAX_REWRITES):
        if dep not in layer.GetCompositionAssetDependencies():
            break
        layer.UpdateCompositionAssetDependency(dep, mtlx.identifier)
    return mtlx


def build_layer(doc: Any, identifier: str, layer: Sdf.Layer, log: WarningLog | None) -> None:
    """Author ``doc``'s materials into ``layer`` in usdMtlx's layout (see the module docstring)."""
    stage = Usd.Stage.Open(layer)
    stage.DefinePrim("/MaterialX", "Scope")
    layer.defaultPrim = "MaterialX"
    stage.DefinePrim("/MaterialX/Materials", "Scope")
    writer = _Writer(stage, identifier, log)
    materials = doc.getMaterialNodes()
    for material in materials:
        writer.material(material)
    if not materials:
        _warn(log, f"{identifier}: MaterialX document defines no materials")


class _Writer:
    def __init__(self, stage: Usd.Stage, identifier: str, log: WarningLog | None):
        self.stage = stage
        self.identifier = identifier
        self.log = log

    def material(self, node: Any) -> None:
        path = Sdf.Path("/MaterialX/Materials").AppendChild(_name(node.getName()))
        material = UsdShade.Material.Define(self.stage, path)
        made: dict[str, UsdShade.ConnectableAPI] = {}
        for inp in node.getInputs():
            if inp.getType() != "surfaceshader":
                continue
            shader_node = inp.getConnectedNode()
            if shader_node is None:
                continue
            shader = self._node(shader_node, path, made, material)
            material.CreateSurfaceOutput("mtlx").ConnectToSource(shader, "surface")

    def _node(self, node: Any, parent: Sdf.Path, made: dict, material: UsdShade.Material) -> UsdShade.ConnectableAPI:
        """A Shader prim for ``node`` under ``parent`` (a Material or NodeGraph), upstream nodes included."""
        path = parent.AppendChild(_name(node.getName()))
        key = str(path)
        if key in made:
            return made[key]
        shader = UsdShade.Shader.Define(self.stage, path)
        shader.CreateIdAttr(_node_id(node))
        out_type = node.getType()
        if out_type in _SHADER_TYPES:
            shader.CreateOutput("surface", Sdf.ValueTypeNames.Token)
        elif out_type == "multioutput":
            for out in node.getOutputs():
                shader.CreateOutput(_name(out.getName()), _VALUE_TYPES.get(out.getType(), Sdf.ValueTypeNames.Token))
        else:
            shader.CreateOutput("out", _VALUE_TYPES.get(out_type, Sdf.ValueTypeNames.Token))
        made[key] = shader.ConnectableAPI()
        for inp in node.getInputs():
            self._input(shader.ConnectableAPI(), inp, parent, made, material)
        return made[key]

    def _input(self, owner: UsdShade.ConnectableAPI, inp: Any, scope: Sdf.Path, made: dict, material) -> None:
        type_name = _VALUE_TYPES.get(inp.getType(), Sdf.ValueTypeNames.Token)
        usd_in = owner.CreateInput(_name(inp.getName()), type_name)
        graph_name = inp.getNodeGraphString()
        node_name = inp.getNodeName()
        if graph_name:  # a shader input fed by a top-level node graph's output
            graph = inp.getDocument().getNodeGraph(graph_name)
            if graph is not None:
                graph_api = self._graph(graph, material, made)
                out_name = inp.getOutputString() or "out"
                usd_in.ConnectToSource(graph_api, _name(out_name))
                return
        if node_name:  # an upstream node in the same scope (document or node graph)
            upstream = inp.getConnectedNode()
            if upstream is not None:
                source = self._node(upstream, scope, made, material)
                usd_in.ConnectToSource(source, _name(inp.getOutputString() or "out"))
                return
        interface = inp.getInterfaceName()
        if interface:  # a node graph node reading the graph's own input
            graph_api = UsdShade.ConnectableAPI(self.stage.GetPrimAtPath(scope))
            usd_in.ConnectToSource(graph_api, _name(interface), UsdShade.AttributeType.Input)
            return
        self._value(usd_in, inp)

    def _graph(self, graph: Any, material: UsdShade.Material, made: dict) -> UsdShade.ConnectableAPI:
        path = material.GetPath().AppendChild(_name(graph.getName()))
        key = str(path)
        if key in made:
            return made[key]
        api = UsdShade.NodeGraph.Define(self.stage, path).ConnectableAPI()
        made[key] = api
        for inp in graph.getInputs():  # the graph's interface
            self._input(api, inp, path, made, material)
        for out in graph.getOutputs():
            usd_out = api.CreateOutput(_name(out.getName()), _VALUE_TYPES.get(out.getType(), Sdf.ValueTypeNames.Token))
            upstream = out.getConnectedNode()
            if upstream is not None:
                source = self._node(upstream, path, made, material)
                usd_out.ConnectToSource(source, _name(out.getOutputString() or "out"))
        return api

    def _value(self, usd_in: UsdShade.Input, inp: Any) -> None:
        if not inp.getValueString():
            return
        kind = inp.getType()
        if kind == "filename":
            text = inp.getResolvedValueString()  # with every enclosing fileprefix applied
            if not text:
                return
            usd_in.Set(Sdf.AssetPath(anchored(text, self.identifier)))
            space = inp.getActiveColorSpace()
            if space:
                usd_in.GetAttr().SetColorSpace(space)
            return
        if kind not in _VALUE_TYPES:
            return
        value = inp.getValue()
        if kind in ("float", "integer", "boolean", "string"):
            usd_in.Set(value)
        else:
            usd_in.Set(tuple(float(x) for x in value.asTuple()))


def _node_id(node: Any) -> str:
    """The node's definition name (``info:id``), or MaterialX's naming pattern when no definition matches."""
    nodedef = node.getNodeDef()
    if nodedef is not None:
        return str(nodedef.getName())
    return f"ND_{node.getCategory()}_{node.getType()}"


def _name(text: str) -> str:
    return text if Tf.IsValidIdentifier(text) else Tf.MakeValidIdentifier(text)


def _warn(log: WarningLog | None, message: str) -> None:
    if log is not None:
        log.warn(message)
