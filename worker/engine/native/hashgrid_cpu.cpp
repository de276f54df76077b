// Fused CPU kernels of the multiresolution hash encoding (forward and table gradient).
//
// PyTorch's element-wise composition of the encoding touches every (point, level, corner) value about twenty
// times; on a memory-bound 2-core machine that dominates a training step. These kernels compute the 8 corner
// indices and trilinear weights in registers, once. The index rule is the one of docs/bundle-format.md and must
// stay identical to nbvh.worker.engine.model.HashGrid.corner_indices and to the ONNX export.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cstdint>
#include <stdexcept>
#include <vector>

#include "common/parallel_for.hpp"

namespace py = pybind11;

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;

struct Level {
  int64_t resolution;
  int64_t offset;
  bool dense;
};

struct Corners {
  uint32_t index[8];  // row in the whole table (level offset included); the caller checks it fits 32 bits
  float weight[8];
};

// The hash keeps only the low log2_table (<= 24) bits, and those bits of products and XORs depend only on the
// low bits of the operands, so 32-bit arithmetic gives exactly the 64-bit reference's index.
inline void corners_of(const float* p, const Level& level, uint32_t mask, Corners& out) {
  const float scale = static_cast<float>(level.resolution - 1);
  const float top = static_cast<float>(level.resolution - 2);
  uint32_t base[3];
  float frac[3];
  for (int a = 0; a < 3; ++a) {
    const float x = std::min(std::max(p[a], 0.0f), 1.0f) * scale;
    // x >= 0, so truncation is floor: a conversion instruction instead of a libm call on baseline x86-64.
    const float cell = std::max(std::min(static_cast<float>(static_cast<int32_t>(x)), top), 0.0f);
    base[a] = static_cast<uint32_t>(cell);
    frac[a] = x - cell;
  }
  // Per-axis terms of the index: dense levels add strides, hashed levels XOR prime multiples.
  const uint32_t ix[2] = {base[0], base[0] + 1};
  uint32_t iy[2], iz[2];
  if (level.dense) {
    const uint32_t r = static_cast<uint32_t>(level.resolution);
    iy[0] = base[1] * r, iy[1] = (base[1] + 1) * r;
    iz[0] = base[2] * r * r, iz[1] = (base[2] + 1) * r * r;
  } else {
    iy[0] = base[1] * kPrime1, iy[1] = (base[1] + 1) * kPrime1;
    iz[0] = base[2] * kPrime2, iz[1] = (base[2] + 1) * kPrime2;
  }
  const float wx[2] = {1.0f - frac[0], frac[0]}, wy[2] = {1.0f - frac[1], frac[1]};
  const float wz[2] = {1.0f - frac[2], frac[2]};
  const uint32_t offset = static_cast<uint32_t>(level.offset);
  for (int c = 0; c < 8; ++c) {
    const int bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;
    const uint32_t idx = level.dense ? ix[bx] + iy[by] + iz[bz] : ((ix[bx] ^ iy[by] ^ iz[bz]) & mask);
    out.index[c] = idx + offset;
    out.weight[c] = wx[bx] * wy[by] * wz[bz];
  }
}

// One level of one point: out[f] = sum_c w_c table[index_c, f]; F known at compile time for the common widths.
template <int F>
inline void gather(const float* T, const Corners& cs, float* o) {
  float acc[F] = {};
  for (int c = 0; c < 8; ++c) {
    const float* row = T + static_cast<int64_t>(cs.index[c]) * F;
    const float w = cs.weight[c];
    for (int f = 0; f < F; ++f) acc[f] += w * row[f];
  }
  for (int f = 0; f < F; ++f) o[f] = acc[f];
}

inline void gather_any(const float* T, const Corners& cs, float* o, int64_t F) {
  for (int64_t f = 0; f < F; ++f) o[f] = 0.0f;
  for (int c = 0; c < 8; ++c) {
    const float* row = T + static_cast<int64_t>(cs.index[c]) * F;
    for (int64_t f = 0; f < F; ++f) o[f] += cs.weight[c] * row[f];
  }
}

template <int F>
inline void scatter(float* G, const Corners& cs, const float* g) {
  for (int c = 0; c < 8; ++c) {
    float* row = G + static_cast<int64_t>(cs.index[c]) * F;
    const float w = cs.weight[c];
    for (int f = 0; f < F; ++f) row[f] += w * g[f];
  }
}

