"""The native runtime builds, passes its own tests, installs, and can be consumed from outside the source tree:
a C program through pkg-config and a C++ program through find_package(nbvh_runtime), both tracing rays through a
bundle and agreeing with the Python reference runtime."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from nbvh.client.bundle import ModelHeader, weight_layout, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import BundleManifest

pytestmark = pytest.mark.slow

C_PROGRAM = r"""
#include <stdio.h>
#include <nbvh/nbvh.h>

int main(int argc, char** argv) {
  if (argc != 3) { fprintf(stderr, "usage: %s bundle rays.txt\n", argv[0]); return 2; }
  nbvh_open_options options = nbvh_default_open_options();
  options.threads = 2;
  nbvh_bundle* bundle = NULL;
  nbvh_status status = nbvh_open(argv[1], &options, &bundle);
  if (status != NBVH_OK) {
    fprintf(stderr, "%s: %s\n", nbvh_status_string(status), nbvh_last_error_message());
    return 1;
  }
  FILE* rays = fopen(argv[2], "r");
  float o[3], d[3];
  while (rays && fscanf(rays, "%f %f %f %f %f %f", &o[0], &o[1], &o[2], &d[0], &d[1], &d[2]) == 6) {
    nbvh_hit hit;
    if (nbvh_closest_hit(bundle, o, d, NULL, NULL, NULL, 1, &hit) != NBVH_OK) return 1;
    printf("%u %.9g %.9g %.9g %.9g\n", hit.hit, hit.t, hit.normal[0], hit.normal[1], hit.normal[2]);
  }
  if (rays) fclose(rays);
  nbvh_close(bundle);
  return 0;
}
"""

CPP_PROGRAM = r"""
#include <cstdio>
#include <fstream>
#include <iostream>
#include <vector>
#include <nbvh/runtime.hpp>

