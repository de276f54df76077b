"""The panel (3D Viewport sidebar, "N-BVH" tab), its settings, the add-on preferences and the two operators.

"Compress selection" exports, then hands the network to a ``jobs.JobTask`` thread; interactively it is a modal
operator that polls that thread on a timer (Blender's UI never waits on the network) and drives the window
manager's progress bar and the panel's status line; from a script or ``blender -b`` it runs to the end.
"Cancel" (or Esc while it runs) cancels the job on the server."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import bpy  # type: ignore[import-not-found]

from . import jobs, scene_io, sdk

PRESETS = [
    ("tiny", "Tiny", "seconds: a smoke test of the pipeline"),
    ("fast", "Fast", "CPU minutes"),
    ("balanced", "Balanced", "the default trade-off"),
    ("paper", "Paper", "the paper's recipe, for a GPU server"),
]
EXPORT_FORMATS = [
    ("GLTF", "glTF", "Blender's glTF 2.0 exporter (binary .glb)"),
    ("USD", "USD", "Blender's USD exporter (.usdc)"),
]
ACTIVE: dict[str, JobController] = {}
"""The running job of each scene (one at a time), by scene name: what Cancel acts on."""


def addon_prefs(context):
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


class NBVH_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    sdk_path: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="SDK folder",
        subtype="DIR_PATH",
        description="site-packages folder holding nbvh and its dependencies (grpcio, numpy, onnxruntime), put on "
        "sys.path; leave empty when nbvh is installed into Blender's Python",
    )

    def draw(self, context):
        self.layout.prop(self, "sdk_path")
        problem = sdk.ensure_sdk(self.sdk_path)
        self.layout.label(text=problem or "nbvh SDK found", icon="ERROR" if problem else "CHECKMARK")


class NBVH_SceneSettings(bpy.types.PropertyGroup):
    server: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Server", description='"host:port" or "grpcs://host:port"; empty: the profile\'s'
    )
    profile: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Token profile",
        description="profile of the nbvh config file holding server and token (empty: NBVH_PROFILE or "
        '"default"); the token itself is never stored in the .blend',
    )
    bundle_name: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Bundle name", description="<blend>_<name>.nbvh next to the .blend; empty: the active object's name"
    )
    preset: bpy.props.EnumProperty(name="Preset", items=PRESETS, default="fast")  # type: ignore[valid-type]
    max_kib: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Byte budget (KiB)", min=0, soft_max=65536, description="largest bundle; 0: the preset's"
    )
    steps: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Steps", min=0, description="optimiser steps; 0: the preset's"
    )
    export_format: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Export", items=EXPORT_FORMATS, default="GLTF"
    )
    preview_resolution: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Preview rays", min=8, max=512, default=64, description="rays per side on each of the six faces"
    )
    status: bpy.props.StringProperty(name="Status")  # type: ignore[valid-type]
    progress: bpy.props.FloatProperty(name="Progress", min=0, max=1, subtype="FACTOR")  # type: ignore[valid-type]
    job_id: bpy.props.StringProperty(name="Job")  # type: ignore[valid-type]

    def options(self, name: str) -> jobs.JobOptions:
        return jobs.JobOptions(
            server=self.server.strip(),
            profile=self.profile.strip(),
            preset=self.preset,
            max_bytes=self.max_kib * 1024,
            steps=self.steps,
            name=name,
            labels={"dcc": "blender", "blender": bpy.app.version_string},
            preview_resolution=self.preview_resolution,
        )


class JobController:
    """One "Compress selection": export on the main thread, the job on a ``JobTask`` thread, and ``step()`` (the
    modal operator's timer tick) to mirror its state into the UI; ``finish()`` adds what came back."""

    def __init__(self, context, name: str = "") -> None:
        settings = context.scene.nbvh
        prefs = addon_prefs(context)
        problem = sdk.ensure_sdk(prefs.sdk_path if prefs else "")
        if problem:
            raise RuntimeError(problem)
        if not bpy.data.filepath:
            raise RuntimeError("save the .blend first: the bundle is written next to it")
        objects = scene_io.selected_meshes(context)
        if not objects:
            raise ValueError("select the objects to send (meshes, curves or text)")
        active = context.active_object if context.active_object in objects else objects[0]
        self.name = name or settings.bundle_name.strip() or active.name
        self.scene_name = context.scene.name
        self.export_format = settings.export_format
        self.folder = Path(tempfile.mkdtemp(prefix="nbvh-blender-"))
        asset = scene_io.export_selection(context, self.folder, self.export_format, jobs.safe_name(self.name))
        self.task = jobs.JobTask(asset, bpy.data.filepath, settings.options(self.name))
        self.preview_object = None
        self.report_image = None

    def start(self) -> JobController:
        ACTIVE[self.scene_name] = self
        self.task.start()
        return self

    def step(self, context) -> jobs.Snapshot:
        snap = self.task.snapshot()
        settings = context.scene.nbvh
        settings.status, settings.progress, settings.job_id = snap.status, snap.fraction, snap.job_id
        context.window_manager.progress_update(int(100 * snap.fraction))
        for area in getattr(context.screen, "areas", ()):
            area.tag_redraw()
        return snap

    def finish(self, context) -> jobs.Snapshot:
        snap = self.step(context)
        ACTIVE.pop(self.scene_name, None)
        shutil.rmtree(self.folder, ignore_errors=True)
        if snap.state == "SUCCEEDED":
            if self.task.report_image is not None:
                self.report_image = scene_io.load_report_image(self.task.report_image, self.name)
            self.preview_object = scene_io.add_preview_object(
                context, self.task.preview, self.name, self.export_format, self.task.bundle_path
            )
        return snap


class NBVH_OT_compress_selection(bpy.types.Operator):
    """Export the selection, compress it on the nbvh server, download the bundle next to the .blend and add a
    preview of it"""

    bl_idname = "nbvh.compress_selection"
    bl_label = "Compress selection"
    bl_options = {"REGISTER"}  # noqa: RUF012 (Blender reads a plain set)

    timeout_s: bpy.props.FloatProperty(default=3600.0, options={"HIDDEN"})  # type: ignore[valid-type]
    _timer = None
    _controller: JobController | None = None

    @classmethod
    def poll(cls, context):
        return bool(scene_io.selected_meshes(context)) and context.scene.name not in ACTIVE

    def _begin(self, context) -> bool:
        try:
            self._controller = JobController(context).start()
        except (RuntimeError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return False
        context.window_manager.progress_begin(0, 100)
        return True

    def _end(self, context) -> set[str]:
        assert self._controller is not None
        snap = self._controller.finish(context)
        context.window_manager.progress_end()
        if snap.state == "SUCCEEDED":
            self.report({"INFO"}, f"N-BVH {snap.job_id[:8]}: {self._controller.task.bundle_path.name}, {snap.status}")
            return {"FINISHED"}
        self.report({"WARNING" if snap.state == "CANCELLED" else "ERROR"}, f"N-BVH job {snap.status}")
        return {"CANCELLED"}

    def execute(self, context):  # scripts and blender -b: to the end, blocking
        if not self._begin(context):
            return {"CANCELLED"}
        assert self._controller is not None
        jobs.wait(self._controller.task, self.timeout_s)
        return self._end(context)

    def invoke(self, context, event):  # the UI: modal, polling the job's thread
        if not self._begin(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        assert self._controller is not None
        if event.type == "ESC" and event.value == "PRESS":
            self._controller.task.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._controller.step(context).state == "RUNNING":
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self._end(context)


class NBVH_OT_cancel_job(bpy.types.Operator):
    """Cancel the running N-BVH job on the server"""

    bl_idname = "nbvh.cancel_job"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return context.scene.name in ACTIVE

    def execute(self, context):
        ACTIVE[context.scene.name].task.cancel()
        context.scene.nbvh.status = "cancelling"
        return {"FINISHED"}


class NBVH_PT_panel(bpy.types.Panel):
    bl_label = "N-BVH"
    bl_idname = "NBVH_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "N-BVH"

    def draw(self, context):
        settings, layout = context.scene.nbvh, self.layout
        for name in (
            "server",
            "profile",
            "bundle_name",
            "preset",
            "max_kib",
            "steps",
            "export_format",
            "preview_resolution",
        ):
            layout.prop(settings, name)
        running = context.scene.name in ACTIVE
        row = layout.row()
        row.operator(NBVH_OT_compress_selection.bl_idname, icon="EXPORT")
        if running:
            row.operator(NBVH_OT_cancel_job.bl_idname, icon="CANCEL")
        if settings.status:
            if running and hasattr(layout, "progress"):
                layout.progress(factor=settings.progress, text=settings.status)
            else:
                layout.label(text=settings.status)


CLASSES = (NBVH_AddonPreferences, NBVH_SceneSettings, NBVH_OT_compress_selection, NBVH_OT_cancel_job, NBVH_PT_panel)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.nbvh = bpy.props.PointerProperty(type=NBVH_SceneSettings)


def unregister() -> None:
    for task in list(ACTIVE.values()):
        task.task.cancel()
    ACTIVE.clear()
    del bpy.types.Scene.nbvh
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
