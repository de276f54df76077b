"""N-BVH for Blender: compress the selection on an nbvh server and preview the bundle that comes back.

Blender imports this package and calls ``register()``; everything that needs bpy lives in ``ui`` and ``scene_io``,
so ``jobs``, ``preview_points`` and ``sdk`` import (and are tested) without Blender."""

bl_info = {
    "name": "N-BVH",
    "author": "nbvh",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D Viewport > Sidebar > N-BVH",
    "description": "Compress the selection into a neural BVH bundle on an nbvh server and preview it",
    "category": "Import-Export",
}


def register() -> None:
    from . import ui

    ui.register()


def unregister() -> None:
    from . import ui

    ui.unregister()
