// Ray queries: closed-form cases with a constant network, the brute force of docs/bundle-format.md §8.6 on random
// trees, thread/grouping independence, any-hit = closest-hit, invalid rays and arguments.
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <thread>

#include "bundle_builder.hpp"
#include "half.hpp"

namespace nbvh::test {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();

std::unique_ptr<Runtime> runtime(const std::vector<std::uint8_t>& file, unsigned threads = 1, bool fp32 = false) {
  OpenOptions o;
  o.threads = threads;
  o.fp32_weights = fp32;
  return std::make_unique<Runtime>(Bundle::decode(file.data(), file.size()), o);
}

// A network whose outputs do not depend on the chord: every grid feature is 1, so the input vector is constant.
std::vector<std::vector<std::uint16_t>> constant_network(const ModelSpec& m, float vis_logit, float depth_logit) {
  auto shapes = tensor_shapes(m);
  std::vector<std::vector<std::uint16_t>> t;
  for (auto [rows, cols] : shapes) t.emplace_back(std::size_t(rows) * cols, float_to_half(0.0f));
  for (auto& v : t[0]) v = float_to_half(1.0f);
  const std::uint32_t in = shapes[1].second;
  for (std::uint32_t i = 0; i < in; ++i) t[1][i] = float_to_half(1.0f / float(in));  // h[0] = ~1
  for (std::size_t l = 2; l + 1 < t.size(); ++l) t[l][0] = float_to_half(1.0f);      // pass h[0] on
  const float logits[8] = {vis_logit, depth_logit, 0.3f, 0.0f, -0.2f, 0.5f, 0.1f, -0.4f};
  const std::uint32_t w = shapes.back().second;
  for (int c = 0; c < 8; ++c) t.back()[std::size_t(c) * w] = float_to_half(logits[c]);
  return t;
}

ModelSpec wide_model() {
  ModelSpec m;
  for (int k = 0; k < 3; ++k) {
    m.norm_min[k] = -2;
    m.norm_max[k] = 2;
  }
  return m;
}

struct Batch {
  std::vector<float> o, d, tmin, tmax;
  std::vector<std::int32_t> lod;
  Rays rays() const { return {o.data(), d.data(), tmin.data(), tmax.data(), lod.data(), tmin.size()}; }
  void add(std::array<float, 3> org, std::array<float, 3> dir, float t0 = 0, float t1 = kInf, std::int32_t l = 0) {
    o.insert(o.end(), org.begin(), org.end());
    d.insert(d.end(), dir.begin(), dir.end());
    tmin.push_back(t0);
    tmax.push_back(t1);
    lod.push_back(l);
  }
};

std::vector<nbvh_hit> closest(Runtime& rt, const Batch& b) {
  std::vector<nbvh_hit> hits(b.tmin.size());
  rt.closest_hit(b.rays(), hits.data());
  return hits;
}

TEST(Traversal, ClosedFormWithAConstantNetwork) {
  ModelSpec m = wide_model();
  m.lod_count = 1;
  std::vector<Node> box(1);
  box[0] = Node{{0, 0, 0}, {1, 1, 1}, 0, 0, 0, 0};
  const auto file = build_bundle(m, box, constant_network(m, 2.0f, -1.0986123f));
  auto rt = runtime(file);
  float vis, depth;
  const float e[3] = {0, 0, 0}, x[3] = {1, 1, 1};
  rt->segment_query(e, x, 1, {&vis, &depth, nullptr, nullptr});
  ASSERT_GT(vis, 0.5f);
  ASSERT_NEAR(depth, 0.25f, 2e-3);
  const double eps = 0.01, guard = 0.2;
  Batch b;
  b.add({0.5f, 0.5f, -1}, {0, 0, 2});           // forward, |d| = 2: chord [0.5, 1]
  b.add({0.5f, 0.5f, 0.5f}, {0, 0, 1});         // inside: reversed chord, accepted by the guard
  b.add({0.5f, 0.5f, 0.5f}, {0, 0, 1}, 0.1f);   // inside with tmin = 0.1: t_hit - tmin < guard * len
  b.add({0.5f, 0.5f, -1}, {0, 0, 1}, 0, 1.2f);  // t_hit = 1.2525 beyond tmax
  b.add({2, 2, 2}, {1, 0, 0});                  // misses the box
  b.add({0.5f, 0.5f, -1}, {0, 0, -1});          // box behind the origin
  const auto hits = closest(*rt, b);
  const double t0 = 0.5 + double(depth) * (0.5 + eps / 2);
  EXPECT_EQ(hits[0].hit, 1u);
  EXPECT_FLOAT_EQ(hits[0].t, float(t0));
  const double t1 = 0.5 - double(depth) * (1.0 + eps);
  EXPECT_EQ(hits[1].hit, 1u);
  EXPECT_FLOAT_EQ(hits[1].t, float(t1));
  EXPECT_GE(t1 - 0.0, guard * 1.0);
  EXPECT_EQ(hits[2].hit, 0u);
  EXPECT_EQ(hits[2].t, kInf);
  EXPECT_EQ(hits[3].hit, 0u);
  EXPECT_EQ(hits[4].hit, 0u);
  EXPECT_EQ(hits[5].hit, 0u);
  // The normal and albedo are the network's (constant) answer.
  float n[3], a[3];
  rt->segment_query(e, x, 1, {nullptr, nullptr, n, a});
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ(hits[0].normal[k], n[k]);
    EXPECT_EQ(hits[0].albedo[k], a[k]);
    EXPECT_EQ(hits[2].normal[k], 0.0f);
  }
  // visibility below 0.5: never a hit.
  const auto dark = build_bundle(m, box, constant_network(m, -2.0f, 0.0f));
  auto rt2 = runtime(dark);
  for (const auto& h : closest(*rt2, b)) EXPECT_EQ(h.hit, 0u);
}

