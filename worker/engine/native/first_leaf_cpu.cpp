// Native first-leaf traversal for the trainer's sampler: for each ray, the first cut leaf reached in
// near-child-first order, and that leaf box's full chord. Semantics are exactly those of
// nbvh.client.query.traversal.first_leaf (the numpy reference, tested against this).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <thread>
#include <vector>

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
};

inline void slab(const Tree& tree, int64_t node, const f64 o[3], const f64 inv[3], f64& t0, f64& t1) {
  t0 = -std::numeric_limits<f64>::infinity();
  t1 = std::numeric_limits<f64>::infinity();
  for (int a = 0; a < 3; ++a) {
    const f64 lo = (static_cast<f64>(tree.bmin[3 * node + a]) - o[a]) * inv[a];
    const f64 hi = (static_cast<f64>(tree.bmax[3 * node + a]) - o[a]) * inv[a];
    t0 = std::max(t0, std::min(lo, hi));
    t1 = std::min(t1, std::max(lo, hi));
  }
}

inline bool is_leaf(const Tree& tree, int64_t node, int64_t lod) {
  const int64_t c = tree.child[node];
  return c == 0 || tree.lod[c] > lod;
}

py::tuple first_leaf(Array<float> bmin, Array<float> bmax, Array<int64_t> child, Array<int64_t> node_lod,
                     Array<f64> origins, Array<f64> directions, Array<int64_t> lods, f64 tmin, int threads) {
  const int64_t m = child.shape(0), n = origins.shape(0);
  if (bmin.shape(0) != m || bmax.shape(0) != m || node_lod.shape(0) != m || m < 1)
    throw std::invalid_argument("tree arrays disagree in length");
  if (directions.shape(0) != n || lods.shape(0) != n) throw std::invalid_argument("ray arrays disagree in length");
  const Tree tree{bmin.data(), bmax.data(), child.data(), node_lod.data(), m};
  for (int64_t i = 0; i < m; ++i) {
    const int64_t c = tree.child[i];
    if (c != 0 && (c <= i || c + 1 >= m)) throw std::invalid_argument("child index out of range");
  }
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
      std::vector<f64> stack_t(stack.size());
      for (int64_t r = begin; r < end; ++r) {
        f64 o[3], inv[3];
        for (int a = 0; a < 3; ++a) {
          o[a] = O[3 * r + a];
          const f64 d = D[3 * r + a];
          inv[a] = 1.0 / (std::fabs(d) < 1e-30 ? std::copysign(1e-30, d) : d);
        }
        leaf[r] = -1;
        out0[r] = out1[r] = std::numeric_limits<f64>::quiet_NaN();
        size_t sp = 0;
        auto push = [&](int64_t node, f64 a, f64 b) {
          if (a <= b && b >= tmin) {
            if (sp == stack.size()) {
              stack.resize(2 * sp);
              stack_t.resize(2 * sp);
            }
            stack[sp] = node;
            stack_t[sp++] = std::max(a, tmin);
          }
        };
        f64 a, b;
        slab(tree, 0, o, inv, a, b);
        push(0, a, b);
        while (sp > 0) {
          const int64_t node = stack[--sp];
          if (is_leaf(tree, node, L[r])) {
            leaf[r] = node;
            slab(tree, node, o, inv, out0[r], out1[r]);
            break;
          }
          const int64_t c = tree.child[node];
          f64 a0, a1, b0, b1;
          slab(tree, c, o, inv, a0, a1);
          slab(tree, c + 1, o, inv, b0, b1);
          if (std::max(a0, tmin) <= std::max(b0, tmin)) {  // left is near: push right (far) first
            push(c + 1, b0, b1);
            push(c, a0, a1);
          } else {
            push(c, a0, a1);
            push(c + 1, b0, b1);
          }
        }
      }
    };
    const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n / 4096 + 1)));
    if (workers == 1) {
      work(0, n);
    } else {
      std::vector<std::thread> pool;
      const int64_t chunk = (n + workers - 1) / workers;
      for (int t = 0; t < workers; ++t) {
        const int64_t begin = t * chunk, end = std::min(n, begin + chunk);
        if (begin < end) pool.emplace_back(work, begin, end);
      }
      for (auto& th : pool) th.join();
    }
  }
  return py::make_tuple(leaf_arr, t0_arr, t1_arr);
}

}  // namespace

PYBIND11_MODULE(_first_leaf_cpu, mod) {
  mod.doc() = "Native first-leaf traversal of a cut BVH (trainer sampling).";
  mod.def("first_leaf", &first_leaf, py::arg("bmin"), py::arg("bmax"), py::arg("child"), py::arg("lod"),
          py::arg("origins"), py::arg("directions"), py::arg("lods"), py::arg("tmin"), py::arg("threads"));
}
