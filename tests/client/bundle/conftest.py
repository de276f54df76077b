"""A small bundle built without training: a hand-made model header, random fp16 weights, five cut nodes."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from nbvh.client.bundle import write_bundle
from tests.support.bundles import ONNX_STANDIN, small_header, small_manifest, small_nodes, small_tensors


@pytest.fixture
def parts() -> SimpleNamespace:
    header = small_header()
    return SimpleNamespace(
        manifest=small_manifest(header),
        header=header,
        nodes=small_nodes(),
        tensors=small_tensors(header),
        onnx=ONNX_STANDIN,
    )


@pytest.fixture
def bundle_path(tmp_path, parts):
    path = tmp_path / "small.nbvh"
    write_bundle(path, parts.manifest, parts.header, parts.nodes, parts.tensors, parts.onnx)
    return path


@pytest.fixture
def bundle_bytes(bundle_path) -> bytes:
    return bundle_path.read_bytes()