TEST(Traversal, NearestOfTwoBoxesAndLevelsOfDetail) {
  ModelSpec m = wide_model();
  m.lod_count = 2;
  // root [0,3]x[0,1]^2 -> box A [0,1], box B [2,3] along x (LoD 1), so LoD 0 sees only the root.
  std::vector<Node> nodes(3);
  nodes[0] = Node{{0, 0, 0}, {3, 1, 1}, 1, 0, 0, 0};
  nodes[1] = Node{{0, 0, 0}, {1, 1, 1}, 0, 1, 0, 0};
  nodes[2] = Node{{2, 0, 0}, {3, 1, 1}, 0, 1, 0, 0};
  const auto file = build_bundle(m, nodes, constant_network(m, 3.0f, 0.0f));  // depth 0.5
  auto rt = runtime(file);
  float depth;
  const float e[3] = {0, 0, 0};
  rt->segment_query(e, e, 1, {nullptr, &depth, nullptr, nullptr});
  Batch b;
  b.add({-1, 0.5f, 0.5f}, {1, 0, 0}, 0, kInf, 1);     // hits A first
  b.add({4, 0.5f, 0.5f}, {-1, 0, 0}, 0, kInf, 1);     // from the other side: B first
  b.add({-1, 0.5f, 0.5f}, {1, 0, 0}, 0, kInf, 0);     // LoD 0: the root is the leaf
  b.add({1.5f, 0.5f, 0.5f}, {1, 0, 0}, 0, kInf, 1);   // between the boxes: B
  b.add({-1, 0.5f, 0.5f}, {1, 0, 0}, 1.9f, kInf, 1);  // tmin inside A: its reversed-chord hit lies before tmin
  const auto h = closest(*rt, b);
  const double eps = 0.01;
  EXPECT_FLOAT_EQ(h[0].t, float(1.0 + depth * (1.0 + eps)));
  EXPECT_FLOAT_EQ(h[1].t, float(1.0 + depth * (1.0 + eps)));
  EXPECT_FLOAT_EQ(h[2].t, float(1.0 + depth * (3.0 + eps)));
  EXPECT_FLOAT_EQ(h[3].t, float(0.5 + depth * (1.0 + eps)));
  EXPECT_FLOAT_EQ(h[4].t, float(3.0 + depth * (1.0 + eps)));
  for (const auto& x : h) EXPECT_EQ(x.hit, 1u);
}

