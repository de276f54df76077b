// Native first-leaf traversal for the trainer's sampler: for each ray, the first cut leaf reached in
// near-child-first order, and that leaf box's full chord. Semantics are exactly those of
// nbvh.client.query.traversal.first_leaf (the numpy reference, tested against this).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <emmintrin.h>  // SSE2: part of baseline x86-64

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <vector>

#include "common/parallel_for.hpp"

namespace py = pybind11;

namespace {

using f64 = double;
template <typename T>
using Array = py::array_t<T, py::array::c_style | py::array::forcecast>;

struct Tree {
  const float* bmin;
  const float* bmax;
  const int64_t* child;
  const int64_t* lod;
  int64_t size;
  // Each node's box widened to double once per call, [lo x y z, hi x y z]: the slab tests read one 48-byte record
  // instead of converting six floats from two arrays at every visit (the same doubles, so the same results).
  std::vector<f64> box;
  // The same boxes of each pair of siblings c, c + 1 (stored at c), axis-interleaved for a two-lane slab test:
  // [lo_x(c), lo_x(c+1), lo_y(c), lo_y(c+1), lo_z.., hi_x.., hi_y.., hi_z..].
  std::vector<f64> pair;
};

inline void slab(const Tree& tree, int64_t node, const f64 o[3], const f64 inv[3], f64& t0, f64& t1) {
  const f64* b = tree.box.data() + 6 * node;
  t0 = -std::numeric_limits<f64>::infinity();
  t1 = std::numeric_limits<f64>::infinity();
  for (int a = 0; a < 3; ++a) {
    const f64 lo = (b[a] - o[a]) * inv[a];
    const f64 hi = (b[3 + a] - o[a]) * inv[a];
    t0 = std::max(t0, std::min(lo, hi));
    t1 = std::min(t1, std::max(lo, hi));
  }
}

inline bool is_leaf(const Tree& tree, int64_t node, int64_t lod) {
  const int64_t c = tree.child[node];
  return c == 0 || tree.lod[c] > lod;
}

// slab() of both siblings c and c + 1 at once, lane 0 for c: the same operations per lane, and SSE2's min / max
// take their operands in the order that makes them std::min / std::max exactly (NaN and signed zeros included),
// so each lane's interval is bit for bit slab()'s.
inline void slab2(const Tree& tree, int64_t c, const f64 o[3], const f64 inv[3], f64& a0, f64& a1, f64& b0, f64& b1) {
  const f64* b = tree.pair.data() + 12 * c;
  __m128d t0 = _mm_set1_pd(-std::numeric_limits<f64>::infinity());
  __m128d t1 = _mm_set1_pd(std::numeric_limits<f64>::infinity());
  for (int a = 0; a < 3; ++a) {
    const __m128d oa = _mm_set1_pd(o[a]), ia = _mm_set1_pd(inv[a]);
    const __m128d lo = _mm_mul_pd(_mm_sub_pd(_mm_loadu_pd(b + 2 * a), oa), ia);
    const __m128d hi = _mm_mul_pd(_mm_sub_pd(_mm_loadu_pd(b + 6 + 2 * a), oa), ia);
    // std::min(lo, hi) is (hi < lo ? hi : lo), which is _mm_min_pd(hi, lo); std::max(lo, hi) likewise.
    const __m128d near = _mm_min_pd(hi, lo), far = _mm_max_pd(hi, lo);
    t0 = _mm_max_pd(near, t0);  // std::max(t0, near)
    t1 = _mm_min_pd(far, t1);   // std::min(t1, far)
  }
  alignas(16) f64 lo_t[2], hi_t[2];
  _mm_store_pd(lo_t, t0);
  _mm_store_pd(hi_t, t1);
  a0 = lo_t[0], a1 = hi_t[0], b0 = lo_t[1], b1 = hi_t[1];
}

// The first leaf (in near-child-first order) that ray (o, inv) enters at or after tmin, for the ray's LoD; -1 when
// it misses every leaf. The stack is the caller's, reused across rays.
inline int64_t first_leaf_of(const Tree& tree, const f64 o[3], const f64 inv[3], int64_t lod, f64 tmin,
                             std::vector<int64_t>& stack, f64& t0, f64& t1) {
  size_t sp = 0;
  auto push = [&](int64_t node, f64 a, f64 b) {
    if (a <= b && b >= tmin) {
      if (sp == stack.size()) stack.resize(2 * sp);
      stack[sp++] = node;
    }
  };
  f64 a, b;
  slab(tree, 0, o, inv, a, b);
  push(0, a, b);
  while (sp > 0) {
    const int64_t node = stack[--sp];
    if (is_leaf(tree, node, lod)) {
      slab(tree, node, o, inv, t0, t1);
      return node;
    }
    const int64_t c = tree.child[node];
    f64 a0, a1, b0, b1;
    slab2(tree, c, o, inv, a0, a1, b0, b1);
    if (std::max(a0, tmin) <= std::max(b0, tmin)) {  // left is near: push right (far) first
      push(c + 1, b0, b1);
      push(c, a0, a1);
    } else {
      push(c, a0, a1);
      push(c + 1, b0, b1);
    }
  }
  t0 = t1 = std::numeric_limits<f64>::quiet_NaN();
  return -1;
}

inline void inverse(const f64 d[3], f64 inv[3]) {
  for (int a = 0; a < 3; ++a) inv[a] = 1.0 / (std::fabs(d[a]) < 1e-30 ? std::copysign(1e-30, d[a]) : d[a]);
}

Tree checked_tree(const Array<float>& bmin, const Array<float>& bmax, const Array<int64_t>& child,
                  const Array<int64_t>& node_lod) {
  const int64_t m = child.shape(0);
  if (bmin.shape(0) != m || bmax.shape(0) != m || node_lod.shape(0) != m || m < 1)
    throw std::invalid_argument("tree arrays disagree in length");
  Tree tree{bmin.data(),
            bmax.data(),
            child.data(),
            node_lod.data(),
            m,
            std::vector<f64>(static_cast<size_t>(6 * m)),
            std::vector<f64>(static_cast<size_t>(12 * m))};
  for (int64_t i = 0; i < m; ++i) {
    const int64_t c = tree.child[i];
    if (c != 0 && (c <= i || c + 1 >= m)) throw std::invalid_argument("child index out of range");
    for (int a = 0; a < 3; ++a) {
      tree.box[6 * i + a] = tree.bmin[3 * i + a];
      tree.box[6 * i + 3 + a] = tree.bmax[3 * i + a];
    }
  }
  for (int64_t i = 0; i < m; ++i) {
    const int64_t c = tree.child[i];
    if (c == 0) continue;
    for (int s = 0; s < 2; ++s)
      for (int a = 0; a < 3; ++a) {
        tree.pair[12 * c + 2 * a + s] = tree.bmin[3 * (c + s) + a];
        tree.pair[12 * c + 6 + 2 * a + s] = tree.bmax[3 * (c + s) + a];
      }
  }
  return tree;
}

py::tuple first_leaf(Array<float> bmin, Array<float> bmax, Array<int64_t> child, Array<int64_t> node_lod,
                     Array<f64> origins, Array<f64> directions, Array<int64_t> lods, f64 tmin, int threads) {
  const int64_t n = origins.shape(0);
  const Tree tree = checked_tree(bmin, bmax, child, node_lod);
  if (directions.shape(0) != n || lods.shape(0) != n) throw std::invalid_argument("ray arrays disagree in length");
  py::array_t<int64_t> leaf_arr(n);
  py::array_t<f64> t0_arr(n), t1_arr(n);
  int64_t* leaf = leaf_arr.mutable_data();
  f64* out0 = t0_arr.mutable_data();
  f64* out1 = t1_arr.mutable_data();
  const f64* O = origins.data();
  const f64* D = directions.data();
  const int64_t* L = lods.data();
  {
    py::gil_scoped_release release;
    auto work = [&](int64_t begin, int64_t end) {
      std::vector<int64_t> stack(2 * 128 + 2);
      for (int64_t r = begin; r < end; ++r) {
        f64 inv[3];
        inverse(D + 3 * r, inv);
        leaf[r] = first_leaf_of(tree, O + 3 * r, inv, L[r], tmin, stack, out0[r], out1[r]);
      }
    };
    const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n / 4096 + 1)));
    nbvh::parallel_for(static_cast<size_t>(n), workers, work);
  }
  return py::make_tuple(leaf_arr, t0_arr, t1_arr);
}

