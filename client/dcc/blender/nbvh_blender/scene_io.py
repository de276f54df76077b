"""What the add-on does in Blender's data: export the selection, load the report image, add the preview object.
Runs on Blender's main thread (bpy is not thread-safe); the network and the tracing happen in ``jobs``."""

from __future__ import annotations

from pathlib import Path

import bpy  # type: ignore[import-not-found]
import mathutils  # type: ignore[import-not-found]
import numpy as np

from .preview_points import PreviewPoints, bundle_to_blender

FORMATS = {"GLTF": ".glb", "USD": ".usdc"}
POINTS_GROUP = "NBVH preview points"
MATERIAL = "NBVH preview albedo"
ALBEDO, NORMAL = "nbvh_albedo", "nbvh_normal"


def selected_meshes(context) -> list:
    return [o for o in context.selected_objects if o.type in {"MESH", "CURVE", "SURFACE", "META", "FONT"}]


def export_selection(context, folder: str | Path, export_format: str, name: str) -> Path:
    """Write the selected objects (modifiers applied, world transforms) with Blender's own exporter: glTF binary
    (+Y up, as glTF is) or USD (Z up, as Blender's scene is)."""
    if not selected_meshes(context):
        raise ValueError("select the objects to send (meshes, curves or text)")
    path = Path(folder) / (name + FORMATS[export_format])
    if export_format == "GLTF":
        result = bpy.ops.export_scene.gltf(
            filepath=str(path), export_format="GLB", use_selection=True, export_apply=True, export_yup=True
        )
    else:
        result = bpy.ops.wm.usd_export(
            filepath=str(path),
            selected_objects_only=True,
            export_animation=False,
            export_materials=True,
            export_subdivision="TESSELLATE",
            convert_orientation=False,
            evaluation_mode="RENDER",
        )
    if "FINISHED" not in result or not path.is_file():
        raise RuntimeError(f"Blender's {export_format} exporter wrote no {path.name}")
    return path


def load_report_image(path: str | Path, name: str):
    """The report's preview image as a Blender image (shown in the Image Editor), reloaded when it exists."""
    image = bpy.data.images.load(str(path), check_existing=True)
    image.reload()
    image.name = f"NBVH report {name}"
    return image


def _points_material():
    mat = bpy.data.materials.get(MATERIAL)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(MATERIAL)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = ALBEDO
    attr.location = (-300, 200)
    links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def _points_group(radius: float, material):
    """Geometry Nodes: the mesh's vertices as render points of ``radius``, with the albedo material."""
    group = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    inp, out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    to_points, set_mat = nodes.new("GeometryNodeMeshToPoints"), nodes.new("GeometryNodeSetMaterial")
    to_points.inputs["Radius"].default_value = radius
    set_mat.inputs["Material"].default_value = material
    links.new(inp.outputs[0], to_points.inputs["Mesh"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], out.inputs[0])
    for i, node in enumerate((inp, to_points, set_mat, out)):
        node.location = (250 * i, 0)
    return group


def add_preview_object(context, preview: PreviewPoints, name: str, export_format: str, bundle_path: str | Path):
    """A mesh of the bundle's hit points (vertex attributes ``nbvh_albedo`` colour and ``nbvh_normal``), drawn as
    points in the viewport and as spheres in renders (a Geometry Nodes modifier), placed in Blender's frame."""
    n = len(preview.points)
    mesh = bpy.data.meshes.new(f"NBVH preview {name}")
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", preview.points.astype(np.float32).ravel())
    normals = mesh.attributes.new(NORMAL, "FLOAT_VECTOR", "POINT")
    normals.data.foreach_set("vector", preview.normals.astype(np.float32).ravel())
    colours = mesh.color_attributes.new(ALBEDO, "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([preview.albedo, np.ones((n, 1), np.float32)], axis=1)
    colours.data.foreach_set("color", rgba.astype(np.float32).ravel())
    mesh.update()
    obj = bpy.data.objects.new(f"NBVH preview {name}", mesh)
    obj.matrix_world = mathutils.Matrix(bundle_to_blender(export_format).tolist())  # rows
    obj["nbvh_bundle"] = bpy.path.relpath(str(bundle_path))
    obj["nbvh_points"] = n
    modifier = obj.modifiers.new("NBVH points", "NODES")
    modifier.node_group = _points_group(0.6 * preview.spacing, _points_material())
    context.scene.collection.objects.link(obj)
    return obj