// The closest hit equals the minimum of t_hit over all accepted leaves of the ray's cut (§8.6), computed here by
// brute force with the spec's per-leaf rule; the network answers come from segment_query.
void brute_force(Runtime& rt, const Bundle& bundle, const Batch& b, std::vector<nbvh_hit>& out) {
  const ModelHeader& m = bundle.model();
  const Node* nodes = bundle.nodes();
  const std::size_t n = b.tmin.size();
  out.assign(n, nbvh_hit{kInf, {0, 0, 0}, {0, 0, 0}, 0});
  for (std::size_t r = 0; r < n; ++r) {
    double o[3], d[3], inv[3];
    for (int k = 0; k < 3; ++k) {
      o[k] = b.o[3 * r + k];
      d[k] = b.d[3 * r + k];
      inv[k] = 1.0 / (std::fabs(d[k]) < 1e-30 ? std::copysign(1e-30, d[k]) : d[k]);
    }
    const double tmin = b.tmin[r], tmax = b.tmax[r];
    double best = kInf;
    std::vector<std::uint32_t> stack{0};
    while (!stack.empty()) {
      const std::uint32_t node = stack.back();
      stack.pop_back();
      double t0 = -INFINITY, t1 = INFINITY;
      for (int k = 0; k < 3; ++k) {
        const double a = (nodes[node].bmin[k] - o[k]) * inv[k], c = (nodes[node].bmax[k] - o[k]) * inv[k];
        t0 = std::max(t0, std::min(a, c));
        t1 = std::min(t1, std::max(a, c));
      }
      if (!(t0 <= t1 && t1 >= tmin && t0 <= tmax)) continue;
      const std::uint32_t c = nodes[node].child;
      if (c != 0 && nodes[c].lod <= b.lod[r]) {
        stack.push_back(c);
        stack.push_back(c + 1);
        continue;
      }
      const bool inside = t0 < tmin;
      float e[3], x[3];
      for (int k = 0; k < 3; ++k) {
        e[k] = float(o[k] + (inside ? t1 : t0) * d[k]);
        x[k] = float(o[k] + (inside ? t0 : t1) * d[k]);
      }
      float vis, depth, normal[3], albedo[3];
      rt.segment_query(e, x, 1, {&vis, &depth, normal, albedo});
      const double len = t1 - t0;
      const double norm = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      const double step = double(depth) * (len + double(m.depth_epsilon) / norm);
      const double t_hit = inside ? t1 - step : t0 + step;
      if (vis > 0.5f && t_hit >= tmin && t_hit <= tmax && t_hit < best &&
          (!inside || t_hit - tmin >= double(m.self_hit_guard) * len)) {
        best = t_hit;
        out[r].hit = 1;
        out[r].t = float(t_hit);
        std::copy(normal, normal + 3, out[r].normal);
        std::copy(albedo, albedo + 3, out[r].albedo);
      }
    }
  }
}

Batch random_rays(std::mt19937& rng, std::size_t n, int lod_count) {
  std::uniform_real_distribution<float> u(-2.2f, 2.2f), unit(-1, 1), scale(0.3f, 3.0f), chance(0, 1);
  Batch b;
  for (std::size_t i = 0; i < n; ++i) {
    std::array<float, 3> o{u(rng), u(rng), u(rng)}, target{unit(rng), unit(rng), unit(rng)}, d;
    const float s = scale(rng);
    for (int k = 0; k < 3; ++k) d[k] = (target[k] - o[k]) * s;
    if (chance(rng) < 0.1f) d[int(rng() % 3)] = 0;  // axis-parallel components
    const float t0 = chance(rng) < 0.3f ? chance(rng) * 0.5f : 0.0f;
    const float t1 = chance(rng) < 0.3f ? t0 + chance(rng) * 2.0f : kInf;
    b.add(o, d, t0, t1, std::int32_t(rng() % lod_count));
  }
  return b;
}

TEST(Traversal, EqualsTheBruteForceOnRandomTrees) {
  std::mt19937 rng(2024);
  int hits = 0, total = 0, inside_hits = 0;
  for (int tree = 0; tree < 6; ++tree) {
    ModelSpec m = wide_model();
    m.lod_count = 3;
    m.hidden = 1 + tree % 2;
    const auto nodes = random_tree(rng, 20 + 10 * tree, {5, 12});
    auto tensors = random_tensors(m, rng, 1.0f);
    const auto file = build_bundle(m, nodes, tensors);
    Bundle bundle = Bundle::decode(file.data(), file.size());
    auto rt = runtime(file, 2);
    const Batch b = random_rays(rng, 1500, 3);
    const auto got = closest(*rt, b);
    std::vector<nbvh_hit> want;
    brute_force(*rt, bundle, b, want);
    for (std::size_t r = 0; r < want.size(); ++r) {
      ASSERT_EQ(got[r].hit, want[r].hit) << "tree " << tree << " ray " << r;
      EXPECT_EQ(got[r].t, want[r].t) << "tree " << tree << " ray " << r;
      for (int k = 0; k < 3; ++k) {
        EXPECT_EQ(got[r].normal[k], want[r].normal[k]);
        EXPECT_EQ(got[r].albedo[k], want[r].albedo[k]);
      }
      hits += got[r].hit;
      ++total;
      // Count hits of rays whose origin is inside the root box (the reversed-chord path).
      bool in = true;
      for (int k = 0; k < 3; ++k) in = in && b.o[3 * r + k] > nodes[0].bmin[k] && b.o[3 * r + k] < nodes[0].bmax[k];
      inside_hits += in && got[r].hit;
    }
    // Any-hit agrees with closest hit.
    std::vector<std::uint8_t> occ(b.tmin.size());
    rt->occluded(b.rays(), occ.data());
    for (std::size_t r = 0; r < occ.size(); ++r) EXPECT_EQ(occ[r], got[r].hit) << r;
  }
  EXPECT_GT(hits, total / 10);
  EXPECT_LT(hits, total);
  EXPECT_GT(inside_hits, 20);
}

