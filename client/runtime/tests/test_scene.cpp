// Scene packages through the C API: the scene query against tracing every instance alone (the per-instance
// reference), triangle prototypes through the caller's tracer, and the manifest checks of proto/scene.py.
#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <vector>

#include "bundle_builder.hpp"
#include "nbvh/nbvh.h"
#include "nbvh/scene.hpp"

namespace nbvh::test {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;
constexpr float kInf = std::numeric_limits<float>::infinity();

// A trained bundle when ctest is given one ($NBVH_TEST_BUNDLE), else the builder's random network.
std::vector<std::uint8_t> test_bundle() {
  const char* env = std::getenv("NBVH_TEST_BUNDLE");
  if (env && *env && fs::is_regular_file(env)) {
    std::ifstream in(env, std::ios::binary);
    return std::vector<std::uint8_t>(std::istreambuf_iterator<char>(in), {});
  }
  return small_bundle(3);
}

std::array<double, 16> similarity(std::mt19937& rng, double scale, bool mirror, const std::array<double, 3>& shift) {
  std::normal_distribution<double> g;
  double q[4] = {g(rng), g(rng), g(rng), g(rng)};
  const double n = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  for (double& v : q) v /= n;
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  const double r[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - w * z),     2 * (x * z + w * y),
                       2 * (x * y + w * z),     1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                       2 * (x * z - w * y),     2 * (y * z + w * x),     1 - 2 * (x * x + y * y)};
  std::array<double, 16> m{};
  for (int row = 0; row < 3; ++row) {
    for (int col = 0; col < 3; ++col)
      m[std::size_t(4 * row + col)] = scale * r[3 * row + col] * (mirror && col == 0 ? -1 : 1);
    m[std::size_t(4 * row + 3)] = shift[std::size_t(row)];
  }
  m[15] = 1;
  return m;
}

json bounds_json(const float* lo, const float* hi) {
  return {{"min", {{"x", lo[0]}, {"y", lo[1]}, {"z", lo[2]}}}, {"max", {{"x", hi[0]}, {"y", hi[1]}, {"z", hi[2]}}}};
}

// A package folder: the bundle as prototype 0, optionally a "triangle" prototype 1 (a unit sphere the tests trace
// themselves), instances as given.
struct Package {
  std::string root;
  json manifest;
  nbvh_bundle_info bundle{};

  explicit Package(bool with_triangles) {
    root = temp_dir();
    fs::create_directories(root + "/bundles");
    fs::create_directories(root + "/meshes");
    const auto bytes = test_bundle();
    std::ofstream(root + "/bundles/p000.nbvh", std::ios::binary)
        .write(reinterpret_cast<const char*>(bytes.data()), std::streamsize(bytes.size()));
    auto rt = Runtime(Bundle::decode(bytes.data(), bytes.size()));
    bundle = rt.info();
    manifest = {{"schema", "nbvh.v1.SceneManifest"}, {"package_version", "1.0"}, {"scene_mode", "per-prototype"}};
    manifest["prototypes"].push_back({{"name", "/thing"},
                                      {"representation", "PROTOTYPE_REPRESENTATION_NEURAL"},
                                      {"file", "bundles/p000.nbvh"},
                                      {"lod_count", bundle.lod_count},
                                      {"bounds", bounds_json(bundle.bounds_min, bundle.bounds_max)},
                                      {"found_by", {"content_hash"}}});
    if (with_triangles) {
      std::ofstream(root + "/meshes/p001.glb") << "glTF";
      const float lo[3] = {-1, -1, -1}, hi[3] = {1, 1, 1};
      manifest["prototypes"].push_back({{"name", "/sphere"},
                                        {"representation", "PROTOTYPE_REPRESENTATION_TRIANGLES"},
                                        {"file", "meshes/p001.glb"},
                                        {"bounds", bounds_json(lo, hi)}});
    }
    manifest["instances"] = json::array();
  }
  ~Package() {
    std::error_code ec;
    fs::remove_all(root, ec);
  }
  Package(const Package&) = delete;
  Package& operator=(const Package&) = delete;
  void add(std::uint32_t prototype, const std::array<double, 16>& m, int lod = -1) {
    json inst = {
        {"prototype", prototype}, {"transform", m}, {"path", "/i" + std::to_string(manifest["instances"].size())}};
    if (lod >= 0) inst["lod"] = lod;
    manifest["instances"].push_back(inst);
  }
  void write(const std::string& text) const { std::ofstream(root + "/scene.nbvh.json") << text; }
  void write() const { write(manifest.dump()); }
  nbvh_scene* open() const {
    write();
    nbvh_scene* s = nullptr;
    nbvh_scene_options o = nbvh_default_scene_options();
    o.bundle.threads = 2;
    EXPECT_EQ(nbvh_scene_open(root.c_str(), &o, &s), NBVH_OK) << nbvh_last_error_message();
    return s;
  }
};

