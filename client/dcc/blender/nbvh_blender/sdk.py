"""Finding the nbvh SDK from inside Blender's Python (no bpy here).

The add-on vendors nothing: the SDK's dependencies (grpcio, protobuf, numpy, onnxruntime) are compiled per platform
and per Python, and a studio deploys them once, as a site-packages folder on a shared path, not inside every
artist's add-on zip. The add-on preference "SDK folder" (or ``NBVH_BLENDER_SDK``, ``os.pathsep``-separated) names
such folders; they are put on ``sys.path`` before the first SDK import. Where ``nbvh`` is already importable (``pip
install nbvh`` into Blender's own Python) nothing needs setting."""

from __future__ import annotations

import importlib
import os
import sys

ENV = "NBVH_BLENDER_SDK"


def sdk_folders(preference: str = "") -> list[str]:
    """The folders to put on ``sys.path``: the preference's, then the environment's, each expanded."""
    out = []
    for text in (preference, os.environ.get(ENV, "")):
        for part in text.split(os.pathsep):
            part = os.path.abspath(os.path.expanduser(part.strip())) if part.strip() else ""
            if part and part not in out:
                out.append(part)
    return out


def ensure_sdk(preference: str = "") -> str:
    """Make ``nbvh.client`` importable; returns "" when it is, else a sentence saying what to do."""
    for folder in sdk_folders(preference):
        if folder not in sys.path:
            sys.path.append(folder)
    importlib.invalidate_caches()
    try:
        importlib.import_module("nbvh.client.api")
        importlib.import_module("nbvh.client.query.runtime")
    except ImportError as exc:
        return (
            f"the nbvh SDK cannot be imported ({exc}): set the add-on's SDK folder preference to a site-packages "
            f"folder holding nbvh and its dependencies, or pip install nbvh into Blender's Python"
        )
    return ""