TEST(Traversal, ThreadsAndModesGiveIdenticalAnswers) {
  std::mt19937 rng(99);
  ModelSpec m = wide_model();
  m.lod_count = 2;
  const auto nodes = random_tree(rng, 60, {20});
  const auto file = build_bundle(m, nodes, random_tensors(m, rng, 1.0f));
  const Batch b = random_rays(rng, 20000, 2);
  auto one = runtime(file, 1), two = runtime(file, 2), four = runtime(file, 4), fp32 = runtime(file, 2, true);
  EXPECT_EQ(two->threads(), 2u);
  const auto a = closest(*one, b), c = closest(*two, b), d = closest(*four, b), e = closest(*fp32, b);
  ASSERT_EQ(a.size(), c.size());
  int diff32 = 0;
  for (std::size_t r = 0; r < a.size(); ++r) {
    EXPECT_EQ(std::memcmp(&a[r], &c[r], sizeof(nbvh_hit)), 0) << r;
    EXPECT_EQ(std::memcmp(&a[r], &d[r], sizeof(nbvh_hit)), 0) << r;
    // fp32 weights hold the same values as the fp16 ones: same answers up to accumulation order.
    if (a[r].hit != e[r].hit) {
      ++diff32;
    } else if (a[r].hit) {
      EXPECT_NEAR(a[r].t, e[r].t, 1e-3f * (1 + std::fabs(a[r].t)));
    }
  }
  EXPECT_LE(diff32, 2);
  // Sub-batches give the same answers as the whole batch.
  Batch part;
  for (std::size_t r = 5000; r < 5100; ++r)
    part.add({b.o[3 * r], b.o[3 * r + 1], b.o[3 * r + 2]}, {b.d[3 * r], b.d[3 * r + 1], b.d[3 * r + 2]}, b.tmin[r],
             b.tmax[r], b.lod[r]);
  const auto p = closest(*two, part);
  for (std::size_t r = 0; r < 100; ++r) EXPECT_EQ(std::memcmp(&p[r], &a[5000 + r], sizeof(nbvh_hit)), 0);
}

// Queries from several threads on one handle run side by side (the pool for one, a solo scratch for each other)
// and give the answers of one query alone, closest hit, any hit and segments alike.
TEST(Traversal, ConcurrentQueriesOnOneHandle) {
  std::mt19937 rng(5);
  ModelSpec m = wide_model();
  const auto nodes = random_tree(rng, 40, {16});
  const auto file = build_bundle(m, nodes, random_tensors(m, rng, 1.0f));
  const Batch b = random_rays(rng, 3000, 1);
  for (unsigned pool_threads : {1u, 2u}) {
    auto rt = runtime(file, pool_threads);
    const auto want = closest(*rt, b);
    std::vector<std::thread> callers;
    std::atomic<int> mismatches{0};
    for (int c = 0; c < 6; ++c)
      callers.emplace_back([&, c] {
        for (int k = 0; k < 5; ++k) {
          if ((c + k) % 2) {
            const auto got = closest(*rt, b);
            for (std::size_t r = 0; r < got.size(); ++r)
              if (std::memcmp(&got[r], &want[r], sizeof(nbvh_hit)) != 0) ++mismatches;
          } else {
            std::vector<std::uint8_t> occ(b.tmin.size());
            rt->occluded(b.rays(), occ.data());
            for (std::size_t r = 0; r < occ.size(); ++r)
              if (occ[r] != want[r].hit) ++mismatches;
          }
        }
      });
    for (std::thread& t : callers) t.join();
    EXPECT_EQ(mismatches.load(), 0) << "pool of " << pool_threads;
  }
}