struct SceneRays {
  std::vector<float> o, d;
  std::size_t n = 0;
};

SceneRays rays_at(const float* lo, const float* hi, std::size_t n, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> g;
  std::uniform_real_distribution<float> u(0, 1);
  SceneRays r;
  r.n = n;
  float centre[3], radius = 0;
  for (int k = 0; k < 3; ++k) {
    centre[k] = 0.5f * (lo[k] + hi[k]);
    radius += (hi[k] - lo[k]) * (hi[k] - lo[k]);
  }
  radius = std::sqrt(radius);
  for (std::size_t i = 0; i < n; ++i) {
    float v[3] = {g(rng), g(rng), g(rng)};
    const float len = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    for (int k = 0; k < 3; ++k) {
      const float origin = centre[k] + 1.5f * radius * v[k] / len;
      const float target = lo[k] + u(rng) * (hi[k] - lo[k]);
      r.o.push_back(origin);
      r.d.push_back(target - origin);  // unnormalised: t in units of it
    }
  }
  return r;
}

// The rays in instance k's frame, exactly as the scene computes them.
void to_instance(const nbvh_scene_instance_info& inst, const SceneRays& r, std::vector<float>& lo,
                 std::vector<float>& ld) {
  lo.resize(3 * r.n);
  ld.resize(3 * r.n);
  const double* m = inst.inverse;
  for (std::size_t i = 0; i < r.n; ++i) {
    const double o[3] = {r.o[3 * i], r.o[3 * i + 1], r.o[3 * i + 2]};
    const double d[3] = {r.d[3 * i], r.d[3 * i + 1], r.d[3 * i + 2]};
    for (int row = 0; row < 3; ++row) {
      const double* a = m + 4 * row;
      lo[3 * i + std::size_t(row)] = float(((a[0] * o[0] + a[1] * o[1]) + a[2] * o[2]) + a[3]);
      ld[3 * i + std::size_t(row)] = float((a[0] * d[0] + a[1] * d[1]) + a[2] * d[2]);
    }
  }
}