int main(int argc, char** argv) {
  if (argc != 3) return 2;
  try {
    auto runtime = nbvh::Runtime::open(argv[1], nbvh::OpenOptions{2});
    std::ifstream in(argv[2]);
    std::vector<float> o, d;
    float v[6];
    while (in >> v[0] >> v[1] >> v[2] >> v[3] >> v[4] >> v[5]) {
      o.insert(o.end(), v, v + 3);
      d.insert(d.end(), v + 3, v + 6);
    }
    nbvh::Rays rays;
    rays.origins = o.data();
    rays.directions = d.data();
    rays.count = o.size() / 3;
    std::vector<nbvh_hit> hits(rays.count);
    runtime->closest_hit(rays, hits.data());
    for (const nbvh_hit& h : hits)
      std::printf("%u %.9g %.9g %.9g %.9g\n", h.hit, h.t, h.normal[0], h.normal[1], h.normal[2]);
  } catch (const nbvh::Error& e) {
    std::cerr << nbvh::status_name(e.status()) << ": " << e.what() << "\n";
    return 1;
  }
  return 0;
}
"""

CPP_CMAKE = """
cmake_minimum_required(VERSION 3.16)
project(consumer CXX)
find_package(nbvh_runtime 0.1 REQUIRED)
add_executable(trace_shared main.cpp)
target_link_libraries(trace_shared PRIVATE nbvh::runtime)
add_executable(trace_static main.cpp)
target_link_libraries(trace_static PRIVATE nbvh::runtime_static)
"""


def run(cmd, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def make_bundle(path: Path) -> None:
    """A small bundle (random weights, a two-level tree) with the real ONNX graph, so the reference can trace it."""
    from nbvh.worker.engine.export_onnx import build_graph
    header = ModelHeader(levels=2, features_per_level=2, log2_table_size=6, base_resolution=4, per_level_scale=2.0,
                         points_per_segment=3, mlp_width=8, mlp_hidden_layers=2, output_count=8, lod_count=1,
                         node_count=7, norm_min=np.full(3, -0.1, np.float32), norm_max=np.full(3, 1.1, np.float32),
                         depth_epsilon=0.01, normal_scale=10.0, self_hit_guard=0.2)
    header.tensors, _ = weight_layout(header.expected_tensor_shapes())
    nodes = np.zeros(7, fmt.NODE_DTYPE)
    boxes = [((0, 0, 0), (1, 1, 1)), ((0, 0, 0), (0.5, 1, 1)), ((0.5, 0, 0), (1, 1, 1)),
             ((0, 0, 0), (0.5, 0.5, 1)), ((0, 0.5, 0), (0.5, 1, 1)), ((0.5, 0, 0), (1, 1, 0.5)),
             ((0.5, 0, 0.5), (1, 1, 1))]
    for i, (lo, hi) in enumerate(boxes):
        nodes[i]["bmin"], nodes[i]["bmax"] = lo, hi
    nodes["child"] = [1, 3, 5, 0, 0, 0, 0]
    rng = np.random.default_rng(3)
    tensors = [rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16) for t in header.tensors]
    write_bundle(path, BundleManifest(producer="nbvh tests"), header, nodes, tensors,
                 build_graph(header).SerializeToString())


def parse(output: str) -> np.ndarray:
    return np.array([[float(x) for x in line.split()] for line in output.strip().splitlines()])


@pytest.fixture(scope="module")
def installed(tmp_path_factory, cmake, runtime_source) -> Path:
    root = tmp_path_factory.mktemp("cmake")
    build, prefix = root / "build", root / "prefix"
    run([cmake, "-S", runtime_source, "-B", build, "-DCMAKE_BUILD_TYPE=Release"], timeout=300)
    run([cmake, "--build", build, "-j2"], timeout=1800)
    ctest = Path(cmake).with_name("ctest")
    proc = run([ctest if ctest.exists() else "ctest", "--test-dir", build, "--output-on-failure"], timeout=900)
    assert "100% tests passed" in proc.stdout
    run([cmake, "--install", build, "--prefix", prefix], timeout=300)
    return prefix


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    bundle = folder / "small.nbvh"
    make_bundle(bundle)
    rng = np.random.default_rng(1)
    o = np.concatenate([rng.uniform(-0.5, 1.5, (24, 3)), rng.uniform(0.1, 0.9, (8, 3))]).astype(np.float32)
    d = (rng.uniform(0.2, 0.8, (32, 3)) - o).astype(np.float32)
    d[24:] = rng.normal(size=(8, 3))
    rays = folder / "rays.txt"
    rays.write_text("".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in np.hstack([o, d])))
    o, d = np.loadtxt(rays, dtype=np.float32)[:, :3], np.loadtxt(rays, dtype=np.float32)[:, 3:]
    expected = NeuralBVH(bundle, threads=1).closest_hit(o, d)
    assert expected.hit.any() and not expected.hit.all()
    return bundle, rays, expected


def check(output: str, expected) -> None:
    got = parse(output)
    assert len(got) == len(expected.hit)
    np.testing.assert_array_equal(got[:, 0].astype(bool), expected.hit)
    hit = expected.hit
    np.testing.assert_allclose(got[hit, 1], expected.t[hit], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[hit, 2:5], expected.normal[hit], atol=1e-4)
    assert np.isinf(got[~hit, 1]).all()


def test_install_layout(installed):
    libdir = next(p.parent for p in installed.rglob("libnbvh_runtime.a"))
    assert (installed / "include" / "nbvh" / "nbvh.h").is_file()
    assert (installed / "include" / "nbvh" / "runtime.hpp").is_file()
    assert any(libdir.glob("libnbvh_runtime.so*"))
    assert (libdir / "cmake" / "nbvh_runtime" / "nbvh_runtimeConfig.cmake").is_file()
    assert (libdir / "pkgconfig" / "nbvh_runtime.pc").is_file()


def test_c_program_through_pkg_config(installed, scene, tmp_path):
    cc, pkg_config = shutil.which("cc") or shutil.which("gcc"), shutil.which("pkg-config")
    if cc is None or pkg_config is None:
        pytest.skip("a C compiler and pkg-config are needed")
    libdir = next(p.parent for p in installed.rglob("libnbvh_runtime.a"))
    env = dict(os.environ, PKG_CONFIG_PATH=str(libdir / "pkgconfig"))
    flags = run([pkg_config, "--cflags", "--libs", "nbvh_runtime"], env=env).stdout.split()
    source = tmp_path / "main.c"
    source.write_text(C_PROGRAM)
    exe = tmp_path / "trace_c"
    run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", source, "-o", exe, *flags], timeout=120)
    bundle, rays, expected = scene
    out = run([exe, bundle, rays], env=dict(os.environ, LD_LIBRARY_PATH=str(libdir)), timeout=60).stdout
    check(out, expected)
    # A damaged bundle: the status name and message come back through the C API.
    broken = tmp_path / "broken.nbvh"
    data = bytearray(bundle.read_bytes())
    data[0] = 0
    broken.write_bytes(bytes(data))
    proc = subprocess.run([exe, broken, rays], capture_output=True, text=True,
                          env=dict(os.environ, LD_LIBRARY_PATH=str(libdir)), timeout=60)
    assert proc.returncode == 1 and "not_a_bundle: bad magic" in proc.stderr


def test_cpp_program_through_find_package(installed, scene, tmp_path, cmake):
    project = tmp_path / "consumer"
    project.mkdir()
    (project / "main.cpp").write_text(CPP_PROGRAM)
    (project / "CMakeLists.txt").write_text(CPP_CMAKE)
    build = tmp_path / "consumer-build"
    run([cmake, "-S", project, "-B", build, "-DCMAKE_BUILD_TYPE=Release", f"-DCMAKE_PREFIX_PATH={installed}"],
        timeout=300)
    run([cmake, "--build", build, "-j2"], timeout=600)
    bundle, rays, expected = scene
    for name in ("trace_shared", "trace_static"):
        check(run([build / name, bundle, rays], timeout=60).stdout, expected)