TEST(Traversal, InvalidRaysMissAndDefaultsApply) {
  ModelSpec m = wide_model();
  m.lod_count = 2;
  std::vector<Node> nodes(3);
  nodes[0] = Node{{-1, -1, -1}, {1, 1, 1}, 1, 0, 0, 0};
  nodes[1] = Node{{-1, -1, -1}, {0, 1, 1}, 0, 1, 0, 0};
  nodes[2] = Node{{0, -1, -1}, {1, 1, 1}, 0, 1, 0, 0};
  const auto file = build_bundle(m, nodes, constant_network(m, 3.0f, 0.0f));
  auto rt = runtime(file, 2);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  Batch b;
  b.add({-3, 0, 0}, {1, 0.01f, 0.02f});  // a valid ray that hits
  b.add({nan, 0, 0}, {1, 0, 0});
  b.add({-3, 0, 0}, {kInf, 0, 0});
  b.add({-3, 0, 0}, {0, 0, 0});
  b.add({-3, 0, 0}, {1, 0.01f, 0.02f}, nan);
  b.add({-3, 0, 0}, {1, 0.01f, 0.02f}, 0, nan);
  b.add({-3, 0, 0}, {1, 0.01f, 0.02f}, 5, 1);  // empty interval
  b.add({-3, 0, 0}, {1e-35f, 0, 0});           // tiny but nonzero direction: valid
  b.lod.assign(b.lod.size(), 1);
  const auto h = closest(*rt, b);
  EXPECT_EQ(h[0].hit, 1u);
  for (int i = 1; i <= 6; ++i) {
    EXPECT_EQ(h[i].hit, 0u) << i;
    EXPECT_EQ(h[i].t, kInf);
  }
  // Null tmin/tmax/lods mean 0, +inf and the finest LoD.
  Rays defaults{b.o.data(), b.d.data(), nullptr, nullptr, nullptr, 1};
  nbvh_hit dh;
  rt->closest_hit(defaults, &dh);
  EXPECT_EQ(std::memcmp(&dh, &h[0], sizeof dh), 0);
  // Arguments.
  std::vector<std::int32_t> bad = {2};
  Rays wrong{b.o.data(), b.d.data(), nullptr, nullptr, bad.data(), 1};
  try {
    rt->closest_hit(wrong, &dh);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::invalid_argument);
    EXPECT_NE(std::string(e.what()).find("lod must be in 0..1"), std::string::npos);
  }
  bad[0] = -1;
  EXPECT_THROW(rt->closest_hit(wrong, &dh), Error);
  EXPECT_THROW(rt->closest_hit({nullptr, b.d.data(), nullptr, nullptr, nullptr, 1}, &dh), Error);
  EXPECT_NO_THROW(rt->closest_hit({nullptr, nullptr, nullptr, nullptr, nullptr, 0}, nullptr));
}

TEST(Traversal, DeepDegenerateTree) {
  // A chain 2000 levels deep (each node splits into a leaf and the rest): the stack grows with the depth and the
  // chunking adapts; results still equal the brute force.
  ModelSpec m = wide_model();
  m.lod_count = 1;
  const int depth = 2000;
  std::vector<Node> nodes(2 * depth + 1);
  for (int i = 0; i <= depth; ++i) {
    const std::size_t at = i == 0 ? 0 : 2 * std::size_t(i);  // chain node i at 2i; its leaf sibling at 2i - 1
    const float lo = -1.5f + 3.0f * float(i) / float(depth);
    nodes[at] = Node{{lo, -1, -1}, {1.5f, 1, 1}, i < depth ? std::uint32_t(2 * i + 1) : 0u, 0, 0, 0};
    if (i > 0) nodes[2 * std::size_t(i) - 1] = Node{{lo - 0.01f, -0.5f, -0.5f}, {lo, 0.5f, 0.5f}, 0, 0, 0, 0};
  }
  // Children must be contained: widen chain nodes to include their leaf sibling's box.
  for (int i = depth - 1; i >= 0; --i) {
    const std::size_t at = i == 0 ? 0 : 2 * std::size_t(i);
    const std::uint32_t c = nodes[at].child;
    for (int k = 0; k < 3; ++k) {
      nodes[at].bmin[k] = std::min({nodes[at].bmin[k], nodes[c].bmin[k], nodes[c + 1].bmin[k]});
      nodes[at].bmax[k] = std::max({nodes[at].bmax[k], nodes[c].bmax[k], nodes[c + 1].bmax[k]});
    }
  }
  std::mt19937 rng(3);
  const auto file = build_bundle(m, nodes, random_tensors(m, rng, 1.0f));
  auto rt = runtime(file, 2);
  Bundle bundle = Bundle::decode(file.data(), file.size());
  const Batch b = random_rays(rng, 300, 1);
  const auto got = closest(*rt, b);
  std::vector<nbvh_hit> want;
  brute_force(*rt, bundle, b, want);
  for (std::size_t r = 0; r < want.size(); ++r) {
    EXPECT_EQ(got[r].hit, want[r].hit) << r;
    EXPECT_EQ(got[r].t, want[r].t) << r;
  }
}

}  // namespace
}  // namespace nbvh::test