TEST(Scene, EqualsThePerInstanceReference) {
  Package pkg(false);
  std::mt19937 rng(7);
  const float* lo = pkg.bundle.bounds_min;
  const float* hi = pkg.bundle.bounds_max;
  const double diag = std::sqrt(double((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) +
                                       (hi[2] - lo[2]) * (hi[2] - lo[2])));
  std::uniform_real_distribution<double> u(-1.5 * diag, 1.5 * diag);
  for (int k = 0; k < 24; ++k)  // overlapping copies, one mirrored, one at the coarsest LoD
    pkg.add(0, similarity(rng, 0.5 + 0.1 * k, k == 3, {u(rng), u(rng), u(rng)}), k == 5 ? 0 : -1);
  nbvh_scene* scene = pkg.open();
  ASSERT_NE(scene, nullptr);
  nbvh_scene_properties info{};
  ASSERT_EQ(nbvh_scene_info(scene, &info), NBVH_OK);
  EXPECT_EQ(info.instance_count, 24u);
  EXPECT_EQ(info.neural_prototypes, 1u);
  EXPECT_GT(info.tlas_nodes, 1u);

  const SceneRays r = rays_at(info.bounds_min, info.bounds_max, 3000, 1);
  std::vector<nbvh_scene_hit> got(r.n);
  ASSERT_EQ(nbvh_scene_closest_hit(scene, r.o.data(), r.d.data(), nullptr, nullptr, r.n, got.data()), NBVH_OK)
      << nbvh_last_error_message();

  nbvh_bundle* b = nullptr;
  ASSERT_EQ(nbvh_open((pkg.root + "/bundles/p000.nbvh").c_str(), nullptr, &b), NBVH_OK);
  std::vector<float> best(r.n, kInf);
  std::vector<std::uint32_t> who(r.n, UINT32_MAX);
  std::vector<float> lo_r, ld_r;
  std::vector<nbvh_hit> h(r.n);
  for (std::uint32_t k = 0; k < info.instance_count; ++k) {
    nbvh_scene_instance_info inst{};
    ASSERT_EQ(nbvh_scene_instance(scene, k, &inst), NBVH_OK);
    to_instance(inst, r, lo_r, ld_r);
    std::vector<std::int32_t> lods(r.n, inst.lod);
    ASSERT_EQ(nbvh_closest_hit(b, lo_r.data(), ld_r.data(), nullptr, nullptr, lods.data(), r.n, h.data()), NBVH_OK);
    for (std::size_t i = 0; i < r.n; ++i)
      if (h[i].hit && h[i].t < best[i]) {
        best[i] = h[i].t;
        who[i] = k;
      }
  }
  nbvh_close(b);
  std::size_t hits = 0;
  for (std::size_t i = 0; i < r.n; ++i) {
    ASSERT_EQ(got[i].hit, best[i] < kInf ? 1u : 0u) << "ray " << i;
    if (!got[i].hit) {
      EXPECT_EQ(got[i].instance, UINT32_MAX);
      continue;
    }
    ++hits;
    EXPECT_NEAR(got[i].t, best[i], 1e-5f * best[i]) << "ray " << i;
    if (got[i].t == best[i]) {
      EXPECT_EQ(got[i].instance, who[i]);
    }
    EXPECT_EQ(got[i].prototype, 0u);
    EXPECT_NEAR(std::sqrt(got[i].normal[0] * got[i].normal[0] + got[i].normal[1] * got[i].normal[1] +
                          got[i].normal[2] * got[i].normal[2]),
                1.0f, 1e-5f);
  }
  EXPECT_GT(hits, r.n / 20);

  std::vector<std::uint8_t> occ(r.n);
  ASSERT_EQ(nbvh_scene_occluded(scene, r.o.data(), r.d.data(), nullptr, nullptr, r.n, occ.data()), NBVH_OK);
  for (std::size_t i = 0; i < r.n; ++i) EXPECT_EQ(occ[i], got[i].hit) << "ray " << i;
  nbvh_scene_close(scene);
}

