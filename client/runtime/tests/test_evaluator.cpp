// The network evaluator: a hand-computed case, the double-precision reference on many random models, and the
// equivalences between modes (fp16 / fp32 weights, portable / AVX2 kernels, lanes, threads).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <random>

#include "bundle_builder.hpp"
#include "half.hpp"
#include "reference.hpp"

namespace nbvh::test {
namespace {

struct Outputs {
  std::vector<float> vis, depth, normal, albedo;
  explicit Outputs(std::size_t n) : vis(n), depth(n), normal(3 * n), albedo(3 * n) {}
  SegmentOutputs view() { return {vis.data(), depth.data(), normal.data(), albedo.data()}; }
};

Outputs query(Runtime& rt, const std::vector<float>& entry, const std::vector<float>& exit) {
  const std::size_t n = entry.size() / 3;
  Outputs out(n);
  rt.segment_query(entry.data(), exit.data(), n, out.view());
  return out;
}

std::unique_ptr<Runtime> runtime(const std::vector<std::uint8_t>& file, unsigned threads = 1, bool fp32 = false,
                                 bool portable = false) {
  OpenOptions o;
  o.threads = threads;
  o.fp32_weights = fp32;
  o.portable_kernels = portable;
  return std::make_unique<Runtime>(Bundle::decode(file.data(), file.size()), o);
}

TEST(Evaluator, HandComputedCase) {
  // One dense level of 2^3 vertices whose single feature is the vertex's x (so the encoding of q is q.x), two
  // points, one hidden neuron h = relu(f(q0) + 0.5 f(q1)), output logits z = v * h.
  ModelSpec m;
  m.levels = 1;
  m.features = 1;
  m.log2_table = 4;
  m.base_resolution = 2;
  m.scale = 1.0f;
  m.points = 2;
  m.width = 1;
  m.hidden = 1;
  m.lod_count = 1;
  for (int k = 0; k < 3; ++k) {
    m.norm_min[k] = 0;
    m.norm_max[k] = 1;
  }
  std::vector<std::vector<std::uint16_t>> t(3);
  for (int i = 0; i < 8; ++i) t[0].push_back(float_to_half(float(i & 1)));
  t[1] = {float_to_half(1.0f), float_to_half(0.5f)};
  const float v[8] = {2, -1, 0.5f, 0, -0.5f, 1, 0.25f, -2};
  for (float x : v) t[2].push_back(float_to_half(x));
  std::vector<Node> nodes(1);
  nodes[0] = Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0};
  const auto file = build_bundle(m, nodes, t);
  for (bool fp32 : {false, true})
    for (bool portable : {false, true}) {
      auto rt = runtime(file, 1, fp32, portable);
      // Chord 0: h = 0.2 + 0.5 * 0.6 = 0.5. Chord 1: h = relu(-0.25 - 0.5) = 0 (entry clamped to x = 0, exit...)
      const std::vector<float> entry = {0.2f, 0.3f, 0.4f, -3.0f, 0.5f, 0.5f};
      const std::vector<float> exit = {0.6f, 0.1f, 0.9f, -1.0f, 0.5f, 0.5f};
      Outputs o = query(*rt, entry, exit);
      auto sig = [](double z) { return 1.0 / (1.0 + std::exp(-z)); };
      const double h = 0.5;
      EXPECT_NEAR(o.vis[0], sig(2 * h), 1e-6);
      EXPECT_NEAR(o.depth[0], sig(-1 * h), 1e-6);
      // n01 = clamp((s - 0.5) * 10 + 0.5): (1.12 -> 1, 0.5, -0.12 -> 0) -> v = (1, 0, -1) -> normalised.
      EXPECT_NEAR(o.normal[0], std::sqrt(0.5), 1e-6);
      EXPECT_NEAR(o.normal[1], 0.0, 1e-6);
      EXPECT_NEAR(o.normal[2], -std::sqrt(0.5), 1e-6);
      EXPECT_NEAR(o.albedo[0], sig(1 * h), 1e-6);
      EXPECT_NEAR(o.albedo[1], sig(0.25 * h), 1e-6);
      EXPECT_NEAR(o.albedo[2], sig(-2 * h), 1e-6);
      // Chord 1 lies outside the box at x < 0: clamped, f = 0, h = 0, every sigmoid 0.5, the normal is zero.
      EXPECT_EQ(o.vis[1], 0.5f);
      EXPECT_EQ(o.depth[1], 0.5f);
      for (int k = 0; k < 3; ++k) {
        EXPECT_EQ(o.normal[3 + k], 0.0f);
        EXPECT_EQ(o.albedo[3 + k], 0.5f);
      }
    }
}

std::vector<ModelSpec> model_variety() {
  std::vector<ModelSpec> specs;
  ModelSpec a;  // the spec example: one dense and one hashed level
  specs.push_back(a);
  ModelSpec b;
  b.levels = 4, b.features = 4, b.log2_table = 8, b.base_resolution = 3, b.scale = 1.5f, b.points = 4, b.width = 13,
  b.hidden = 3;
  specs.push_back(b);
  ModelSpec c;
  c.levels = 3, c.features = 1, c.log2_table = 4, c.base_resolution = 2, c.scale = 3.0f, c.points = 2, c.width = 5,
  c.hidden = 2;
  specs.push_back(c);
  ModelSpec d;
  d.levels = 6, d.features = 8, d.log2_table = 12, d.base_resolution = 8, d.scale = 2.0f, d.points = 5, d.width = 32,
  d.hidden = 2;
  specs.push_back(d);
  ModelSpec e;
  e.levels = 2, e.features = 3, e.log2_table = 10, e.base_resolution = 16, e.scale = 1.25f, e.points = 9, e.width = 4,
  e.hidden = 1;
  specs.push_back(e);
  ModelSpec f;  // a very fine level (R = 2048, hashed) and 16 features
  f.levels = 2, f.features = 16, f.log2_table = 14, f.base_resolution = 1024, f.scale = 2.0f, f.points = 3,
  f.width = 16, f.hidden = 1;
  specs.push_back(f);
  return specs;
}

void random_chords(std::mt19937& rng, std::size_t n, std::vector<float>& entry, std::vector<float>& exit) {
  std::uniform_real_distribution<float> u(-0.3f, 1.3f);  // partly outside the normalisation box [-0.1, 1.1]
  entry.resize(3 * n);
  exit.resize(3 * n);
  for (std::size_t i = 0; i < 3 * n; ++i) {
    entry[i] = u(rng);
    exit[i] = u(rng);
  }
}

TEST(Evaluator, MatchesTheDoublePrecisionReference) {
  std::mt19937 rng(42);
  int model = 0;
  for (const ModelSpec& spec : model_variety()) {
    const float amplitude = 1.5f / std::sqrt(float(spec.points * spec.levels * spec.features));
    auto tensors = random_tensors(spec, rng, 1.0f);
    std::uniform_real_distribution<float> u(-amplitude * 3, amplitude * 3);
    for (std::size_t t = 1; t < tensors.size(); ++t)
      for (auto& w : tensors[t]) w = float_to_half(u(rng));
    const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, tensors);
    Bundle bundle = Bundle::decode(file.data(), file.size());
    std::vector<float> entry, exit;
    random_chords(rng, 300, entry, exit);
    for (bool fp32 : {false, true})
      for (bool portable : {false, true}) {
        auto rt = runtime(file, 2, fp32, portable);
        Outputs o = query(*rt, entry, exit);
        double worst = 0;
        for (std::size_t i = 0; i < 300; ++i) {
          const RefOutput r = reference_network(bundle, &entry[3 * i], &exit[3 * i]);
          worst = std::max({worst, std::fabs(o.vis[i] - r.visibility), std::fabs(o.depth[i] - r.depth)});
          for (int k = 0; k < 3; ++k) {
            worst = std::max(worst, std::fabs(o.albedo[3 * i + k] - r.albedo[k]));
            if (r.normal_raw_length > 0.05) {  // the normalisation amplifies errors of tiny vectors
              EXPECT_NEAR(o.normal[3 * i + k], r.normal[k], 1e-3) << "model " << model << " chord " << i;
            }
          }
        }
        EXPECT_LT(worst, 1e-4) << "model " << model << " fp32 " << fp32 << " portable " << portable;
      }
    ++model;
  }
}

