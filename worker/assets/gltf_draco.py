"""KHR_draco_mesh_compression primitives decoded with DracoPy into the arrays of the accessors they stand for.

A Draco primitive keeps its accessors (type, component type, ``normalized``) but they have no data: the
extension's buffer view holds one compressed mesh, and its ``attributes`` map glTF attribute names to Draco
attribute ids. Attributes the extension does not list are stored uncompressed and read as usual.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .gltf_buffers import COMPONENT_DTYPES, TYPE_SIZES

EXTENSION = "KHR_draco_mesh_compression"


def decode_primitive(
    prim: dict[str, Any], accessors: list[Any], view: Callable[[int], bytes], source: str, mesh: str
) -> dict[int, np.ndarray]:
    """Accessor index -> decoded (count, components) array, in the accessor's declared component type (so that
    ``normalized`` applies as for plain data), for the indices and every attribute the extension covers."""
    ext = prim["extensions"][EXTENSION]

    def fail(message: str) -> AssetError:
        return AssetError(
            errors.UNREADABLE, f"{source}: mesh {mesh!r} ({EXTENSION}): {message}", source=source, where=mesh
        )

    if (
        not isinstance(ext, dict)
        or not isinstance(ext.get("bufferView"), int)
        or not isinstance(ext.get("attributes"), dict)
    ):
        raise fail("the extension needs a bufferView and an attributes map")
    import DracoPy  # a compiled module; only paid for by files that use it

    try:
        decoded = DracoPy.decode(view(ext["bufferView"]))
    except AssetError:
        raise
    except Exception as exc:  # DracoPy raises its own failure types for corrupt data
        raise fail(f"cannot decode the compressed mesh: {exc}") from exc
    by_id = {int(a["unique_id"]): np.asarray(a["data"]) for a in decoded.attributes}
    attributes = prim.get("attributes") or {}
    out: dict[int, np.ndarray] = {}
    for name, draco_id in ext["attributes"].items():
        index = attributes.get(name)
        if index is None:
            continue  # compressed but not used by the primitive: nothing refers to it
        if draco_id not in by_id:
            raise fail(f"attribute {name} names Draco attribute {draco_id}, which the compressed mesh lacks")
        out[index] = _typed(by_id[draco_id], accessors[index], fail, name)
    faces = getattr(decoded, "faces", None)
    if prim.get("indices") is not None:
        if faces is None:
            raise fail("the primitive has indices but the compressed data is a point cloud")
        out[prim["indices"]] = np.asarray(faces, np.uint32).reshape(-1, 1)
    return out


def _typed(data: np.ndarray, accessor: Any, fail: Callable[[str], AssetError], name: str) -> np.ndarray:
    """Draco gives floats for float attributes and integers for quantized ones; integers are cast to the accessor's
    declared component type (as the glTF extension requires them to match) so ``normalized`` means the same."""
    fields = accessor if isinstance(accessor, dict) else {}
    dtype = COMPONENT_DTYPES.get(fields.get("componentType", -1))
    width = TYPE_SIZES.get(str(fields.get("type")))
    if dtype is None or width is None:
        raise fail(f"attribute {name}'s accessor has an invalid componentType or type")
    data = data.reshape(len(data), -1)
    if data.shape[1] != width:
        raise fail(f"attribute {name} decodes to {data.shape[1]} components; its accessor declares {width}")
    return data.astype(np.float32 if data.dtype.kind == "f" else dtype, copy=False)