// The caller's triangle tracer for the tests: prototype 1 is the unit sphere (analytic), counted per call.
struct SphereTracer {
  std::size_t calls = 0, rays = 0;
  static nbvh_status trace(void* user, uint32_t prototype, const float* o, const float* d, const float* tmin,
                           const float* tmax, size_t n, int, nbvh_hit* out) {
    auto* self = static_cast<SphereTracer*>(user);
    ++self->calls;
    self->rays += n;
    if (prototype != 1) return NBVH_ERROR_INTERNAL;
    for (size_t i = 0; i < n; ++i) {
      const double* none = nullptr;
      (void)none;
      double a = 0, b = 0, c = -1;
      for (int k = 0; k < 3; ++k) {
        a += double(d[3 * i + k]) * d[3 * i + k];
        b += 2.0 * double(o[3 * i + k]) * d[3 * i + k];
        c += double(o[3 * i + k]) * o[3 * i + k];
      }
      const double disc = b * b - 4 * a * c;
      out[i].hit = 0;
      if (disc < 0) continue;
      const double t = (-b - std::sqrt(disc)) / (2 * a);
      if (t < tmin[i] || t > tmax[i]) continue;
      out[i].hit = 1;
      out[i].t = float(t);
      for (int k = 0; k < 3; ++k) {
        out[i].normal[k] = 3.0f * float(o[3 * i + k] + t * d[3 * i + k]);  // any length: the scene normalises
        out[i].albedo[k] = 0.25f * float(k + 1);
      }
    }
    return NBVH_OK;
  }
};

TEST(Scene, TrianglePrototypesGoToTheCallersTracer) {
  Package pkg(true);
  std::mt19937 rng(3);
  // Two spheres far from the bundle's instance, one scaled 2x: world spheres of radius 1 and 2.
  pkg.add(1, similarity(rng, 1.0, false, {10, 0, 0}));
  pkg.add(1, similarity(rng, 2.0, true, {-10, 0, 0}));
  pkg.add(0, similarity(rng, 1.0, false, {0, 50, 0}));
  nbvh_scene* scene = pkg.open();
  ASSERT_NE(scene, nullptr);
  std::vector<float> o, d;
  for (int i = 0; i < 200; ++i) {
    const float y = -2.2f + 4.4f * float(i % 20) / 19.0f, z = -2.2f + 4.4f * float(i / 20) / 9.0f;
    o.insert(o.end(), {0.0f, y, z});
    d.insert(d.end(), {i % 2 ? 1.0f : -1.0f, 0.0f, 0.0f});
  }
  const std::size_t n = o.size() / 3;
  std::vector<nbvh_scene_hit> hits(n);
  EXPECT_EQ(nbvh_scene_closest_hit(scene, o.data(), d.data(), nullptr, nullptr, n, hits.data()),
            NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("/sphere"), std::string::npos);

  SphereTracer tracer;
  ASSERT_EQ(nbvh_scene_set_triangle_tracer(scene, &SphereTracer::trace, &tracer), NBVH_OK);
  nbvh_scene_prototype_info p{};
  ASSERT_EQ(nbvh_scene_prototype(scene, 1, &p), NBVH_OK);
  EXPECT_EQ(p.representation, std::uint32_t(NBVH_REPRESENTATION_TRIANGLES));
  EXPECT_EQ(fs::path(p.file), fs::path(pkg.root) / "meshes/p001.glb");
  EXPECT_EQ(p.instance_count, 2u);
  ASSERT_EQ(nbvh_scene_closest_hit(scene, o.data(), d.data(), nullptr, nullptr, n, hits.data()), NBVH_OK)
      << nbvh_last_error_message();
  EXPECT_GT(tracer.calls, 0u);
  std::size_t hit_count = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const float y = o[3 * i + 1], z = o[3 * i + 2];
    const float radius = d[3 * i] > 0 ? 1.0f : 2.0f, centre = d[3 * i] > 0 ? 10.0f : -10.0f;
    const float rho2 = y * y + z * z;
    const bool expect = rho2 < radius * radius * 0.999f;
    if (rho2 > radius * radius * 0.999f && rho2 < radius * radius * 1.001f) continue;  // grazing
    ASSERT_EQ(hits[i].hit, expect ? 1u : 0u) << i;
    if (!expect) continue;
    ++hit_count;
    const float x = std::fabs(centre) - std::sqrt(radius * radius - rho2);
    EXPECT_NEAR(hits[i].t, x, 1e-4f);
    EXPECT_EQ(hits[i].instance, d[3 * i] > 0 ? 0u : 1u);
    EXPECT_EQ(hits[i].prototype, 1u);
    // World normal: (hit - centre) / radius, through the mirrored instance's inverse transpose too.
    const float hx = d[3 * i] * hits[i].t;
    EXPECT_NEAR(hits[i].normal[0], (hx - centre) / radius, 1e-4f);
    EXPECT_NEAR(hits[i].normal[1], y / radius, 1e-4f);
    EXPECT_NEAR(hits[i].normal[2], z / radius, 1e-4f);
    EXPECT_FLOAT_EQ(hits[i].albedo[2], 0.75f);
  }
  EXPECT_GT(hit_count, 50u);
  // tmax below the spheres: no hit, and an any-hit query agrees.
  std::vector<float> tmax(n, 5.0f);
  ASSERT_EQ(nbvh_scene_closest_hit(scene, o.data(), d.data(), nullptr, tmax.data(), n, hits.data()), NBVH_OK);
  for (const auto& h : hits) EXPECT_EQ(h.hit, 0u);
  std::vector<std::uint8_t> occ(n);
  ASSERT_EQ(nbvh_scene_occluded(scene, o.data(), d.data(), nullptr, nullptr, n, occ.data()), NBVH_OK);
  ASSERT_EQ(nbvh_scene_closest_hit(scene, o.data(), d.data(), nullptr, nullptr, n, hits.data()), NBVH_OK);
  for (std::size_t i = 0; i < n; ++i) EXPECT_EQ(occ[i], hits[i].hit);

  // A failing tracer fails the query with its status.
  auto failing = [](void*, uint32_t, const float*, const float*, const float*, const float*, size_t, int, nbvh_hit*) {
    return NBVH_ERROR_OUT_OF_MEMORY;
  };
  ASSERT_EQ(nbvh_scene_set_triangle_tracer(scene, failing, nullptr), NBVH_OK);
  EXPECT_EQ(nbvh_scene_closest_hit(scene, o.data(), d.data(), nullptr, nullptr, n, hits.data()),
            NBVH_ERROR_OUT_OF_MEMORY);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("triangle tracer failed"), std::string::npos);
  nbvh_scene_close(scene);
}

