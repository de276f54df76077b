// Fused CPU kernels of the multiresolution hash encoding (forward and table gradient).
//
// PyTorch's element-wise composition of the encoding touches every (point, level, corner) value about twenty
// times; on a memory-bound 2-core machine that dominates a training step. These kernels compute the 8 corner
// indices and trilinear weights in registers, once. The index rule is the one of docs/bundle-format.md and must
// stay identical to nbvh.worker.engine.model.HashGrid.corner_indices and to the ONNX export.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <vector>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define NBVH_HASHGRID_AVX512 1
#endif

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

#ifdef NBVH_HASHGRID_AVX512
// 16 points at a time of one level with F = 4, for CPUs with AVX-512 (chosen at run time): the corners' indices
// and weights in vector registers and the rows read by gathers. Every lane performs corners_of's and gather<4>'s
// float operations in their order, and no product may be fused into a multiply-add (`rounded` hides each product
// from the compiler's contraction), so the features are bit for bit the scalar kernel's (tested). Needs every
// row * 4 + 3 to fit an int32 (checked by the caller).
// GCC 12's AVX-512 headers initialise their "undefined" vectors from themselves, which -Wall reports when the
// intrinsics are inlined into a target("avx512f") function: a false alarm, silenced for this kernel alone.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#ifndef __clang__
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
__attribute__((target("avx512f"))) inline __m512 rounded(__m512 v) {
  __asm__("" : "+v"(v));
  return v;
}

__attribute__((target("avx512f"))) void gather16_f4(const float* P, const Level& level, uint32_t mask, const float* T,
                                                    float* out, int64_t stride) {
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512i point3 = _mm512_mullo_epi32(lane, _mm512_set1_epi32(3));
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  const __m512 scale = _mm512_set1_ps(static_cast<float>(level.resolution - 1));
  const __m512 top = _mm512_set1_ps(static_cast<float>(level.resolution - 2));
  __m512i lo[3], hi[3];
  __m512 w0[3], w1[3];
  for (int a = 0; a < 3; ++a) {
    const __m512 p = _mm512_i32gather_ps(point3, P + a, 4);
    // Operand order as std::max / std::min's: the scalar result, NaN and signed zeros included.
    const __m512 x = rounded(_mm512_mul_ps(_mm512_min_ps(one, _mm512_max_ps(zero, p)), scale));
    const __m512 cell = _mm512_max_ps(_mm512_min_ps(_mm512_cvtepi32_ps(_mm512_cvttps_epi32(x)), top), zero);
    const __m512i base = _mm512_cvttps_epi32(cell);
    const __m512 frac = _mm512_sub_ps(x, cell);
    w0[a] = _mm512_sub_ps(one, frac);
    w1[a] = frac;
    lo[a] = base;
    hi[a] = _mm512_add_epi32(base, _mm512_set1_epi32(1));
  }
  if (level.dense) {
    const __m512i r = _mm512_set1_epi32(static_cast<int32_t>(level.resolution));
    lo[1] = _mm512_mullo_epi32(lo[1], r), hi[1] = _mm512_mullo_epi32(hi[1], r);
    lo[2] = _mm512_mullo_epi32(_mm512_mullo_epi32(lo[2], r), r);
    hi[2] = _mm512_mullo_epi32(_mm512_mullo_epi32(hi[2], r), r);
  } else {
    const __m512i p1 = _mm512_set1_epi32(static_cast<int32_t>(kPrime1));
    const __m512i p2 = _mm512_set1_epi32(static_cast<int32_t>(kPrime2));
    lo[1] = _mm512_mullo_epi32(lo[1], p1), hi[1] = _mm512_mullo_epi32(hi[1], p1);
    lo[2] = _mm512_mullo_epi32(lo[2], p2), hi[2] = _mm512_mullo_epi32(hi[2], p2);
  }
  const __m512i offset = _mm512_set1_epi32(static_cast<int32_t>(level.offset));
  const __m512i vmask = _mm512_set1_epi32(static_cast<int32_t>(mask));
  __m512 acc[4] = {zero, zero, zero, zero};
  for (int c = 0; c < 8; ++c) {
    const int bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;
    const __m512i ix = bx ? hi[0] : lo[0], iy = by ? hi[1] : lo[1], iz = bz ? hi[2] : lo[2];
    const __m512i idx = level.dense ? _mm512_add_epi32(_mm512_add_epi32(ix, iy), iz)
                                    : _mm512_and_si512(_mm512_xor_si512(_mm512_xor_si512(ix, iy), iz), vmask);
    const __m512i row4 = _mm512_slli_epi32(_mm512_add_epi32(idx, offset), 2);
    const __m512 w = _mm512_mul_ps(_mm512_mul_ps(bx ? w1[0] : w0[0], by ? w1[1] : w0[1]), bz ? w1[2] : w0[2]);
    for (int f = 0; f < 4; ++f) {
      const __m512 v = _mm512_i32gather_ps(_mm512_add_epi32(row4, _mm512_set1_epi32(f)), T, 4);
      acc[f] = _mm512_add_ps(acc[f], rounded(_mm512_mul_ps(w, v)));
    }
  }
  const __m512i rows = _mm512_mullo_epi32(lane, _mm512_set1_epi32(static_cast<int32_t>(stride)));
  for (int f = 0; f < 4; ++f) _mm512_i32scatter_ps(out + f, rows, acc[f], 4);
}
#pragma GCC diagnostic pop

