// nbvh-trace end to end: renders a trained bundle on a triangle ground quad and reads both outputs back (the EXR
// through OpenEXR, the PNG through stb_image).
#include <OpenEXR/ImfChannelList.h>
#include <OpenEXR/ImfFrameBuffer.h>
#include <OpenEXR/ImfHeader.h>
#include <OpenEXR/ImfInputFile.h>
#include <gtest/gtest.h>
#define STB_IMAGE_IMPLEMENTATION
#include <stb/stb_image.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include <unistd.h>

#include "nbvh/runtime.hpp"

namespace {

const float kEnvironment[3] = {0.9f, 0.95f, 1.0f};

struct Image {
  int width = 0, height = 0;
  std::vector<float> rgb;  // interleaved, top row first
};

Image read_exr(const std::string& path) {
  Imf::InputFile file(path.c_str());
  const Imath::Box2i dw = file.header().dataWindow();
  Image img;
  img.width = dw.max.x - dw.min.x + 1;
  img.height = dw.max.y - dw.min.y + 1;
  img.rgb.assign(std::size_t(img.width) * img.height * 3, std::nanf(""));
  const char* names[3] = {"R", "G", "B"};
  Imf::FrameBuffer fb;
  for (int c = 0; c < 3; ++c) {
    const Imf::Channel* ch = file.header().channels().findChannel(names[c]);
    if (!ch || ch->type != Imf::FLOAT) throw std::runtime_error(std::string("missing float channel ") + names[c]);
    // Base shifted so that the data window's first pixel lands at index 0.
    char* base = reinterpret_cast<char*>(img.rgb.data() + c) -
                 (std::ptrdiff_t(dw.min.x) + std::ptrdiff_t(dw.min.y) * img.width) * 3 * std::ptrdiff_t(sizeof(float));
    fb.insert(names[c], Imf::Slice(Imf::FLOAT, base, 3 * sizeof(float), std::size_t(img.width) * 3 * sizeof(float)));
  }
  file.setFrameBuffer(fb);
  file.readPixels(dw.min.y, dw.max.y);
  return img;
}

std::uint8_t to_srgb8(float v) {
  v = std::min(std::max(v, 0.f), 1.f);
  v = v <= 0.0031308f ? 12.92f * v : 1.055f * std::pow(v, 1.f / 2.4f) - 0.055f;
  return std::uint8_t(std::lround(v * 255.f));
}

std::string temp_dir() {
  const char* t = std::getenv("TMPDIR");
  std::string tmpl = std::string(t && *t ? t : "/tmp") + "/nbvh_trace_test_XXXXXX";
  std::vector<char> buf(tmpl.begin(), tmpl.end());
  buf.push_back('\0');
  if (!mkdtemp(buf.data())) throw std::runtime_error("mkdtemp failed");
  return buf.data();
}

class NbvhTrace : public ::testing::Test {
 protected:
  void SetUp() override {
    const char* env = std::getenv("NBVH_TEST_BUNDLE");
    bundle = env ? env : NBVH_SAMPLE_BUNDLE;
    if (!std::ifstream(bundle).good())
      GTEST_SKIP() << "no trained bundle at " << bundle << " (scripts/test.sh writes one)";
    if (bundle[0] != '/') {  // the scene file lives elsewhere, and nbvh-trace resolves paths against it
      std::unique_ptr<char, void (*)(void*)> cwd(getcwd(nullptr, 0), std::free);
      bundle = std::string(cwd.get()) + "/" + bundle;
    }
    const nbvh_bundle_info info = nbvh::Runtime::open(bundle, nbvh::OpenOptions{1})->info();
    dir = temp_dir();
    // The ground quad (unit square in y = 0) just under the bundle's box (y up), 1.5 times its footprint, seen from
    // slightly above: neural and triangle surfaces and some sky in view.
    float ext = 0, c[3];
    for (int k = 0; k < 3; ++k) {
      ext = std::max(ext, info.bounds_max[k] - info.bounds_min[k]);
      c[k] = 0.5f * (info.bounds_min[k] + info.bounds_max[k]);
    }
    char ground[160], camera[200];
    std::snprintf(ground, sizeof ground, "[%.9g, 0, 0, %.9g,  0, 1, 0, %.9g,  0, 0, %.9g, %.9g,  0, 0, 0, 1]",
                  0.75 * ext, c[0], info.bounds_min[1], 0.75 * ext, c[2]);
    std::snprintf(camera, sizeof camera, "{\"position\": [%.9g, %.9g, %.9g], \"look_at\": [%.9g, %.9g, %.9g]}", c[0],
                  c[1] + 0.4 * ext, c[2] - 1.8 * ext, c[0], c[1], c[2]);
    scene = dir + "/scene.json";
    std::ofstream(scene) << "{\"image\": {\"width\": 64, \"height\": 48, \"spp\": 4, \"bounces\": 2, \"seed\": 3},\n"
                         << " \"camera\": " << camera << ",\n"
                         << " \"environment\": [" << kEnvironment[0] << ", " << kEnvironment[1] << ", "
                         << kEnvironment[2] << "],\n"
                         << " \"objects\": [{\"bundle\": \"" << bundle << "\"},\n"
                         << "   {\"obj\": \"" NBVH_GROUND_OBJ "\", \"albedo\": [0.5, 0.5, 0.5], \"transform\": "
                         << ground << "}]}\n";
  }
  void TearDown() override {
    if (!dir.empty() && !std::getenv("NBVH_KEEP_TEST_RENDERS")) std::system(("rm -rf '" + dir + "'").c_str());
  }

