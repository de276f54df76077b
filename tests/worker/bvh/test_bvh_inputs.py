"""Input validation and conversion of nbvh.worker.bvh.build_bvh / BVHConfig."""

from __future__ import annotations

import numpy as np
import pytest

from nbvh.worker.bvh import BVHConfig, build_bvh

POS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
TRI = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]], np.int32)


def _same(a, b) -> None:
    for name in ("bounds_min", "bounds_max", "left", "right", "first", "count", "tri_order", "depth", "parent"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_dtype_conversion_and_layout() -> None:
    ref = build_bvh(POS, TRI)
    _same(ref, build_bvh(POS.astype(np.float64), TRI.astype(np.int64)))
    _same(ref, build_bvh(POS.astype(np.float16), TRI.astype(np.uint16)))
    _same(ref, build_bvh(POS.tolist(), TRI.tolist()))
    _same(ref, build_bvh(np.asfortranarray(POS), np.asfortranarray(TRI)))
    strided = np.zeros((4, 6), np.float32)
    strided[:, ::2] = POS
    _same(ref, build_bvh(strided[:, ::2], TRI))
    _same(ref, build_bvh(POS.astype(np.int32), TRI))  # integer coordinates are fine


@pytest.mark.parametrize(
    "positions, triangles, match",
    [
        (np.zeros((4, 2), np.float32), TRI, r"positions must have shape \(V, 3\)"),
        (np.zeros(12, np.float32), TRI, r"positions must have shape \(V, 3\)"),
        (POS, np.zeros((3, 4), np.int32), r"triangles must have shape \(T, 3\)"),
        (POS, np.zeros(9, np.int32), r"triangles must have shape \(T, 3\)"),
        (POS, np.zeros((0, 3), np.int32), "triangles is empty"),
        (POS, TRI.astype(np.float32), "triangles must be an integer array"),
        (POS, TRI.astype(bool), "triangles must be an integer array"),
        (POS.astype(complex), TRI, "positions must be a real numeric array"),
        (np.array([["a", "b", "c"]]), TRI, "positions must be a real numeric array"),
        (POS, np.array([[0, 1, 4]], np.int32), r"indices must be in \[0, 4\); triangle 0"),
        (POS, np.array([[0, 1, 2], [0, -1, 2]], np.int64), r"triangle 1 is \[0, -1, 2\]"),
        (POS, np.array([[0, 1, 2**32]], np.int64), "indices must be in"),
        (np.zeros((0, 3), np.float32), TRI, r"indices must be in \[0, 0\)"),
        (np.where(np.arange(12).reshape(4, 3) == 4, np.nan, POS), TRI, "non-finite values .*vertex 1"),
        (np.where(np.arange(12).reshape(4, 3) == 11, np.inf, POS), TRI, "non-finite values .*vertex 3"),
        (POS.astype(np.float64) * 1e39, TRI, "non-finite values"),  # overflows float32
    ],
)
def test_bad_input(positions, triangles, match) -> None:
    with pytest.raises(ValueError, match=match):
        build_bvh(positions, triangles)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"max_leaf_triangles": 0}, "max_leaf_triangles must be >= 1"),
        ({"bins": 1}, r"bins must be in \[2, 1024\]"),
        ({"bins": 4096}, r"bins must be in \[2, 1024\]"),
        ({"threads": -1}, "threads must be >= 0"),
        ({"threads": 1.5}, "threads must be an int"),
        ({"bins": True}, "bins must be an int"),
    ],
)
def test_bad_config(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        BVHConfig(**kwargs)


def test_bad_config_type() -> None:
    with pytest.raises(ValueError, match="config must be a BVHConfig"):
        build_bvh(POS, TRI, {"max_leaf_triangles": 2})  # type: ignore[arg-type]


def test_native_rejects_bad_indices_directly() -> None:
    # the extension re-checks the index range itself (defence in depth; never reads out of bounds)
    from nbvh.worker.bvh import _sah

    with pytest.raises(ValueError, match="vertex index outside"):
        _sah.build(POS, np.array([[0, 1, 9]], np.int32), 2, 32, 1)
    with pytest.raises(ValueError, match="no triangles"):
        _sah.build(POS, np.zeros((0, 3), np.int32), 2, 32, 1)