bool has_avx512f() {
  static const bool yes = __builtin_cpu_supports("avx512f");
  return yes;
}
#endif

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
                    int log2_table, int threads, py::array_t<float, py::array::c_style> features, bool vector_kernels) {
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
#ifdef NBVH_HASHGRID_AVX512
  const bool vector16 = F == 4 && has_avx512f() && entries * F < (int64_t{1} << 31) && vector_kernels;
#endif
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
        int64_t i = begin;
#ifdef NBVH_HASHGRID_AVX512
        if (vector16)
          for (; i + 16 <= end; i += 16)
            gather16_f4(P + 3 * i, levels[l], mask, T, out + i * n_levels * F + l * F, n_levels * F);
#endif
        for (; i < end; ++i) {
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

// grad_table[index_c, f] += w_c * grad[m, l*F + f], over the points of all parts in turn (the parts' rows are
// one point list, so a model that encodes two point sets feeds both gradients to one pass, without concatenating
// them). Threads own whole levels (disjoint table rows), so the accumulation needs no atomics and its order, hence
// the result, is deterministic and the same however the points are split into parts.
void encode_backward(std::vector<py::array_t<float, py::array::c_style | py::array::forcecast>> points,
                     std::vector<py::array_t<float, py::array::c_style | py::array::forcecast>> grads,
                     py::array_t<int64_t, py::array::c_style> levels_arr, int log2_table, int threads,
                     py::array_t<float, py::array::c_style> grad_table) {
  const auto levels = read_levels(levels_arr);
  const int64_t n_levels = static_cast<int64_t>(levels.size()), F = grad_table.shape(1);
  if (points.size() != grads.size()) throw std::invalid_argument("one gradient per point set");
  struct Part {
    const float* P;
    const float* G;
    int64_t m;
  };
  std::vector<Part> parts;
  for (size_t k = 0; k < points.size(); ++k) {
    const auto& p = points[k];
    const auto& g = grads[k];
    if (p.ndim() != 2 || p.shape(1) != 3) throw std::invalid_argument("points must be (M, 3)");
    if (g.ndim() != 2 || g.shape(0) != p.shape(0) || g.shape(1) != n_levels * F)
      throw std::invalid_argument("grad shape");
    parts.push_back({p.data(), g.data(), p.shape(0)});
  }
  float* out = grad_table.mutable_data();
  if (log2_table < 1 || log2_table > 24) throw std::invalid_argument("log2_table must be in 1..24");
  const uint32_t mask = (uint32_t{1} << log2_table) - 1;
  py::gil_scoped_release release;
  const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n_levels)));
  // One level at a time, handed out dynamically: each level is accumulated by one thread, in point order.
  auto accumulate_levels = [&](int64_t level_begin, int64_t level_end) {
    Corners cs;
    for (int64_t l = level_begin; l < level_end; ++l) {
      for (const Part& part : parts) {
        for (int64_t i = 0; i < part.m; ++i) {
          corners_of(part.P + 3 * i, levels[l], mask, cs);
          const float* g = part.G + i * n_levels * F + l * F;
          if (F == 4) scatter<4>(out, cs, g);
          else if (F == 2) scatter<2>(out, cs, g);
          else scatter_any(out, cs, g, F);
        }
      }
    }
  };
  nbvh::parallel_for(static_cast<size_t>(n_levels), workers, accumulate_levels, /*chunk=*/1);
}

