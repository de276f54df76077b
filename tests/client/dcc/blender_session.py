"""Run by the Blender environment's Python (headless bpy), not collected by pytest: installs the add-on's zip,
builds a scene (a subdivided cube and a UV sphere), runs the add-on against the server named on the command line
(glTF through the operator, USD through the modal operator's controller, step by step as its timer would, and a
long job cancelled from the UI's Cancel operator), renders the reference next to the preview, and writes what it
saw as JSON for test_blender_addon.py to check."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# isort: off
import bpy  # first: the bpy module makes bmesh and mathutils importable
import bmesh
import mathutils

# isort: on
import numpy as np

CUBE = {"location": (-1.2, 0.0, 0.0), "half": 0.8}
SPHERE = {"location": (1.2, 0.3, 0.6), "radius": 0.7}


def build_scene() -> None:
    bpy.ops.mesh.primitive_cube_add(size=2 * CUBE["half"], location=CUBE["location"])
    cube = bpy.context.active_object
    cube.name = "Cube"
    bm = bmesh.new()
    bm.from_mesh(cube.data)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=3, use_grid_fill=True)
    bm.to_mesh(cube.data)
    bm.free()
    bpy.ops.mesh.primitive_uv_sphere_add(
        radius=SPHERE["radius"], location=SPHERE["location"], segments=48, ring_count=24
    )
    sphere = bpy.context.active_object
    sphere.name = "Sphere"
    bpy.ops.object.shade_smooth()
    for obj, colour in ((cube, (0.8, 0.25, 0.1, 1)), (sphere, (0.15, 0.35, 0.8, 1))):
        mat = bpy.data.materials.new(f"{obj.name} paint")
        mat.use_nodes = True
        next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED").inputs["Base Color"].default_value = colour
        obj.data.materials.append(mat)


def select_references() -> None:
    for obj in bpy.context.scene.objects:
        obj.select_set(obj.name in ("Cube", "Sphere"))
    bpy.context.view_layer.objects.active = bpy.data.objects["Sphere"]


def surface_distance(world: np.ndarray) -> np.ndarray:
    c, r = np.array(SPHERE["location"]), SPHERE["radius"]
    to_sphere = np.abs(np.linalg.norm(world - c, axis=1) - r)
    q = np.abs(world - np.array(CUBE["location"])) - CUBE["half"]
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return np.minimum(to_sphere, np.abs(outside + inside))


def describe(obj, image, bundle_path: Path) -> dict:
    """The preview object's points in Blender's world (distance to the reference surfaces), the report image and
    the bundle file."""
    out: dict = {"bundle": str(bundle_path), "bundle_exists": bundle_path.is_file()}
    if obj is not None:
        local = np.empty(len(obj.data.vertices) * 3, np.float32)
        obj.data.vertices.foreach_get("co", local)
        m = np.array(obj.matrix_world)
        world = local.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        d = surface_distance(world)
        out["preview"] = {
            "name": obj.name,
            "points": len(world),
            "median_distance": float(np.median(d)) if len(d) else None,
            "within_0.1": float((d < 0.1).mean()) if len(d) else 0.0,
            "attributes": sorted(a.name for a in obj.data.attributes),
            "modifier": obj.modifiers[0].type if obj.modifiers else "",
        }
    if image is not None:
        out["image"] = {"name": image.name, "size": list(image.size), "filepath": image.filepath}
    return out


def run_modal_steps(ui, cancel_at_training: bool = False, timeout_s: float = 300) -> dict:
    """What the modal operator does, tick by tick: the controller's step() on a timer, then finish()."""
    wm = bpy.context.window_manager
    controller = ui.JobController(bpy.context).start()
    wm.progress_begin(0, 100)
    fractions, cancelled, deadline = [], False, time.monotonic() + timeout_s
    while (snap := controller.step(bpy.context)).state == "RUNNING":
        fractions.append(round(snap.fraction, 4))
        if cancel_at_training and not cancelled and "training step" in snap.status:
            assert bpy.ops.nbvh.cancel_job() == {"FINISHED"}
            cancelled = True
        if time.monotonic() > deadline:
            controller.task.cancel()
            raise TimeoutError(snap.status)
        time.sleep(0.1)
    snap = controller.finish(bpy.context)
    wm.progress_end()
    out = describe(controller.preview_object, controller.report_image, controller.task.bundle_path)
    out.update(state=snap.state, status=snap.status, job_id=snap.job_id, error=snap.error, events=snap.events)
    out.update(fractions=fractions, cancel_pressed=cancelled)
    return out


