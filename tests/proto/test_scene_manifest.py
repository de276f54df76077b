"""The scene package manifest (proto/nbvh/v1/scene.proto, proto/scene.py): its JSON round trip and its checks."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from nbvh.proto.manifest import Bounds, SourceAsset, Vec3
from nbvh.proto.scene import (
    PACKAGE_VERSION,
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    SCENE_SCHEMA,
    SceneInstance,
    SceneManifest,
    SceneManifestError,
    ScenePrototype,
    manifest_json,
    parse_manifest,
)

IDENTITY = [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


def manifest() -> SceneManifest:
    m = SceneManifest(schema=SCENE_SCHEMA, package_version=PACKAGE_VERSION, scene_mode="per-prototype")
    m.source.CopyFrom(SourceAsset(name="layout.usd", up_axis="Y", meters_per_unit=0.01))
    m.prototypes.append(
        ScenePrototype(
            name="/World/Chair0",
            representation=PROTOTYPE_REPRESENTATION_NEURAL,
            file="bundles/p000_chair.nbvh",
            triangles=24,
            lod_count=2,
            bounds=Bounds(min=Vec3(x=0, y=0, z=0), max=Vec3(x=1, y=1, z=1.2)),
            found_by=["usd_instance"],
        )
    )
    m.prototypes.append(
        ScenePrototype(name="floor", representation=PROTOTYPE_REPRESENTATION_TRIANGLES, file="meshes/p001_floor.glb")
    )
    moved = list(IDENTITY)
    moved[3] = 5.0
    m.instances.extend(
        [
            SceneInstance(prototype=0, transform=IDENTITY, path="/World/Chair0"),
            SceneInstance(prototype=0, transform=moved, lod=0),
            SceneInstance(prototype=1, transform=IDENTITY),
        ]
    )
    return m


def test_round_trip_keeps_instances_transforms_and_lods():
    text = manifest_json(manifest())
    back = parse_manifest(text)
    assert back == manifest()
    assert not back.instances[0].HasField("lod") and back.instances[1].HasField("lod") and back.instances[1].lod == 0
    assert '"representation":"PROTOTYPE_REPRESENTATION_NEURAL"' in text


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: setattr(m, "schema", "nbvh.v1.BundleManifest"), "schema"),
        (lambda m: setattr(m, "package_version", "2.0"), "package version"),
        (lambda m: setattr(m.instances[2], "prototype", 7), "prototype 7 does not exist"),
        (lambda m: m.instances[0].transform.pop(), "16 finite numbers"),
        (lambda m: m.instances[0].transform.__setitem__(0, float("nan")), "16 finite numbers"),
        (lambda m: m.instances[0].transform.__setitem__(12, 1.0), "affine"),
        (lambda m: [m.instances[0].transform.__setitem__(i, 0.0) for i in (0, 5, 10)], "not invertible"),
        (lambda m: setattr(m.instances[1], "lod", 2), "levels of detail"),
        (lambda m: setattr(m.instances[2], "lod", 0), "levels of detail"),  # triangles have no LoDs
        (lambda m: setattr(m.prototypes[1], "file", "../outside.glb"), "inside the package"),
        (lambda m: setattr(m.prototypes[1], "file", "/abs.glb"), "inside the package"),
        (lambda m: setattr(m.prototypes[1], "representation", 0), "representation is not set"),
    ],
)
def test_a_manifest_a_reader_cannot_use_is_refused(change, message):
    m = manifest()
    change(m)
    with pytest.raises(SceneManifestError, match=message):
        parse_manifest(manifest_json(m))


def test_unknown_fields_and_non_json_are_refused():
    with pytest.raises(SceneManifestError, match="not a scene manifest"):
        parse_manifest('{"schema": "nbvh.v1.SceneManifest", "extra": 1}')
    with pytest.raises(SceneManifestError, match="not a scene manifest"):
        parse_manifest(b"\x00not json")


def test_every_message_enum_and_field_is_commented():
    """buf lint checks services and RPCs (buf.yaml); the scene schema documents every element too."""
    text = (Path(__file__).parents[2] / "proto" / "nbvh" / "v1" / "scene.proto").read_text().splitlines()
    declaration = re.compile(r"^\s*(message |enum |(optional |repeated )?[\w.]+ \w+ = \d+;|[A-Z_]+ = \d+;)")
    missing = [
        line.strip()
        for k, line in enumerate(text)
        if declaration.match(line) and not text[k - 1].strip().startswith("//")
    ]
    assert not missing, missing