TEST(Evaluator, Fp16AndFp32WeightsAgree) {
  std::mt19937 rng(7);
  for (const ModelSpec& spec : model_variety()) {
    const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, random_tensors(spec, rng, 0.7f));
    std::vector<float> entry, exit;
    random_chords(rng, 500, entry, exit);
    for (bool portable : {false, true}) {
      auto half = runtime(file, 1, false, portable), full = runtime(file, 1, true, portable);
      EXPECT_EQ(full->info().fp32_weights, 1u);
      EXPECT_GT(full->info().owned_bytes, half->info().owned_bytes);
      Outputs a = query(*half, entry, exit), b = query(*full, entry, exit);
      for (std::size_t i = 0; i < 500; ++i) {
        EXPECT_NEAR(a.vis[i], b.vis[i], 1e-3);
        EXPECT_NEAR(a.depth[i], b.depth[i], 1e-3);
        for (int k = 0; k < 3; ++k) {
          EXPECT_NEAR(a.normal[3 * i + k], b.normal[3 * i + k], 1e-3);
          EXPECT_NEAR(a.albedo[3 * i + k], b.albedo[3 * i + k], 1e-3);
        }
      }
    }
  }
}

TEST(Evaluator, PortableAndVectorKernelsAgree) {
  std::mt19937 rng(8);
  for (const ModelSpec& spec : model_variety()) {
    const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, random_tensors(spec, rng, 0.7f));
    std::vector<float> entry, exit;
    random_chords(rng, 200, entry, exit);
    auto fast = runtime(file, 1, false, false), slow = runtime(file, 1, false, true);
    EXPECT_STREQ(slow->kernels(), "portable");
    Outputs a = query(*fast, entry, exit), b = query(*slow, entry, exit);
    for (std::size_t i = 0; i < 200; ++i) {
      EXPECT_NEAR(a.vis[i], b.vis[i], 1e-5);
      EXPECT_NEAR(a.depth[i], b.depth[i], 1e-5);
      for (int k = 0; k < 3; ++k) EXPECT_NEAR(a.albedo[3 * i + k], b.albedo[3 * i + k], 1e-5);
    }
  }
}