def render(path: Path, show: set[str], resolution=(320, 240)) -> None:
    scene = bpy.context.scene
    for obj in scene.objects:
        if obj.type in ("MESH",):
            obj.hide_render = obj.name not in show
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def render_side_by_side(preview_name: str, out: Path) -> dict:
    from PIL import Image

    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 24
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = 360, 270
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    world = bpy.data.worlds.new("studio")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.6, 0.62, 0.66, 1)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    scene.world = world
    cam_data = bpy.data.cameras.new("camera")
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.6, -6.5, 3.4)
    target = mathutils.Vector((0.0, 0.0, 0.3))
    cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam_data.lens = 40
    scene.camera = cam
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.7, 0.2, 0.6)
    scene.collection.objects.link(sun)
    folder = out.parent
    started = time.monotonic()
    render(folder / "reference.png", {"Cube", "Sphere"})
    render(folder / "preview.png", {preview_name})
    seconds = time.monotonic() - started
    left, right = Image.open(folder / "reference.png").convert("RGB"), Image.open(folder / "preview.png")
    both = Image.new("RGB", (left.width + right.width + 8, left.height), (255, 255, 255))
    both.paste(left, (0, 0))
    both.paste(right.convert("RGB"), (left.width + 8, 0))
    both.save(out)
    background = np.array(right.convert("RGB"), np.int16)
    corner = background[2, 2]
    covered = float((np.abs(background - corner).sum(axis=2) > 30).mean())
    return {"path": str(out), "size": list(both.size), "seconds": seconds, "preview_coverage": covered}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--zip", required=True)
    parser.add_argument("--sdk", required=True)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--profile", required=True)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--render", type=Path)
    args = parser.parse_args()
    report: dict = {"blender": bpy.app.version_string}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=args.zip, overwrite=True)
    bpy.ops.preferences.addon_enable(module="nbvh_blender")
    bpy.context.preferences.addons["nbvh_blender"].preferences.sdk_path = args.sdk
    ui = sys.modules["nbvh_blender.ui"]
    report["addon_file"] = sys.modules["nbvh_blender"].__file__

    build_scene()
    blend = args.work / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    settings = bpy.context.scene.nbvh
    settings.profile, settings.preset, settings.steps = args.profile, "tiny", args.steps
    settings.preview_resolution = 48

    select_references()
    settings.export_format, settings.bundle_name = "GLTF", "gltf"
    started = time.monotonic()
    result = bpy.ops.nbvh.compress_selection()  # a script's call: execute(), to the end
    report["gltf_operator"] = sorted(result)
    gltf = [o for o in bpy.data.objects if o.name.startswith("NBVH preview")]
    report["gltf"] = {"seconds": time.monotonic() - started, "status": settings.status, "job_id": settings.job_id}
    if gltf:
        gltf[0].name = "NBVH preview glTF"
        report["gltf"]["bundle"] = bpy.path.abspath(gltf[0]["nbvh_bundle"])

    select_references()
    settings.export_format, settings.bundle_name = "USD", "usd"
    started = time.monotonic()
    report["usd"] = run_modal_steps(ui)
    report["usd"]["seconds"] = time.monotonic() - started

    select_references()
    settings.export_format, settings.steps, settings.bundle_name = "GLTF", 100000, "long"
    report["cancel"] = run_modal_steps(ui, cancel_at_training=True)

    obj, image = bpy.data.objects.get("NBVH preview glTF"), bpy.data.images.get("NBVH report gltf")
    report["gltf"].update(describe(obj, image, Path(report["gltf"].get("bundle", ""))))
    report["images"] = sorted(i.name for i in bpy.data.images)
    if args.render and "preview" in report["gltf"]:
        usd_preview = report["usd"].get("preview", {}).get("name")
        if usd_preview:
            bpy.data.objects[usd_preview].hide_render = True
        report["render"] = render_side_by_side("NBVH preview glTF", args.render)
    (args.work / "session.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