// Counter-based random numbers: ray i of a stream draws from splitmix64 seeded by (seed, i), so any ray can be
// regenerated alone and the result never depends on how rays are split among threads.
struct RayRng {
  uint64_t state;
  RayRng(uint64_t seed, uint64_t index) : state(seed * 0x9E3779B97F4A7C15ull ^ (index + 0x632BE59BD9B4E019ull)) {
    next();
  }
  uint64_t next() {
    uint64_t z = (state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  f64 uniform() { return static_cast<f64>(next() >> 11) * 0x1.0p-53; }
};

constexpr f64 kPi = 3.14159265358979323846;

struct RayBox {
  f64 centre[3];
  f64 half[3];        // the scaled box origins are drawn from
  f64 asset_half[3];  // the asset's own box, aimed at by outside rays
  f64 outside_fraction;
  f64 outside_radius;
};

inline void unit_sphere(RayRng& rng, f64 v[3]) {
  const f64 z = 2.0 * rng.uniform() - 1.0, phi = 2.0 * kPi * rng.uniform();
  const f64 r = std::sqrt(std::max(0.0, 1.0 - z * z));
  v[0] = r * std::cos(phi), v[1] = r * std::sin(phi), v[2] = z;
}

// The training distribution. The recipe's rays: origin uniform in the scaled asset box, direction uniform on the
// sphere. With outside_fraction > 0, that share of rays comes from outside like a camera's: origin uniform on a
// sphere of outside_radius about the centre, aimed at a point uniform in the asset box. Then the LoD (uniform in
// 0..max_lod) and the uniform that decides the ray's survival. With outside_fraction == 0 no mode is drawn, so the
// recipe's stream is unchanged.
inline void make_ray(const RayBox& box, uint64_t seed, uint64_t index, int64_t max_lod, f64 o[3], f64 d[3],
                     int64_t& lod, f64& keep) {
  RayRng rng(seed, index);
  if (box.outside_fraction > 0.0 && rng.uniform() < box.outside_fraction) {
    f64 s[3], target[3], len = 0.0;
    unit_sphere(rng, s);
    for (int a = 0; a < 3; ++a) {
      o[a] = box.centre[a] + box.outside_radius * s[a];
      target[a] = box.centre[a] + (2.0 * rng.uniform() - 1.0) * box.asset_half[a];
      d[a] = target[a] - o[a];
      len += d[a] * d[a];
    }
    len = std::sqrt(len);
    for (int a = 0; a < 3; ++a) d[a] /= len;
  } else {
    for (int a = 0; a < 3; ++a) o[a] = box.centre[a] + (2.0 * rng.uniform() - 1.0) * box.half[a];
    unit_sphere(rng, d);
  }
  lod = std::min<int64_t>(max_lod, static_cast<int64_t>(rng.uniform() * static_cast<f64>(max_lod + 1)));
  keep = rng.uniform();
}

RayBox ray_box(const Array<f64>& lo, const Array<f64>& hi, f64 box_scale, f64 outside_fraction, f64 outside_distance) {
  if (lo.size() != 3 || hi.size() != 3) throw std::invalid_argument("bounds must be two 3-vectors");
  if (!(outside_fraction >= 0.0 && outside_fraction <= 1.0))
    throw std::invalid_argument("outside_fraction must be in [0, 1]");
  if (outside_fraction > 0.0 && !(outside_distance > 1.0))
    throw std::invalid_argument("outside_distance must be > 1 (outside the asset's bounding sphere)");
  RayBox box;
  f64 radius2 = 0.0;
  for (int a = 0; a < 3; ++a) {
    box.centre[a] = 0.5 * (lo.data()[a] + hi.data()[a]);
    box.asset_half[a] = 0.5 * (hi.data()[a] - lo.data()[a]);
    box.half[a] = box.asset_half[a] * box_scale;
    radius2 += box.asset_half[a] * box.asset_half[a];
  }
  box.outside_fraction = outside_fraction;
  box.outside_radius = outside_distance * std::sqrt(radius2);
  return box;
}

// Rays [start, start + n) of a stream, so tests can regenerate any ray the sampler drew.
py::tuple training_rays(Array<f64> lo, Array<f64> hi, f64 box_scale, int64_t max_lod, uint64_t seed, uint64_t start,
                        int64_t n, f64 outside_fraction, f64 outside_distance) {
  const RayBox box = ray_box(lo, hi, box_scale, outside_fraction, outside_distance);
  py::array_t<f64> o_arr({n, int64_t{3}}), d_arr({n, int64_t{3}}), keep_arr(n);
  py::array_t<int64_t> lod_arr(n);
  for (int64_t i = 0; i < n; ++i)
    make_ray(box, seed, start + static_cast<uint64_t>(i), max_lod, o_arr.mutable_data() + 3 * i,
             d_arr.mutable_data() + 3 * i, lod_arr.mutable_data()[i], keep_arr.mutable_data()[i]);
  return py::make_tuple(o_arr, d_arr, lod_arr, keep_arr);
}

// Fills a batch of training segments: rays of the stream from `start` on, each the first cut leaf it enters,
// kept with probability survival[leaf]. Rays are drawn in chunks, chunks in rounds; a round's chunks are used in
// index order and the unused rest of the last round is skipped, so the batch depends on (seed, start) only.
// Every chunk of a round is traced, also those after the one that completes the batch: the round's acceptance
// sizes the next round, and so where the stream continues. (Skipping the unneeded chunks would save about 10 %
// of the rays, but it moves the stream, hence every bundle: tests/client/runtime/test_secondary_rays.py's speckle
// bound depends on its one bundle's draw.)
py::tuple draw_segments(Array<float> bmin, Array<float> bmax, Array<int64_t> child, Array<int64_t> node_lod,
                        Array<f64> survival, Array<f64> lo, Array<f64> hi, f64 box_scale, int64_t max_lod,
                        int64_t batch, uint64_t seed, uint64_t start, f64 acceptance_hint, int threads,
                        f64 outside_fraction, f64 outside_distance) {
  const Tree tree = checked_tree(bmin, bmax, child, node_lod);
  if (survival.shape(0) != tree.size) throw std::invalid_argument("survival needs one value per cut node");
  if (batch < 1) throw std::invalid_argument("batch must be positive");
  const RayBox box = ray_box(lo, hi, box_scale, outside_fraction, outside_distance);
  const f64* S = survival.data();
  constexpr int64_t kChunk = 2048;
  struct Kept {
    float entry[3], exit[3];
    int64_t leaf, lod;
    uint64_t ray;
  };
  std::vector<Kept> kept;
  kept.reserve(static_cast<size_t>(batch));
  uint64_t next = start;
  int64_t drawn = 0;
  f64 acceptance = std::min(1.0, std::max(acceptance_hint, 1e-3));
  {
    py::gil_scoped_release release;
    while (static_cast<int64_t>(kept.size()) < batch) {
      const int64_t needed = batch - static_cast<int64_t>(kept.size());
      const int64_t chunks = std::min<int64_t>(
          4096, std::max<int64_t>(4, static_cast<int64_t>(std::ceil(1.1 * needed / acceptance / kChunk))));
      std::vector<std::vector<Kept>> out(static_cast<size_t>(chunks));
      auto work = [&](int64_t begin, int64_t end) {
        std::vector<int64_t> stack(2 * 128 + 2);
        for (int64_t c = begin; c < end; ++c) {
          auto& dst = out[static_cast<size_t>(c)];
          for (int64_t k = 0; k < kChunk; ++k) {
            f64 o[3], d[3], inv[3], t0, t1, keep;
            int64_t lod;
            const uint64_t ray = next + static_cast<uint64_t>(c * kChunk + k);
            make_ray(box, seed, ray, max_lod, o, d, lod, keep);
            inverse(d, inv);
            const int64_t leaf = first_leaf_of(tree, o, inv, lod, 0.0, stack, t0, t1);
            if (leaf < 0 || !(t1 - t0 > 0) || !(keep < S[leaf])) continue;
            Kept s;
            for (int a = 0; a < 3; ++a) {
              s.entry[a] = static_cast<float>(o[a] + t0 * d[a]);
              s.exit[a] = static_cast<float>(o[a] + t1 * d[a]);
            }
            s.leaf = leaf, s.lod = lod, s.ray = ray;
            dst.push_back(s);
          }
        }
      };
      const int workers = std::max(1, std::min<int>(threads, static_cast<int>(chunks)));
      nbvh::parallel_for(static_cast<size_t>(chunks), workers, work);
      int64_t found = 0;
      for (const auto& part : out) {
        found += static_cast<int64_t>(part.size());
        for (const auto& s : part) {
          if (static_cast<int64_t>(kept.size()) == batch) break;
          kept.push_back(s);
        }
      }
      next += static_cast<uint64_t>(chunks * kChunk);
      drawn += chunks * kChunk;
      acceptance = std::max(1e-4, static_cast<f64>(found) / static_cast<f64>(chunks * kChunk));
      if (found == 0 && drawn > 64 * batch + (int64_t{1} << 26))
        throw std::runtime_error("no training ray enters a leaf of the cut that survives (empty or degenerate cut)");
    }
  }
  py::array_t<float> entry({batch, int64_t{3}}), exit_({batch, int64_t{3}});
  py::array_t<int64_t> leaf(batch), lods(batch);
  py::array_t<uint64_t> rays(batch);
  for (int64_t i = 0; i < batch; ++i) {
    const Kept& s = kept[static_cast<size_t>(i)];
    for (int a = 0; a < 3; ++a) {
      entry.mutable_data()[3 * i + a] = s.entry[a];
      exit_.mutable_data()[3 * i + a] = s.exit[a];
    }
    leaf.mutable_data()[i] = s.leaf;
    lods.mutable_data()[i] = s.lod;
    rays.mutable_data()[i] = s.ray;
  }
  return py::make_tuple(entry, exit_, leaf, lods, rays, drawn, next, acceptance);
}

}  // namespace

PYBIND11_MODULE(_first_leaf_cpu, mod) {
  mod.doc() = "Native first-leaf traversal of a cut BVH and the trainer's segment sampler.";
  mod.def("first_leaf", &first_leaf, py::arg("bmin"), py::arg("bmax"), py::arg("child"), py::arg("lod"),
          py::arg("origins"), py::arg("directions"), py::arg("lods"), py::arg("tmin"), py::arg("threads"));
  mod.def("training_rays", &training_rays, py::arg("lo"), py::arg("hi"), py::arg("box_scale"), py::arg("max_lod"),
          py::arg("seed"), py::arg("start"), py::arg("n"), py::arg("outside_fraction") = 0.0,
          py::arg("outside_distance") = 2.0);
  mod.def("draw_segments", &draw_segments, py::arg("bmin"), py::arg("bmax"), py::arg("child"), py::arg("lod"),
          py::arg("survival"), py::arg("lo"), py::arg("hi"), py::arg("box_scale"), py::arg("max_lod"), py::arg("batch"),
          py::arg("seed"), py::arg("start"), py::arg("acceptance_hint"), py::arg("threads"),
          py::arg("outside_fraction") = 0.0, py::arg("outside_distance") = 2.0);
}
