"""Just enough glTF container parsing to sanity-check a GLB and to name its images.

trimesh parses the geometry; this module only (a) rejects truncated or mislabelled GLB files with a clear message
before trimesh fails in an arbitrary place, and (b) recovers which image each material's baseColorTexture uses,
which trimesh does not keep, so the report can name textures and list missing ones.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from typing import Any

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CLAMP_TO_EDGE = 33071


@dataclass
class GltfImages:
    """Per material name: the label of its baseColorTexture image (external URI, or "<file>#image<i>")."""

    base_color_image: dict[str, str] = field(default_factory=dict)
    base_color_wrap: dict[str, str] = field(default_factory=dict)
    """Per material name: "clamp" when the texture's sampler clamps (CLAMP_TO_EDGE), else "repeat"."""


def check_glb(path: str) -> None:
    """Raise ``unreadable`` unless ``path`` starts like a complete GLB 2.0 file (header, JSON chunk in bounds)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(20)
    if len(head) < 12 or head[:4] != _GLB_MAGIC:
        raise AssetError(errors.UNREADABLE, f"{path}: not a GLB file (missing the 'glTF' magic bytes)", source=path)
    version, length = struct.unpack_from("<II", head, 4)
    if version != 2:
        raise AssetError(
            errors.UNREADABLE, f"{path}: GLB container version {version}; only glTF 2.0 is supported", source=path
        )
    if length > size:
        raise AssetError(
            errors.UNREADABLE,
            f"{path}: truncated GLB: header declares {length} bytes but the file has {size}",
            source=path,
        )
    if len(head) < 20:
        raise AssetError(errors.UNREADABLE, f"{path}: truncated GLB: no JSON chunk", source=path)
    chunk_len, chunk_type = struct.unpack_from("<II", head, 12)
    if chunk_type != _CHUNK_JSON or 20 + chunk_len > length:
        raise AssetError(
            errors.UNREADABLE, f"{path}: corrupt GLB: first chunk is not an in-bounds JSON chunk", source=path
        )
    if read_gltf_json(path, is_glb=True) is None:
        raise AssetError(errors.UNREADABLE, f"{path}: corrupt GLB: the JSON chunk is not valid UTF-8 JSON", source=path)


def read_gltf_json(path: str, is_glb: bool) -> dict[str, Any] | None:
    """The glTF JSON document, or None when it cannot be parsed (trimesh will then report the real error)."""
    try:
        with open(path, "rb") as f:
            if is_glb:
                f.seek(12)
                chunk_len, _ = struct.unpack("<II", f.read(8))
                raw = f.read(chunk_len)
            else:
                raw = f.read()
        doc = json.loads(raw.decode("utf-8"))
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError, struct.error, UnicodeDecodeError):
        return None


def image_labels(doc: dict[str, Any] | None, file_name: str) -> GltfImages:
    """Map material names to their base-colour image labels (best effort: malformed entries are skipped)."""
    out = GltfImages()
    if not doc:
        return out
    images = doc.get("images") or []
    textures = doc.get("textures") or []
    for i, mat in enumerate(doc.get("materials") or []):
        if not isinstance(mat, dict):
            continue
        name = str(mat.get("name", f"material{i}"))
        pbr = mat.get("pbrMetallicRoughness") or {}
        try:
            texture = textures[pbr["baseColorTexture"]["index"]]
            source = texture["source"]
            img = images[source]
        except (KeyError, IndexError, TypeError):
            continue
        try:
            sampler = (doc.get("samplers") or [])[texture["sampler"]]
            out.base_color_wrap[name] = "clamp" if sampler.get("wrapS") == _CLAMP_TO_EDGE else "repeat"
        except (KeyError, IndexError, TypeError, AttributeError):
            out.base_color_wrap[name] = "repeat"  # glTF's default sampler repeats
        uri = img.get("uri") if isinstance(img, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:"):
            out.base_color_image[name] = uri
        else:
            label = f"{file_name}#image{source}"
            if isinstance(img, dict) and img.get("name"):
                label += f":{img['name']}"
            out.base_color_image[name] = label
    return out
