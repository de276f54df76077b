// Fused CPU kernels of the multiresolution hash encoding (forward and table gradient).
//
// PyTorch's element-wise composition of the encoding touches every (point, level, corner) value about twenty
// times; on a memory-bound 2-core machine that dominates a training step. These kernels compute the 8 corner
// indices and trilinear weights in registers, once. The index rule is the one of docs/bundle-format.md and must
// stay identical to nbvh.worker.engine.model.HashGrid.corner_indices and to the ONNX export.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <thread>
#include <vector>

namespace py = pybind11;

namespace {

constexpr uint64_t kPrime1 = 2654435761ull;
constexpr uint64_t kPrime2 = 805459861ull;

struct Level {
  int64_t resolution;
  int64_t offset;
  bool dense;
};

struct Corners {
  int64_t index[8];
  float weight[8];
};

inline void corners_of(const float* p, const Level& level, uint64_t mask, Corners& out) {
  const float scale = static_cast<float>(level.resolution - 1);
  int64_t base[3];
  float frac[3];
  for (int a = 0; a < 3; ++a) {
    const float x = std::min(std::max(p[a], 0.0f), 1.0f) * scale;
    float cell = std::floor(x);
    cell = std::max(std::min(cell, static_cast<float>(level.resolution - 2)), 0.0f);
    base[a] = static_cast<int64_t>(cell);
    frac[a] = x - cell;
  }
  const int64_t r = level.resolution;
  for (int c = 0; c < 8; ++c) {
    const int64_t cx = base[0] + (c & 1), cy = base[1] + ((c >> 1) & 1), cz = base[2] + ((c >> 2) & 1);
    int64_t idx;
    if (level.dense) {
      idx = cx + cy * r + cz * r * r;
    } else {
      const uint64_t h = static_cast<uint64_t>(cx) ^ (static_cast<uint64_t>(cy) * kPrime1) ^
                         (static_cast<uint64_t>(cz) * kPrime2);
      idx = static_cast<int64_t>(h & mask);
    }
    out.index[c] = idx + level.offset;
    out.weight[c] = ((c & 1) ? frac[0] : 1.0f - frac[0]) * (((c >> 1) & 1) ? frac[1] : 1.0f - frac[1]) *
                    (((c >> 2) & 1) ? frac[2] : 1.0f - frac[2]);
  }
}

std::vector<Level> read_levels(const py::array_t<int64_t, py::array::c_style>& levels) {
  if (levels.ndim() != 2 || levels.shape(1) != 3) throw std::invalid_argument("levels must be (L, 3) int64");
  std::vector<Level> out;
  auto v = levels.unchecked<2>();
  for (py::ssize_t l = 0; l < levels.shape(0); ++l) out.push_back({v(l, 0), v(l, 1), v(l, 2) != 0});
  return out;
}

template <typename Fn>
void parallel_for(int64_t n, int threads, Fn&& fn) {
  threads = std::max(1, std::min<int>(threads, static_cast<int>(n)));
  if (threads == 1) {
    fn(0, n, 0);
    return;
  }
  std::vector<std::thread> pool;
  const int64_t chunk = (n + threads - 1) / threads;
  for (int t = 0; t < threads; ++t) {
    const int64_t begin = t * chunk, end = std::min(n, begin + chunk);
    if (begin >= end) break;
    pool.emplace_back([&fn, begin, end, t] { fn(begin, end, t); });
  }
  for (auto& th : pool) th.join();
}

// features[m, l*F + f] = sum_c w_c * table[index_c, f]
void encode_forward(py::array_t<float, py::array::c_style | py::array::forcecast> points,
                    py::array_t<float, py::array::c_style> table,
                    py::array_t<int64_t, py::array::c_style> levels_arr, int log2_table, int threads,
                    py::array_t<float, py::array::c_style> features) {
  const auto levels = read_levels(levels_arr);
  const int64_t m = points.shape(0), n_levels = static_cast<int64_t>(levels.size()), F = table.shape(1);
  const int64_t entries = table.shape(0);
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (M, 3)");
  if (features.shape(0) != m || features.shape(1) != n_levels * F) throw std::invalid_argument("features shape");
  const float* P = points.data();
  const float* T = table.data();
  float* out = features.mutable_data();
  const uint64_t mask = (uint64_t{1} << log2_table) - 1;
  for (const auto& lv : levels)
    if (lv.offset < 0 || lv.offset >= entries) throw std::invalid_argument("level offset outside the table");
  py::gil_scoped_release release;
  parallel_for(m, threads, [&](int64_t begin, int64_t end, int) {
    Corners cs;
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t l = 0; l < n_levels; ++l) {
        corners_of(P + 3 * i, levels[l], mask, cs);
        float* o = out + i * n_levels * F + l * F;
        for (int64_t f = 0; f < F; ++f) o[f] = 0.0f;
        for (int c = 0; c < 8; ++c) {
          const float* row = T + cs.index[c] * F;
          for (int64_t f = 0; f < F; ++f) o[f] += cs.weight[c] * row[f];
        }
      }
    }
  });
}

// grad_table[index_c, f] += w_c * grad[m, l*F + f]. Threads own whole levels (disjoint table rows), so the
// accumulation needs no atomics and its order, hence the result, is deterministic.
void encode_backward(py::array_t<float, py::array::c_style | py::array::forcecast> points,
                     py::array_t<float, py::array::c_style | py::array::forcecast> grad,
                     py::array_t<int64_t, py::array::c_style> levels_arr, int log2_table, int threads,
                     py::array_t<float, py::array::c_style> grad_table) {
  const auto levels = read_levels(levels_arr);
  const int64_t m = points.shape(0), n_levels = static_cast<int64_t>(levels.size()), F = grad_table.shape(1);
  if (grad.shape(0) != m || grad.shape(1) != n_levels * F) throw std::invalid_argument("grad shape");
  const float* P = points.data();
  const float* G = grad.data();
  float* out = grad_table.mutable_data();
  const uint64_t mask = (uint64_t{1} << log2_table) - 1;
  py::gil_scoped_release release;
  const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n_levels)));
  std::vector<std::thread> pool;
  for (int t = 0; t < workers; ++t) {
    pool.emplace_back([&, t] {
      Corners cs;
      for (int64_t l = t; l < n_levels; l += workers) {
        for (int64_t i = 0; i < m; ++i) {
          corners_of(P + 3 * i, levels[l], mask, cs);
          const float* g = G + i * n_levels * F + l * F;
          for (int c = 0; c < 8; ++c) {
            float* row = out + cs.index[c] * F;
            for (int64_t f = 0; f < F; ++f) row[f] += cs.weight[c] * g[f];
          }
        }
      }
    });
  }
  for (auto& th : pool) th.join();
}

}  // namespace

PYBIND11_MODULE(_hashgrid_cpu, mod) {
  mod.doc() = "Fused CPU kernels of the N-BVH multiresolution hash encoding.";
  mod.def("encode_forward", &encode_forward, py::arg("points"), py::arg("table"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("features"));
  mod.def("encode_backward", &encode_backward, py::arg("points"), py::arg("grad"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("grad_table"));
}
