"""Parity of the native runtime (client/runtime) with the Python reference runtime.

Trains three tiny bundles on procedural meshes (one with two levels of detail), writes parity vectors — rays with
the reference's closest-hit / any-hit answers and chords with its raw network outputs, format in docs/runtime.md —
and runs the C++ parity tool on them. The tool reports agreement per bundle; the thresholds are asserted here too.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nbvh.client.bundle import BundleError, read_bundle, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import BundleManifest
from tests.support.bundles import tiny_model_header

pytestmark = pytest.mark.slow

FORMAT = "nbvh-runtime-parity"
RAYS = 3000
SEGMENTS = 2000


def _meshes(folder: Path) -> dict[str, tuple[Path, dict]]:
    sphere = trimesh.creation.icosphere(3)
    shapes = trimesh.util.concatenate(
        [trimesh.creation.icosphere(2), trimesh.creation.box((0.8, 0.8, 0.8)).apply_translation((1.6, 0.0, 0.0))]
    )
    capsule = trimesh.creation.capsule(height=1.5, radius=0.4)
    torus = trimesh.creation.torus(1.0, 0.35)
    out = {}
    for name, mesh, overrides in (
        ("sphere", sphere, {}),
        ("shapes", shapes, {"lods": 2}),
        ("capsule", capsule, {"points": 4, "point_normals": True}),
        ("torus_int8", torus, {"int8": True, "point_normals": True}),
    ):
        path = folder / f"{name}.ply"
        mesh.export(path)
        out[name] = (path, overrides)
    return out


def _train(asset: Path, out: Path, overrides: dict) -> None:
    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.pipeline import compress_asset

    config = preset("tiny")
    config.train.steps = 100
    config.train.threads = 2
    if "lods" in overrides:
        config.cut.lods = overrides["lods"]
    if "points" in overrides:
        config.model.points_per_segment = overrides["points"]
    # Format 1.2, explicitly (the tiny preset is fp16 with chord normals): int8 grid and layers with their scales,
    # and the normal from the point MLP at the hit point.
    config.model.grid_precision = config.model.mlp_precision = "int8" if overrides.get("int8") else "fp16"
    config.model.point_normals = bool(overrides.get("point_normals"))
    compress_asset(asset, out, config)


def _rays(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, lod_count: int, n: int):
    """Camera-like rays from outside, rays starting inside the asset box (the reversed-chord path), non-unit and
    axis-parallel directions, clipped intervals, random LoDs and a few invalid rays."""
    centre, extent = (lo + hi) / 2, (hi - lo)
    radius = float(np.linalg.norm(extent))
    o = np.empty((n, 3))
    k = n // 2
    v = rng.normal(size=(k, 3))
    o[:k] = centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    o[k:] = rng.uniform(lo, hi, (n - k, 3))
    target = rng.uniform(lo + 0.2 * extent, hi - 0.2 * extent, (n, 3))
    d = target - o
    d[k:] = rng.normal(size=(n - k, 3))
    d *= rng.uniform(0.25, 4.0, (n, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    axis = rng.random(n) < 0.05
    d[axis, rng.integers(0, 3, axis.sum())] = 0.0
    tmin = np.where(rng.random(n) < 0.2, rng.uniform(0, 0.3, n) * radius, 0.0)
    tmax = np.where(rng.random(n) < 0.2, tmin + rng.uniform(0.2, 2.0, n) * radius, np.inf)
    lods = rng.integers(0, lod_count, n)
    o[:4] = [np.nan, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]
    d[1] = 0.0
    d[2] = [np.inf, 0, 0]
    tmin[3] = np.nan
    return (
        o.astype(np.float32),
        d.astype(np.float32),
        tmin.astype(np.float32),
        tmax.astype(np.float32),
        lods.astype(np.int32),
    )


def _write(folder: Path, name: str, arrays: dict[str, np.ndarray]) -> dict:
    index = {}
    (folder / name).mkdir(exist_ok=True)
    for key, array in arrays.items():
        dtype = {np.dtype(np.float32): "<f4", np.dtype(np.int32): "<i4", np.dtype(np.uint8): "u1"}[array.dtype]
        file = f"{name}/{key}.bin"
        np.ascontiguousarray(array, dtype).tofile(folder / file)
        index[key] = {"file": file, "dtype": str(array.dtype), "shape": list(array.shape)}
    return index


def write_vectors(folder: Path, bundle_path: Path, name: str, seed: int) -> dict:
    bundle = read_bundle(bundle_path)
    # The reference is the onnxruntime path: "auto" would pick the native library under test when it is built.
    runtime = NeuralBVH(bundle, threads=2, backend="onnxruntime")
    rng = np.random.default_rng(seed)
    root = bundle.nodes[0]
    lo, hi = np.asarray(root["bmin"], np.float64), np.asarray(root["bmax"], np.float64)
    o, d, tmin, tmax, lods = _rays(rng, lo, hi, runtime.lod_count, RAYS)
    # The reference sees exactly the float32 values written to the vectors.
    result = runtime.closest_hit(o, d, tmin, tmax, lod=lods)
    occluded = runtime.occluded(o, d, tmin, tmax, lod=lods)
    nlo, nhi = bundle.model.norm_min.astype(np.float64), bundle.model.norm_max.astype(np.float64)
    pad = 0.1 * (nhi - nlo)
    entry = rng.uniform(nlo - pad, nhi + pad, (SEGMENTS, 3)).astype(np.float32)
    exit_ = rng.uniform(nlo - pad, nhi + pad, (SEGMENTS, 3)).astype(np.float32)
    seg = runtime.segment_query(entry, exit_)
    arrays = {
        "origins": o,
        "directions": d,
        "tmin": tmin,
        "tmax": tmax,
        "lods": lods,
        "hit": result.hit.astype(np.uint8),
        "t": result.t.astype(np.float32),
        "normal": result.normal.astype(np.float32),
        "albedo": result.albedo.astype(np.float32),
        "occluded": occluded.astype(np.uint8),
        "seg_entry": entry,
        "seg_exit": exit_,
        "seg_visibility": seg["visibility"].astype(np.float32),
        "seg_depth": seg["depth"].astype(np.float32),
        "seg_normal": seg["normal"].astype(np.float32),
        "seg_albedo": seg["albedo"].astype(np.float32),
    }
    return {
        "name": name,
        "bundle": bundle_path.name,
        "rays": RAYS,
        "segments": SEGMENTS,
        "lod_count": int(runtime.lod_count),
        "arrays": _write(folder, name, arrays),
        "reference_hits": int(result.hit.sum()),
    }


@pytest.fixture(scope="module")
def vectors(tmp_path_factory, parity_exe) -> Path:
    folder = tmp_path_factory.mktemp("parity")
    cases = []
    for seed, (name, (asset, overrides)) in enumerate(_meshes(folder).items()):
        bundle_path = folder / f"{name}.nbvh"
        _train(asset, bundle_path, overrides)
        cases.append(write_vectors(folder, bundle_path, name, seed))
    (folder / "index.json").write_text(json.dumps({"format": FORMAT, "version": 1, "cases": cases}, indent=1))
    return folder


@pytest.mark.parametrize("isa", ["portable", "avx2", "avx512"])
def test_native_runtime_matches_the_python_reference(vectors, parity_exe, isa):
    """Every kernel path of the runtime, forced by $NBVH_RUNTIME_ISA (a cap: on a CPU without AVX-512 the avx512 run
    takes the AVX2 kernels, without AVX2 the portable ones)."""
    env = {**os.environ, "NBVH_RUNTIME_ISA": isa}
    proc = subprocess.run([str(parity_exe), str(vectors)], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode in (0, 1), f"parity tool failed ({proc.returncode}): {proc.stderr}"
    report = json.loads(proc.stdout)
    index = json.loads((vectors / "index.json").read_text())
    assert [c["name"] for c in report["cases"]] == [c["name"] for c in index["cases"]]
    assert any(c["lod_count"] == 2 for c in index["cases"])
    for case in report["cases"]:
        summary = {
            k: case[k]
            for k in (
                "name",
                "kernels",
                "hit_agreement",
                "t_agreement",
                "t_max_abs_error",
                "normal_max_error",
                "albedo_max_error",
                "segment_visibility_max_error",
                "failures",
            )
        }
        print(json.dumps(summary))
        assert case["hit_agreement"] >= 0.999, summary
        assert case["occluded_agreement"] >= 0.999, summary
        assert case["t_agreement"] >= 0.999, summary
        assert case["normal_max_error"] <= 2e-2 and case["albedo_max_error"] <= 2e-3, summary
        assert case["segment_visibility_max_error"] <= 1e-3 and case["segment_depth_max_error"] <= 1e-3, summary
        assert case["segment_albedo_max_error"] <= 1e-3 and case["segment_normal_max_error"] <= 2e-2, summary
        assert case["threads_identical"], summary
        assert case["hits_reference"] > 0.05 * case["rays"], summary
        assert case["pass"], summary
    assert report["pass"] and proc.returncode == 0


def test_parity_tool_rejects_a_bad_index(tmp_path, parity_exe):
    (tmp_path / "index.json").write_text(json.dumps({"format": "something else", "version": 1, "cases": []}))
    proc = subprocess.run([str(parity_exe), str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "nbvh-runtime-parity" in proc.stderr
    proc = subprocess.run([str(parity_exe)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "usage" in proc.stderr


# --- reader parity: the status code of every damaged file --------------------------------------------------------


def _small_bundle(path: Path, precision: str = "fp16") -> None:
    dtype = {"fp16": fmt.DTYPE_FP16, "int8": fmt.DTYPE_INT8}[precision]
    header = tiny_model_header(mlp_hidden_layers=2, lod_count=2, grid_dtype=dtype, mlp_dtype=dtype)
    nodes = np.zeros(5, fmt.NODE_DTYPE)
    for i, (lo, hi) in enumerate(
        [
            ((0, 0, 0), (1, 1, 1)),
            ((0, 0, 0), (0.5, 1, 1)),
            ((0.5, 0, 0), (1, 1, 1)),
            ((0.5, 0, 0), (1, 0.5, 1)),
            ((0.5, 0.5, 0), (1, 1, 1)),
        ]
    ):
        nodes[i]["bmin"], nodes[i]["bmax"] = lo, hi
    nodes["child"], nodes["lod"] = [1, 0, 3, 0, 0], [0, 0, 0, 1, 1]
    rng = np.random.default_rng(0)
    tensors = [
        rng.integers(-127, 128, (t.rows, t.cols)).astype(np.int8)
        if t.dtype == fmt.DTYPE_INT8
        else rng.uniform(0.01, 1, (t.rows, t.cols)).astype(np.float32)
        if t.dtype == fmt.DTYPE_FP32
        else rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16)
        for t in header.tensors
    ]
    write_bundle(path, BundleManifest(producer="reader parity"), header, nodes, tensors, b"opaque onnx bytes")


def _fix_crcs(data: bytearray) -> None:
    count, table = struct.unpack_from("<II", data, 24)
    for i in range(min(count, 64)):
        e = table + 32 * i
        if e + 32 > len(data):
            break
        off, size = struct.unpack_from("<QQ", data, e + 8)
        if off + size <= len(data):
            struct.pack_into("<I", data, e + 24, zlib.crc32(bytes(data[off : off + size])))
    data[36:40] = b"\0\0\0\0"
    data[36:40] = zlib.crc32(bytes(data[:64])).to_bytes(4, "little")


def _sections(data: bytes) -> dict[bytes, tuple[int, int]]:
    count, table = struct.unpack_from("<II", data, 24)
    out = {}
    for i in range(count):
        tag, _f, off, size, _c, _r = fmt.SECTION_ENTRY.unpack_from(data, table + 32 * i)
        out[tag] = (off, size)
    return out


def damaged_variants(base: bytes, rng: np.random.Generator):
    """Truncations, random byte damage, and field values with checksums fixed (so the structural and value checks
    decide). MANI is never edited with a fixed checksum: the native reader does not parse it (docs/runtime.md)."""
    sections = _sections(base)
    for n in range(0, len(base), 37):
        yield base[:n]
    for _ in range(300):
        data = bytearray(base)
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] ^= int(rng.integers(1, 256))
        yield bytes(data)
    values = [0, 1, 2, 3, 5, 8, 16, 64, 0xFFFFFFFF, 0x7FC00000, 0x3F800000, 0xBF800000, 0x40800000]
    for _ in range(600):
        data = bytearray(base)
        where = rng.choice(["header", "table", b"MODL", b"NODE", b"WGHT"], p=[0.1, 0.15, 0.45, 0.25, 0.05])
        if where == "header":
            at = 4 * int(rng.integers(2, 10))
        elif where == "table":
            at = 64 + 4 * int(rng.integers(0, 40))
        else:
            off, size = sections[where.encode() if isinstance(where, str) else where]
            at = off + 4 * int(rng.integers(0, size // 4))
        value = values[int(rng.integers(len(values)))] if rng.random() < 0.8 else int(rng.integers(0, 2**32))
        struct.pack_into("<I", data, at, value)
        _fix_crcs(data)
        yield bytes(data)


def _reference_code(path: Path) -> str:
    try:
        read_bundle(path)
        return "ok"
    except BundleError as exc:
        return exc.code


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_reader_status_codes_match_the_python_reader(tmp_path, parity_exe, precision):
    base_path = tmp_path / "base.nbvh"
    _small_bundle(base_path, precision)
    base = base_path.read_bytes()
    (tmp_path / "reader").mkdir()
    files, codes = [], {}
    for i, data in enumerate(damaged_variants(base, np.random.default_rng(11))):
        name = f"reader/{i:04d}.nbvh"
        (tmp_path / name).write_bytes(data)
        code = _reference_code(tmp_path / name)  # anything but a BundleError fails the test: a reference bug
        files.append({"file": name, "code": code})
        codes[code] = codes.get(code, 0) + 1
    assert len(codes) >= 4 and codes.get("ok", 0) > 0, codes
    index = {"format": FORMAT, "version": 1, "cases": [{"name": "reader", "kind": "reader", "files": files}]}
    (tmp_path / "index.json").write_text(json.dumps(index))
    proc = subprocess.run([str(parity_exe), str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode in (0, 1), proc.stderr
    case = json.loads(proc.stdout)["cases"][0]
    print(json.dumps({"codes": codes, "agreement": case["code_agreement"]}))
    assert case["code_agreement"] == 1.0, case["mismatches"]
    assert proc.returncode == 0
