"""The native runtime builds, passes its own tests, installs, and can be consumed from outside the source tree:
a C program through pkg-config, a C++ program through find_package(nbvh_runtime) and a C++ program using the
Embree adapter through find_package(nbvh_runtime COMPONENTS embree), all tracing rays through a bundle and agreeing
with the Python reference runtime."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle import write_bundle
from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import BundleManifest
from tests.support.bundles import tiny_model_header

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

EMBREE_PROGRAM = r"""
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <type_traits>
#include <embree3/rtcore.h>
#include <nbvh/embree_adapter.hpp>

// The bundle as Embree user geometry beside a triangle quad in the plane z = -0.25 (below the bundle's unit box);
// one line per ray: 0 miss / 1 bundle / 2 quad, t, unit Ng, albedo.
int main(int argc, char** argv) {
  if (argc != 3) return 2;
  try {
    std::unique_ptr<std::remove_pointer_t<RTCDevice>, void (*)(RTCDevice)> device(rtcNewDevice("threads=1"),
                                                                                  rtcReleaseDevice);
    std::unique_ptr<std::remove_pointer_t<RTCScene>, void (*)(RTCScene)> scene(rtcNewScene(device.get()),
                                                                               rtcReleaseScene);
    auto runtime = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(argv[1], nbvh::OpenOptions{1}));
    nbvh::embree::NeuralGeometry neural(device.get(), runtime);
    const unsigned neural_id = neural.attach(scene.get());
    RTCGeometry quad = rtcNewGeometry(device.get(), RTC_GEOMETRY_TYPE_TRIANGLE);
    auto* v = static_cast<float*>(rtcSetNewGeometryBuffer(quad, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                                          3 * sizeof(float), 4));
    const float corners[12] = {-2, -2, -0.25f, 3, -2, -0.25f, 3, 3, -0.25f, -2, 3, -0.25f};
    for (int i = 0; i < 12; ++i) v[i] = corners[i];
    auto* idx = static_cast<unsigned*>(rtcSetNewGeometryBuffer(quad, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                               3 * sizeof(unsigned), 2));
    const unsigned tris[6] = {0, 1, 2, 0, 2, 3};
    for (int i = 0; i < 6; ++i) idx[i] = tris[i];
    rtcCommitGeometry(quad);
    const unsigned quad_id = rtcAttachGeometry(scene.get(), quad);
    rtcReleaseGeometry(quad);
    rtcCommitScene(scene.get());
    std::ifstream in(argv[2]);
    float r[6];
    while (in >> r[0] >> r[1] >> r[2] >> r[3] >> r[4] >> r[5]) {
      RTCRayHit rh{};
      rh.ray.org_x = r[0], rh.ray.org_y = r[1], rh.ray.org_z = r[2];
      rh.ray.dir_x = r[3], rh.ray.dir_y = r[4], rh.ray.dir_z = r[5];
      rh.ray.tfar = INFINITY;
      rh.ray.mask = 0xffffffffu;
      rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
      nbvh::embree::HitAttributes attr;
      nbvh::embree::IntersectContext context(&attr);
      rtcIntersect1(scene.get(), context.embree(), &rh);
      const unsigned id = rh.hit.geomID;
      const int kind = id == neural_id ? 1 : id == quad_id ? 2 : 0;
      const float len = std::sqrt(rh.hit.Ng_x * rh.hit.Ng_x + rh.hit.Ng_y * rh.hit.Ng_y + rh.hit.Ng_z * rh.hit.Ng_z);
      const float s = len > 0 ? 1 / len : 0;
      std::printf("%d %.9g %.9g %.9g %.9g %.9g %.9g %.9g\n", kind, kind ? rh.ray.tfar : INFINITY, rh.hit.Ng_x * s,
                  rh.hit.Ng_y * s, rh.hit.Ng_z * s, attr.albedo[0], attr.albedo[1], attr.albedo[2]);
    }
    if (neural.failures()) return 1;
  } catch (const nbvh::Error& e) {
    std::cerr << nbvh::status_name(e.status()) << ": " << e.what() << "\n";
    return 1;
  }
  return 0;
}
"""

EMBREE_CMAKE = """
cmake_minimum_required(VERSION 3.16)
project(embree_consumer CXX)
find_package(nbvh_runtime 0.1 REQUIRED COMPONENTS embree)
add_executable(trace_embree main.cpp)
target_link_libraries(trace_embree PRIVATE nbvh::embree)
"""


def run(cmd, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def make_bundle(path: Path) -> None:
    """A small bundle (random weights, a two-level tree) with the real ONNX graph, so the reference can trace it."""
    from nbvh.worker.engine.export_onnx import build_graph

    header = tiny_model_header(mlp_hidden_layers=2, node_count=7)
    nodes = np.zeros(7, fmt.NODE_DTYPE)
    boxes = [
        ((0, 0, 0), (1, 1, 1)),
        ((0, 0, 0), (0.5, 1, 1)),
        ((0.5, 0, 0), (1, 1, 1)),
        ((0, 0, 0), (0.5, 0.5, 1)),
        ((0, 0.5, 0), (0.5, 1, 1)),
        ((0.5, 0, 0), (1, 1, 0.5)),
        ((0.5, 0, 0.5), (1, 1, 1)),
    ]
    for i, (lo, hi) in enumerate(boxes):
        nodes[i]["bmin"], nodes[i]["bmax"] = lo, hi
    nodes["child"] = [1, 3, 5, 0, 0, 0, 0]
    rng = np.random.default_rng(3)
    tensors = [rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16) for t in header.tensors]
    write_bundle(
        path, BundleManifest(producer="nbvh tests"), header, nodes, tensors, build_graph(header).SerializeToString()
    )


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
    proc = subprocess.run(
        [exe, broken, rays],
        capture_output=True,
        text=True,
        env=dict(os.environ, LD_LIBRARY_PATH=str(libdir)),
        timeout=60,
    )
    assert proc.returncode == 1 and "not_a_bundle: bad magic" in proc.stderr


def test_cpp_program_through_find_package(installed, scene, tmp_path, cmake):
    project = tmp_path / "consumer"
    project.mkdir()
    (project / "main.cpp").write_text(CPP_PROGRAM)
    (project / "CMakeLists.txt").write_text(CPP_CMAKE)
    build = tmp_path / "consumer-build"
    run(
        [cmake, "-S", project, "-B", build, "-DCMAKE_BUILD_TYPE=Release", f"-DCMAKE_PREFIX_PATH={installed}"],
        timeout=300,
    )
    run([cmake, "--build", build, "-j2"], timeout=600)
    bundle, rays, expected = scene
    for name in ("trace_shared", "trace_static"):
        check(run([build / name, bundle, rays], timeout=60).stdout, expected)


def test_embree_adapter_through_find_package(installed, scene, tmp_path, cmake):
    """The adapter is the package's `embree` component (nbvh::embree): a program that puts the bundle next to a
    triangle quad in one Embree scene gets the bundle's own answers where it is closer and the quad's elsewhere."""
    if not any(installed.rglob("libnbvh_embree.a")):
        pytest.skip("the package was built without Embree (apt-get install libembree-dev)")
    libdir = next(p.parent for p in installed.rglob("libnbvh_embree.a"))
    assert (installed / "include" / "nbvh" / "embree_adapter.hpp").is_file()
    assert (libdir / "cmake" / "nbvh_runtime" / "nbvh_runtimeEmbreeTargets.cmake").is_file()
    project = tmp_path / "embree-consumer"
    project.mkdir()
    (project / "main.cpp").write_text(EMBREE_PROGRAM)
    (project / "CMakeLists.txt").write_text(EMBREE_CMAKE)
    build = tmp_path / "embree-consumer-build"
    run(
        [cmake, "-S", project, "-B", build, "-DCMAKE_BUILD_TYPE=Release", f"-DCMAKE_PREFIX_PATH={installed}"],
        timeout=300,
    )
    run([cmake, "--build", build, "-j2"], timeout=600)
    bundle, rays, expected = scene
    got = parse(run([build / "trace_embree", bundle, rays], timeout=60).stdout)
    o, d = np.loadtxt(rays, dtype=np.float32)[:, :3], np.loadtxt(rays, dtype=np.float32)[:, 3:]
    # The quad z = -0.25, x and y in [-2, 3], in float64 (Embree's float32 answer agrees to ~1e-6).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_quad = (-0.25 - o[:, 2].astype(np.float64)) / d[:, 2]
    p = o + t_quad[:, None] * d
    on_quad = (t_quad >= 0) & np.all((p[:, :2] >= -2) & (p[:, :2] <= 3), axis=1)
    t_quad = np.where(on_quad, t_quad, np.inf)
    t_neural = np.where(expected.hit, expected.t, np.inf)
    kind = np.where(t_neural < t_quad, 1, np.where(on_quad, 2, 0))
    assert (kind == 1).any() and (kind == 2).any() and (kind == 0).any()
    np.testing.assert_array_equal(got[:, 0], kind)
    neural, quad = kind == 1, kind == 2
    np.testing.assert_allclose(got[neural, 1], expected.t[neural], rtol=1e-5, atol=1e-6)
    unit = expected.normal[neural] / np.linalg.norm(expected.normal[neural], axis=1, keepdims=True)
    np.testing.assert_allclose(got[neural, 2:5], unit, atol=1e-4)
    np.testing.assert_allclose(got[neural, 5:8], expected.albedo[neural], atol=1e-6)
    np.testing.assert_allclose(got[quad, 1], t_quad[quad], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.abs(got[quad, 4]), 1.0, atol=1e-6)