  int render(const std::string& out, const std::string& extra = "") const {
    const std::string cmd = "'" NBVH_TRACE_EXE "' '" + scene + "' '" + out + "' " + extra + " > '" + out + ".log' 2>&1";
    return std::system(cmd.c_str());
  }

  std::string bundle, dir, scene;
};

TEST_F(NbvhTrace, WritesAFiniteExrAndTheMatchingPng) {
  const std::string out = dir + "/render";
  ASSERT_EQ(render(out), 0) << std::ifstream(out + ".log").rdbuf();
  const Image exr = read_exr(out + ".exr");
  ASSERT_EQ(exr.width, 64);
  ASSERT_EQ(exr.height, 48);
  int sky = 0, lit = 0;
  for (std::size_t p = 0; p < exr.rgb.size() / 3; ++p) {
    const float* v = &exr.rgb[3 * p];
    bool is_sky = true, darker = false;
    for (int c = 0; c < 3; ++c) {
      ASSERT_TRUE(std::isfinite(v[c])) << "pixel " << p;
      ASSERT_GE(v[c], 0.f) << "pixel " << p;
      // Lambertian surfaces (albedo <= 1) under a constant environment can never be brighter than it.
      ASSERT_LE(v[c], kEnvironment[c] * (1 + 1e-5f)) << "pixel " << p;
      is_sky = is_sky && std::fabs(v[c] - kEnvironment[c]) <= 1e-6f;
      darker = darker || v[c] < 0.98f * kEnvironment[c];
    }
    sky += is_sky;
    lit += darker && v[0] + v[1] + v[2] > 0;
  }
  const int n = exr.width * exr.height;
  EXPECT_GT(sky, n / 20) << "every sample of a pixel missing everything gives exactly the environment";
  EXPECT_GT(lit, n / 5) << "the bundle and the ground must cover a good part of the view";

  int w = 0, h = 0, comp = 0;
  std::unique_ptr<unsigned char, void (*)(void*)> png(stbi_load((out + ".png").c_str(), &w, &h, &comp, 3),
                                                      stbi_image_free);
  ASSERT_NE(png, nullptr);
  ASSERT_EQ(w, exr.width);
  ASSERT_EQ(h, exr.height);
  for (std::size_t i = 0; i < exr.rgb.size(); ++i) ASSERT_EQ(png.get()[i], to_srgb8(exr.rgb[i])) << "sample " << i;
}

TEST_F(NbvhTrace, RenderDoesNotDependOnTheThreadCount) {
  ASSERT_EQ(render(dir + "/one", "--threads 1"), 0);
  ASSERT_EQ(render(dir + "/two", "--threads 2"), 0);
  const Image a = read_exr(dir + "/one.exr"), b = read_exr(dir + "/two.exr");
  ASSERT_EQ(a.rgb.size(), b.rgb.size());
  for (std::size_t i = 0; i < a.rgb.size(); ++i) ASSERT_EQ(a.rgb[i], b.rgb[i]) << "sample " << i;
}

// The default wavefront (each bounce of a row's paths through BatchIntersector) renders what rtcIntersect1 per ray
// renders, value for value.
TEST_F(NbvhTrace, BatchedBouncesRenderWhatPerRayTracingRenders) {
  ASSERT_EQ(render(dir + "/batch", "--threads 2"), 0);
  ASSERT_EQ(render(dir + "/ray", "--threads 2 --batch 0"), 0);
  std::ifstream log(dir + "/batch.log");
  const std::string text((std::istreambuf_iterator<char>(log)), {});
  EXPECT_NE(text.find("through BatchIntersector"), std::string::npos) << text;
  const Image a = read_exr(dir + "/batch.exr"), b = read_exr(dir + "/ray.exr");
  ASSERT_EQ(a.rgb.size(), b.rgb.size());
  for (std::size_t i = 0; i < a.rgb.size(); ++i) ASSERT_EQ(a.rgb[i], b.rgb[i]) << "sample " << i;
}

// A scene package's instances, traced as Embree instances of one prototype scene, render what the same bundle placed
// once per transform renders (up to float32 rounding of the two ways of transforming rays: a few grazing samples).
TEST_F(NbvhTrace, SceneInstancesRenderAsTheBundlePlacedPerTransform) {
  namespace fs = std::filesystem;
  const std::string pkg = dir + "/pkg";
  fs::create_directories(pkg + "/bundles");
  fs::copy_file(bundle, pkg + "/bundles/p.nbvh");
  const nbvh_bundle_info info = nbvh::Runtime::open(bundle, nbvh::OpenOptions{1})->info();
  float ext = 0, c[3];
  for (int k = 0; k < 3; ++k) {
    ext = std::max(ext, info.bounds_max[k] - info.bounds_min[k]);
    c[k] = 0.5f * (info.bounds_min[k] + info.bounds_max[k]);
  }
  // Three placements about the bundle's centre: itself, turned 90 degrees about +y and halved, mirrored in x.
  const double s = 0.5, dx = 0.55 * ext;
  const std::vector<std::array<double, 16>> transforms = {
      {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1},
      {0, 0, s, dx + c[0] - s * c[2], 0, s, 0, (1 - s) * c[1], -s, 0, 0, c[2] + s * c[0], 0, 0, 0, 1},
      {-1, 0, 0, 2 * c[0] - dx, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}};
  nlohmann::json manifest = {{"schema", "nbvh.v1.SceneManifest"}, {"package_version", "1.0"}};
  manifest["prototypes"] = {{{"name", "/p"},
                             {"representation", "PROTOTYPE_REPRESENTATION_NEURAL"},
                             {"file", "bundles/p.nbvh"},
                             {"lod_count", info.lod_count}}};
  std::ifstream in(scene);
  nlohmann::json by_package = nlohmann::json::parse(in), by_bundle = by_package;
  const nlohmann::json ground = by_package["objects"][1];
  by_package["objects"] = {{{"scene_package", pkg}}, ground};
  by_bundle["objects"] = nlohmann::json::array();
  for (const auto& t : transforms) {
    manifest["instances"].push_back({{"transform", t}});
    by_bundle["objects"].push_back({{"bundle", pkg + "/bundles/p.nbvh"}, {"transform", t}});
  }
  by_bundle["objects"].push_back(ground);
  std::ofstream(pkg + "/scene.nbvh.json") << manifest.dump();
  std::ofstream(dir + "/by_package.json") << by_package.dump();
  std::ofstream(dir + "/by_bundle.json") << by_bundle.dump();
  const std::string exe = NBVH_TRACE_EXE;
  for (const char* name : {"by_package", "by_bundle"}) {
    const std::string out = dir + "/" + name;
    const std::string cmd = "'" + exe + "' '" + out + ".json' '" + out + "' > '" + out + ".log' 2>&1";
    ASSERT_EQ(std::system(cmd.c_str()), 0) << std::ifstream(out + ".log").rdbuf();
  }
  std::ifstream log(dir + "/by_package.log");
  const std::string text((std::istreambuf_iterator<char>(log)), {});
  EXPECT_NE(text.find("3 instances as Embree instances of 1 prototype scenes"), std::string::npos) << text;
  const Image a = read_exr(dir + "/by_package.exr"), b = read_exr(dir + "/by_bundle.exr");
  ASSERT_EQ(a.rgb.size(), b.rgb.size());
  std::size_t differ = 0, lit = 0;
  for (std::size_t i = 0; i < a.rgb.size(); ++i) {
    differ += std::fabs(a.rgb[i] - b.rgb[i]) > 1e-3f;
    lit += a.rgb[i] < 0.8f * kEnvironment[i % 3];
  }
  EXPECT_LT(differ, a.rgb.size() / 100) << "values that differ by more than 1e-3";
  EXPECT_GT(lit, a.rgb.size() / 10) << "the instances must cover a good part of the view";
}

}  // namespace