// The table as quantization-aware training's forward pass sees it, written to `out`: per level (`entries[l]`
// consecutive rows) and feature, scale = max|v| / 127 (1 where all are 0), q = clamp(round-half-even(v / scale),
// -127, 127), and out = v + (q * scale - v), the very float operations of nbvh.worker.engine.quantize's
// fake_quantize_grid (so both give the same bits; tested), in two passes over the table instead of a dozen
// tensor operations with their temporaries.
void fake_quantize_grid(py::array_t<float, py::array::c_style> table, py::array_t<int64_t, py::array::c_style> entries,
                        int threads, py::array_t<float, py::array::c_style> out) {
  if (table.ndim() != 2 || out.ndim() != 2 || out.shape(0) != table.shape(0) || out.shape(1) != table.shape(1))
    throw std::invalid_argument("table and out must be (rows, F) alike");
  const int64_t rows = table.shape(0), F = table.shape(1), n_levels = entries.shape(0);
  std::vector<int64_t> begin(static_cast<size_t>(n_levels) + 1, 0);
  for (int64_t l = 0; l < n_levels; ++l) {
    if (entries.data()[l] < 0) throw std::invalid_argument("negative level size");
    begin[l + 1] = begin[l] + entries.data()[l];
  }
  if (begin[n_levels] != rows) throw std::invalid_argument("level sizes must add up to the table's rows");
  const float* T = table.data();
  float* O = out.mutable_data();
  constexpr float kQmax = 127.0f;
  py::gil_scoped_release release;
  auto quantize_levels = [&](int64_t level_begin, int64_t level_end) {
    std::vector<float> scale(static_cast<size_t>(F));
    for (int64_t l = level_begin; l < level_end; ++l) {
      std::fill(scale.begin(), scale.end(), 0.0f);
      for (int64_t r = begin[l]; r < begin[l + 1]; ++r)
        for (int64_t f = 0; f < F; ++f) scale[f] = std::max(scale[f], std::fabs(T[r * F + f]));
      for (auto& s : scale) s = s > 0.0f ? s / kQmax : 1.0f;
      for (int64_t r = begin[l]; r < begin[l + 1]; ++r)
        for (int64_t f = 0; f < F; ++f) {
          const float v = T[r * F + f];
          const float q = std::min(std::max(std::nearbyint(v / scale[f]), -kQmax), kQmax);
          O[r * F + f] = v + (q * scale[f] - v);
        }
    }
  };
  const int workers = std::max(1, std::min<int>(threads, static_cast<int>(n_levels)));
  nbvh::parallel_for(static_cast<size_t>(n_levels), workers, quantize_levels, /*chunk=*/1);
}

}  // namespace

PYBIND11_MODULE(_hashgrid_cpu, mod) {
  mod.doc() = "Fused CPU kernels of the N-BVH multiresolution hash encoding.";
  mod.def("encode_forward", &encode_forward, py::arg("points"), py::arg("table"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("features"), py::arg("vector_kernels") = true);
  mod.def("has_vector_kernels", [] {
#ifdef NBVH_HASHGRID_AVX512
    return has_avx512f();
#else
    return false;
#endif
  });
  mod.def("encode_backward", &encode_backward, py::arg("points"), py::arg("grads"), py::arg("levels"),
          py::arg("log2_table"), py::arg("threads"), py::arg("grad_table"));
  mod.def("fake_quantize_grid", &fake_quantize_grid, py::arg("table"), py::arg("entries"), py::arg("threads"),
          py::arg("out"));
}
