"""The scene package manifest (nbvh.v1.SceneManifest, proto/nbvh/v1/scene.proto): its JSON face and its checks.

The manifest is stored as ``scene.nbvh.json`` at the package root, the proto3 JSON mapping of SceneManifest.
:func:`parse_manifest` is the one reader: it refuses anything a scene tracer could not place (unknown fields, a
prototype index out of range, a transform that is not 16 finite numbers or not invertible, a level of detail the
bundle lacks, a file outside the package)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import PurePosixPath

from google.protobuf import json_format

try:
    from nbvh.proto.nbvh.v1.scene_pb2 import (  # noqa: F401
        PROTOTYPE_REPRESENTATION_NEURAL,
        PROTOTYPE_REPRESENTATION_TRIANGLES,
        PROTOTYPE_REPRESENTATION_UNSPECIFIED,
        SceneBudget,
        SceneInstance,
        SceneManifest,
        ScenePrototype,
    )
except ImportError as exc:  # pragma: no cover - only on a tree that was never built
    raise ImportError("nbvh.proto was not generated: run `pip install -e .` or `python setup.py protos`") from exc

SCENE_SCHEMA = "nbvh.v1.SceneManifest"
PACKAGE_VERSION = "1.0"
MANIFEST_NAME = "scene.nbvh.json"
"""The manifest's name at the package root."""
REPRESENTATION_WORDS = {PROTOTYPE_REPRESENTATION_NEURAL: "neural", PROTOTYPE_REPRESENTATION_TRIANGLES: "triangles"}


class SceneManifestError(ValueError):
    """A scene manifest that cannot be used, saying where and why."""


def manifest_json(manifest: SceneManifest) -> str:
    """The manifest as its stored JSON (field names as in the proto, every set field; compact: a scene may have
    many instances)."""
    return json.dumps(json_format.MessageToDict(manifest, preserving_proto_field_name=True), separators=(",", ":"))


def parse_manifest(text: str | bytes, where: str = MANIFEST_NAME) -> SceneManifest:
    """The manifest ``text`` holds, checked (see the module docstring); raises :class:`SceneManifestError`."""
    try:
        manifest = json_format.Parse(text, SceneManifest())
    except (json_format.ParseError, ValueError) as exc:
        raise SceneManifestError(f"{where}: not a scene manifest: {exc}") from exc
    check_manifest(manifest, where)
    return manifest


def check_manifest(manifest: SceneManifest, where: str = MANIFEST_NAME) -> None:
    """Raise :class:`SceneManifestError` for the first thing in ``manifest`` a reader cannot use."""
    if manifest.schema != SCENE_SCHEMA:
        raise SceneManifestError(f"{where}: schema is {manifest.schema!r}, expected {SCENE_SCHEMA!r}")
    major = manifest.package_version.split(".")[0]
    if major != PACKAGE_VERSION.split(".")[0]:
        raise SceneManifestError(
            f"{where}: package version {manifest.package_version!r}; this reader reads {PACKAGE_VERSION}"
        )
    if not manifest.prototypes:
        raise SceneManifestError(f"{where}: no prototypes")
    for k, proto in enumerate(manifest.prototypes):
        at = f"{where}: prototype {k} ({proto.name})"
        if proto.representation not in REPRESENTATION_WORDS:
            raise SceneManifestError(f"{at}: representation is not set")
        _check_file(proto.file, at)
    for k, inst in enumerate(manifest.instances):
        at = f"{where}: instance {k}"
        if inst.prototype >= len(manifest.prototypes):
            raise SceneManifestError(
                f"{at}: prototype {inst.prototype} does not exist ({len(manifest.prototypes)} prototypes)"
            )
        check_transform(inst.transform, at)
        if inst.HasField("lod"):
            proto = manifest.prototypes[inst.prototype]
            if proto.representation != PROTOTYPE_REPRESENTATION_NEURAL or inst.lod >= proto.lod_count:
                raise SceneManifestError(
                    f"{at}: lod {inst.lod}, but prototype {inst.prototype} has {proto.lod_count} levels of detail"
                )


def check_transform(values: Sequence[float], at: str) -> None:
    """16 finite numbers, an affine last row, an invertible linear part."""
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise SceneManifestError(f"{at}: transform must be 16 finite numbers (row-major 4x4), got {len(values)}")
    if list(values[12:]) != [0.0, 0.0, 0.0, 1.0]:
        raise SceneManifestError(f"{at}: transform's last row must be 0 0 0 1 (affine), got {list(values[12:])}")
    a, b, c, d, e, f, g, h, i = (values[r * 4 + col] for r in range(3) for col in range(3))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if not abs(det) > 1e-300:
        raise SceneManifestError(f"{at}: transform is not invertible")


def _check_file(name: str, at: str) -> None:
    path = PurePosixPath(name)
    if not name or path.is_absolute() or ".." in path.parts or "\\" in name:
        raise SceneManifestError(f"{at}: file {name!r} must be a relative path inside the package")