TEST(Scene, InvalidRaysAndArguments) {
  Package pkg(false);
  std::mt19937 rng(1);
  pkg.add(0, similarity(rng, 1.0, false, {0, 0, 0}));
  nbvh_scene* scene = pkg.open();
  ASSERT_NE(scene, nullptr);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float o[9] = {nan, 0, 0, 0, 0, 0, 0, 0, 0}, d[9] = {1, 0, 0, 0, 0, 0, 1, kInf, 0};
  nbvh_scene_hit h[3];
  ASSERT_EQ(nbvh_scene_closest_hit(scene, o, d, nullptr, nullptr, 3, h), NBVH_OK);
  for (const auto& x : h) {
    EXPECT_EQ(x.hit, 0u);
    EXPECT_EQ(x.t, kInf);
    EXPECT_EQ(x.instance, UINT32_MAX);
  }
  EXPECT_EQ(nbvh_scene_closest_hit(scene, nullptr, d, nullptr, nullptr, 3, h), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_scene_closest_hit(nullptr, o, d, nullptr, nullptr, 3, h), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_scene_closest_hit(scene, o, d, nullptr, nullptr, 0, nullptr), NBVH_OK);
  nbvh_scene_instance_info inst{};
  EXPECT_EQ(nbvh_scene_instance(scene, 1, &inst), NBVH_ERROR_INVALID_ARGUMENT);
  nbvh_scene_prototype_info proto{};
  EXPECT_EQ(nbvh_scene_prototype(scene, 7, &proto), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_scene_info(scene, nullptr), NBVH_ERROR_INVALID_ARGUMENT);
  nbvh_scene_close(scene);
  nbvh_scene_close(nullptr);
}