// $NBVH_RUNTIME_ISA caps the kernels of the runtimes opened while it is set.
struct IsaCap {
  explicit IsaCap(const char* isa) { setenv("NBVH_RUNTIME_ISA", isa, 1); }
  ~IsaCap() { unsetenv("NBVH_RUNTIME_ISA"); }
};

TEST(Evaluator, IsaCapPicksTheKernels) {
  const auto file = small_bundle();
  {
    IsaCap cap("portable");
    EXPECT_STREQ(runtime(file)->kernels(), "portable");
  }
  if (!detail::cpu_has_avx2_fma_f16c()) GTEST_SKIP() << "no AVX2/FMA/F16C on this CPU";
  {
    IsaCap cap("avx2");
    EXPECT_STREQ(runtime(file)->kernels(), "avx2-fma-f16c");
  }
  EXPECT_STREQ(runtime(file)->kernels(), detail::cpu_has_avx512() ? "avx512-fma-f16c" : "avx2-fma-f16c");
  EXPECT_STREQ(runtime(file, 1, false, true)->kernels(), "portable");  // the open option still wins
}

// The AVX2 and AVX-512 kernels run the same operations per lane in the same order: identical answers, for every
// model shape (1-16 features, dense and hashed levels, fp16 and fp32 weights; F = 4 takes the gather path).
TEST(Evaluator, Avx2AndAvx512KernelsAreBitIdentical) {
  if (!detail::cpu_has_avx512()) GTEST_SKIP() << "no AVX-512 on this CPU";
  std::mt19937 rng(11);
  std::vector<ModelSpec> specs = model_variety();
  ModelSpec g;  // F = 4 with dense and hashed levels: the gather path
  g.levels = 5, g.features = 4, g.log2_table = 9, g.base_resolution = 4, g.scale = 2.0f, g.points = 3, g.width = 64,
  g.hidden = 3;
  specs.push_back(g);
  for (const ModelSpec& spec : specs) {
    const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, random_tensors(spec, rng, 0.7f));
    std::vector<float> entry, exit;
    random_chords(rng, 333, entry, exit);
    for (bool fp32 : {false, true}) {
      std::unique_ptr<Runtime> a, b;
      {
        IsaCap cap("avx2");
        a = runtime(file, 1, fp32);
      }
      b = runtime(file, 2, fp32);
      ASSERT_STREQ(b->kernels(), "avx512-fma-f16c");
      const Outputs x = query(*a, entry, exit), y = query(*b, entry, exit);
      EXPECT_EQ(x.vis, y.vis);
      EXPECT_EQ(x.depth, y.depth);
      EXPECT_EQ(x.normal, y.normal);
      EXPECT_EQ(x.albedo, y.albedo);
    }
  }
}

