// Straightforward double-precision implementations of docs/bundle-format.md §7 (network) and §8 (queries, as a
// brute force over leaves), written from the spec text only, to check the optimised runtime against.
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "half.hpp"
#include "nbvh/runtime.hpp"

namespace nbvh::test {

struct RefOutput {
  double visibility, depth, normal[3], albedo[3];
  double normal_raw_length;  ///< |2 n01 - 1| before normalisation
};

inline RefOutput reference_network(const Bundle& b, const float* e, const float* x) {
  const ModelHeader& m = b.model();
  const int L = int(m.levels), F = int(m.features_per_level), P = int(m.points_per_segment);
  const std::uint16_t* G = b.tensor(0);
  std::vector<double> h(std::size_t(P) * L * F, 0.0);
  for (int k = 0; k < P; ++k) {
    const double a = double(k) / double(P - 1);
    double q[3];
    for (int i = 0; i < 3; ++i) {
      const double p = double(e[i]) + (double(x[i]) - double(e[i])) * a;
      q[i] = std::clamp((p - m.norm_min[i]) / (double(m.norm_max[i]) - double(m.norm_min[i])), 0.0, 1.0);
    }
    for (int l = 0; l < L; ++l) {
      const GridLevel& g = m.grid[l];
      const double R = g.resolution;
      double frac[3];
      std::int64_t cell[3];
      for (int i = 0; i < 3; ++i) {
        const double pos = q[i] * (R - 1);
        const double c = std::clamp(std::floor(pos), 0.0, R - 2);
        cell[i] = std::int64_t(c);
        frac[i] = pos - c;
      }
      for (int c = 0; c < 8; ++c) {
        const int bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;
        const std::uint64_t vx = cell[0] + bx, vy = cell[1] + by, vz = cell[2] + bz;
        std::uint64_t index;
        if (g.dense) index = vx + vy * g.resolution + vz * std::uint64_t(g.resolution) * g.resolution;
        else index = (vx * 1u ^ vy * 2654435761ull ^ vz * 805459861ull) & ((1ull << m.log2_table_size) - 1);
        const double w = (bx ? frac[0] : 1 - frac[0]) * (by ? frac[1] : 1 - frac[1]) * (bz ? frac[2] : 1 - frac[2]);
        for (int j = 0; j < F; ++j)
          h[std::size_t((k * L + l) * F + j)] += w * detail::half_to_float(G[(g.entry_offset + index) * F + j]);
      }
    }
  }
  for (std::size_t t = 1; t < m.tensors.size(); ++t) {
    const TensorEntry& te = m.tensors[t];
    const std::uint16_t* W = b.tensor(t);
    std::vector<double> y(te.rows, 0.0);
    for (std::uint32_t o = 0; o < te.rows; ++o) {
      double s = 0;
      for (std::uint32_t i = 0; i < te.cols; ++i) s += detail::half_to_float(W[std::size_t(o) * te.cols + i]) * h[i];
      y[o] = t + 1 < m.tensors.size() ? std::max(s, 0.0) : s;
    }
    h = y;
  }
  double s[8];
  for (int c = 0; c < 8; ++c) s[c] = 1.0 / (1.0 + std::exp(-h[c]));
  RefOutput out;
  out.visibility = s[0];
  out.depth = s[1];
  double v[3], len2 = 0;
  for (int i = 0; i < 3; ++i) {
    v[i] = 2 * std::clamp((s[2 + i] - 0.5) * m.normal_scale + 0.5, 0.0, 1.0) - 1;
    len2 += v[i] * v[i];
  }
  out.normal_raw_length = std::sqrt(len2);
  for (int i = 0; i < 3; ++i) {
    out.normal[i] = v[i] / std::max(out.normal_raw_length, 1e-12);
    out.albedo[i] = s[5 + i];
  }
  return out;
}

}  // namespace nbvh::test