// Opens `text` as the package's manifest; returns the status and leaves the message in *message.
nbvh_status open_text(const Package& pkg, const std::string& text, std::string* message) {
  pkg.write(text);
  nbvh_scene* s = reinterpret_cast<nbvh_scene*>(0x1);
  const nbvh_status st = nbvh_scene_open(pkg.root.c_str(), nullptr, &s);
  *message = nbvh_last_error_message();
  if (st == NBVH_OK) nbvh_scene_close(s);
  else EXPECT_EQ(s, nullptr);
  return st;
}

TEST(Scene, ManifestIsCheckedAsThePythonReaderChecksIt) {
  Package pkg(true);
  std::mt19937 rng(1);
  pkg.add(0, similarity(rng, 1.0, false, {0, 0, 0}), 0);
  pkg.add(1, similarity(rng, 1.0, false, {3, 0, 0}));
  const json good = pkg.manifest;
  std::string msg;
  ASSERT_EQ(open_text(pkg, good.dump(), &msg), NBVH_OK) << msg;

  struct Case {
    const char* what;
    std::function<void(json&)> edit;
    const char* expect;  // in the message; "" = accepted
  };
  const std::vector<Case> cases = {
      {"camelCase names",
       [](json& m) {
         m["packageVersion"] = m["package_version"];
         m.erase("package_version");
       },
       ""},
      {"null is the default", [](json& m) { m["usd_layer"] = nullptr; }, ""},
      {"integers as strings", [](json& m) { m["instances"][1]["prototype"] = "1"; }, ""},
      {"numbers as strings", [](json& m) { m["instances"][1]["transform"][3] = "3.0"; }, ""},
      {"integral floats", [](json& m) { m["instances"][1]["prototype"] = 1.0; }, ""},
      {"enum as a number", [](json& m) { m["prototypes"][1]["representation"] = 2; }, ""},
      {"unknown field", [](json& m) { m["prototypes"][0]["colour"] = 1; }, "has no field named \"colour\""},
      {"both names", [](json& m) { m["packageVersion"] = "1.0"; }, "multiple \"package_version\""},
      {"wrong type", [](json& m) { m["schema"] = 1; }, "schema: expected a string"},
      {"bool integer", [](json& m) { m["instances"][0]["prototype"] = true; }, "bool"},
      {"negative", [](json& m) { m["instances"][0]["prototype"] = -1; }, "out of range"},
      {"uint32 overflow", [](json& m) { m["prototypes"][0]["lod_count"] = 4294967296ull; }, "out of range"},
      {"fraction", [](json& m) { m["instances"][0]["prototype"] = 0.5; }, "not an integer"},
      {"null element", [](json& m) { m["prototypes"][0]["found_by"] = {nullptr}; }, "null is not allowed"},
      {"not a list", [](json& m) { m["instances"] = 3; }, "must be a JSON array"},
      {"bad enum", [](json& m) { m["prototypes"][0]["representation"] = "NEURAL"; }, "invalid enum value"},
      {"schema", [](json& m) { m["schema"] = "nbvh.v1.BundleManifest"; }, "expected \"nbvh.v1.SceneManifest\""},
      {"version", [](json& m) { m["package_version"] = "2.0"; }, "package version \"2.0\""},
      {"no prototypes",
       [](json& m) {
         m["prototypes"] = json::array();
         m["instances"] = json::array();
       },
       "no prototypes"},
      {"unset representation", [](json& m) { m["prototypes"][0].erase("representation"); },
       "representation is not set"},
      {"unknown representation", [](json& m) { m["prototypes"][0]["representation"] = 5; },
       "representation is not set"},
      {"absolute file", [](json& m) { m["prototypes"][0]["file"] = "/etc/passwd"; }, "inside the package"},
      {"dot-dot file", [](json& m) { m["prototypes"][0]["file"] = "bundles/../../x.nbvh"; }, "inside the package"},
      {"backslash file", [](json& m) { m["prototypes"][0]["file"] = "bundles\\p000.nbvh"; }, "inside the package"},
      {"empty file", [](json& m) { m["prototypes"][0]["file"] = ""; }, "inside the package"},
      {"prototype index", [](json& m) { m["instances"][0]["prototype"] = 2; }, "prototype 2 does not exist"},
      {"15 numbers", [](json& m) { m["instances"][0]["transform"].erase(15); }, "16 finite numbers"},
      {"NaN", [](json& m) { m["instances"][0]["transform"][0] = "NaN"; }, "16 finite numbers"},
      {"last row", [](json& m) { m["instances"][0]["transform"][12] = 0.5; }, "last row"},
      {"singular",
       [](json& m) {
         for (int k : {0, 1, 2}) m["instances"][0]["transform"][k] = 0;
       },
       "not invertible"},
      {"lod on triangles", [](json& m) { m["instances"][1]["lod"] = 0; }, "levels of detail"},
      {"lod too high", [](json& m) { m["instances"][0]["lod"] = 99; }, "lod 99"},
      {"a message not an object", [](json& m) { m["bounds"] = json::array(); }, "expected a JSON object"},
      {"top level not an object", [](json& m) { m = json::array(); }, "expected a JSON object"},
  };
  for (const Case& c : cases) {
    json m = good;
    c.edit(m);
    const nbvh_status st = open_text(pkg, m.dump(), &msg);
    if (!*c.expect) {
      EXPECT_EQ(st, NBVH_OK) << c.what << ": " << msg;
    } else {
      EXPECT_EQ(st, NBVH_ERROR_CORRUPT) << c.what;
      EXPECT_NE(msg.find(c.expect), std::string::npos) << c.what << ": " << msg;
    }
  }
  std::string text = good.dump();
  EXPECT_EQ(open_text(pkg, text.substr(0, text.size() / 2), &msg), NBVH_ERROR_CORRUPT);
  EXPECT_NE(msg.find("not a scene manifest"), std::string::npos) << msg;
  EXPECT_EQ(open_text(pkg, "{\"schema\":\"a\",\"schema\":\"b\"}", &msg), NBVH_ERROR_CORRUPT);
  EXPECT_NE(msg.find("duplicate key \"schema\""), std::string::npos) << msg;

  // Files: a missing one, a damaged bundle (its own status, the prototype named), a manifest over the limit.
  fs::rename(pkg.root + "/meshes/p001.glb", pkg.root + "/meshes/gone.glb");
  EXPECT_EQ(open_text(pkg, good.dump(), &msg), NBVH_ERROR_UNREADABLE);
  EXPECT_NE(msg.find("meshes/p001.glb is missing"), std::string::npos) << msg;
  fs::rename(pkg.root + "/meshes/gone.glb", pkg.root + "/meshes/p001.glb");
  std::ofstream(pkg.root + "/bundles/p000.nbvh", std::ios::binary) << std::string(256, 'x');
  EXPECT_EQ(open_text(pkg, good.dump(), &msg), NBVH_ERROR_NOT_A_BUNDLE);
  EXPECT_NE(msg.find("prototype 0 (/thing)"), std::string::npos) << msg;
  nbvh_scene* s = nullptr;
  nbvh_scene_options o = nbvh_default_scene_options();
  o.max_manifest_bytes = 16;
  EXPECT_EQ(nbvh_scene_open(pkg.root.c_str(), &o, &s), NBVH_ERROR_TOO_LARGE);
  EXPECT_EQ(nbvh_scene_open((pkg.root + "/nowhere").c_str(), nullptr, &s), NBVH_ERROR_UNREADABLE);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("not a scene package folder"), std::string::npos);
  EXPECT_EQ(nbvh_scene_open(nullptr, nullptr, &s), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_scene_open(pkg.root.c_str(), nullptr, nullptr), NBVH_ERROR_INVALID_ARGUMENT);
}

}  // namespace
}  // namespace nbvh::test