TEST(Evaluator, ALanesResultDoesNotDependOnItsBlock) {
  std::mt19937 rng(9);
  const ModelSpec spec = model_variety()[1];
  const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, random_tensors(spec, rng, 0.7f));
  std::vector<float> entry, exit;
  random_chords(rng, 200, entry, exit);
  auto rt = runtime(file, 1);
  const Outputs all = query(*rt, entry, exit);
  for (std::size_t start : {0u, 1u, 17u, 63u, 64u, 150u, 199u}) {
    for (std::size_t count : {1u, 5u, 16u, 33u}) {
      if (start + count > 200) continue;
      std::vector<float> e(entry.begin() + 3 * start, entry.begin() + 3 * (start + count));
      std::vector<float> x(exit.begin() + 3 * start, exit.begin() + 3 * (start + count));
      const Outputs part = query(*rt, e, x);
      for (std::size_t i = 0; i < count; ++i) {
        EXPECT_EQ(part.vis[i], all.vis[start + i]);
        EXPECT_EQ(part.depth[i], all.depth[start + i]);
        for (int k = 0; k < 3; ++k) EXPECT_EQ(part.normal[3 * i + k], all.normal[3 * (start + i) + k]);
      }
    }
  }
}

TEST(Evaluator, ThreadCountDoesNotChangeResults) {
  std::mt19937 rng(10);
  const ModelSpec spec = model_variety()[3];
  const auto file = build_bundle(spec, {Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0}}, random_tensors(spec, rng, 0.5f));
  std::vector<float> entry, exit;
  random_chords(rng, 5000, entry, exit);
  auto one = runtime(file, 1), two = runtime(file, 2), three = runtime(file, 3);
  const Outputs a = query(*one, entry, exit), b = query(*two, entry, exit), c = query(*three, entry, exit);
  EXPECT_EQ(a.vis, b.vis);
  EXPECT_EQ(a.vis, c.vis);
  EXPECT_EQ(a.normal, b.normal);
  EXPECT_EQ(a.albedo, c.albedo);
  EXPECT_EQ(a.depth, c.depth);
}

TEST(Evaluator, NullOutputsAndEmptyBatches) {
  const auto file = small_bundle();
  auto rt = runtime(file, 2);
  std::vector<float> entry = {0, 0, 0}, exit = {1, 1, 1};
  float vis = -1;
  rt->segment_query(entry.data(), exit.data(), 1, {&vis, nullptr, nullptr, nullptr});
  EXPECT_GE(vis, 0.0f);
  EXPECT_LE(vis, 1.0f);
  rt->segment_query(nullptr, nullptr, 0, {});
  EXPECT_THROW(rt->segment_query(nullptr, exit.data(), 1, {}), Error);
}

}  // namespace
}  // namespace nbvh::test