inline void scatter_any(float* G, const Corners& cs, const float* g, int64_t F) {
  for (int c = 0; c < 8; ++c) {
    float* row = G + static_cast<int64_t>(cs.index[c]) * F;
    for (int64_t f = 0; f < F; ++f) row[f] += cs.weight[c] * g[f];
  }
}

std::vector<Level> read_levels(const py::array_t<int64_t, py::array::c_style>& levels) {
  if (levels.ndim() != 2 || levels.shape(1) != 3) throw std::invalid_argument("levels must be (L, 3) int64");
  std::vector<Level> out;
  auto v = levels.unchecked<2>();
  for (py::ssize_t l = 0; l < levels.shape(0); ++l) out.push_back({v(l, 0), v(l, 1), v(l, 2) != 0});
  return out;
}

// features[m, l*F + f] = sum_c w_c * table[index_c, f]
void encode_forward(py::array_t<float, py::array::c_style | py::array::forcecast> points,
                    py::array_t<float, py::array::c_style> table, py::array_t<int64_t, py::array::c_style> levels_arr,
                    int log2_table, int threads, py::array_t<float, py::array::c_style> features) {
  const auto levels = read_levels(levels_arr);
  const int64_t m = points.shape(0), n_levels = static_cast<int64_t>(levels.size()), F = table.shape(1);
  const int64_t entries = table.shape(0);
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (M, 3)");
  if (features.shape(0) != m || features.shape(1) != n_levels * F) throw std::invalid_argument("features shape");
  const float* P = points.data();
  const float* T = table.data();
  float* out = features.mutable_data();
  if (log2_table < 1 || log2_table > 24) throw std::invalid_argument("log2_table must be in 1..24");
  const uint32_t mask = (uint32_t{1} << log2_table) - 1;
  if (entries >= (int64_t{1} << 32)) throw std::invalid_argument("table too large for 32-bit rows");
  for (const auto& lv : levels)
    if (lv.offset < 0 || lv.offset >= entries) throw std::invalid_argument("level offset outside the table");
  py::gil_scoped_release release;
  // Level-major within blocks of points: one level's table slice (256 kB at 2^14 x 4 features) stays in cache
  // while a block's points read it, instead of every point touching all levels' slices in turn.
  constexpr int64_t kBlock = 512;
  const int64_t blocks = (m + kBlock - 1) / kBlock;
  const int workers = std::max(1, std::min<int>(threads, static_cast<int>(blocks)));
  nbvh::parallel_for(static_cast<size_t>(blocks), workers, [&](int64_t block_begin, int64_t block_end) {
    Corners cs;
    for (int64_t b = block_begin; b < block_end; ++b) {
      const int64_t begin = b * kBlock, end = std::min(m, begin + kBlock);
      for (int64_t l = 0; l < n_levels; ++l) {
        for (int64_t i = begin; i < end; ++i) {
          corners_of(P + 3 * i, levels[l], mask, cs);
          float* o = out + i * n_levels * F + l * F;
          if (F == 4) gather<4>(T, cs, o);
          else if (F == 2) gather<2>(T, cs, o);
          else gather_any(T, cs, o, F);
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
  if (log2_table < 1 || log2_table > 24) throw std::invalid_argument("log2_table must be in 1..24");
  const uint32_t mask = (uint32_t{1} << log2_table) - 1;
  py::gil_scoped_release release;
  const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n_levels)));
  // One level at a time, handed out dynamically: each level is accumulated by one thread, in point order.
  auto accumulate_levels = [&](int64_t level_begin, int64_t level_end) {
    Corners cs;
    for (int64_t l = level_begin; l < level_end; ++l) {
      for (int64_t i = 0; i < m; ++i) {
        corners_of(P + 3 * i, levels[l], mask, cs);
        const float* g = G + i * n_levels * F + l * F;
        if (F == 4) scatter<4>(out, cs, g);
        else if (F == 2) scatter<2>(out, cs, g);
        else scatter_any(out, cs, g, F);
      }
    }
  };
  nbvh::parallel_for(static_cast<size_t>(n_levels), workers, accumulate_levels, /*chunk=*/1);
}

}  // namespace

PYBIND11_MODULE(_hashgrid_cpu, mod) {
  mod.doc() = "Fused CPU kernels of the N-BVH multiresolution hash encoding.";
  mod.def("encode_forward", &encode_forward, py::arg("points"), py::arg("table"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("features"));
  mod.def("encode_backward", &encode_backward, py::arg("points"), py::arg("grad"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("grad_table"));
}
