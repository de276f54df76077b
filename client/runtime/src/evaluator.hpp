// The network of docs/bundle-format.md §7 over blocks of up to 64 chords: grid encoding, bias-free ReLU MLP,
// sigmoid and output decoding.
#pragma once
#include <cstddef>
#include <cstdint>

#include "aligned_buffer.hpp"
#include "nbvh/runtime.hpp"

namespace nbvh::detail {

constexpr int kLanes = 64;      ///< chords per block
constexpr int kLaneGroup = 16;  ///< blocks are computed in groups of 16 lanes (lanes beyond n are padding)

/// Decoded network outputs of one block, structure of arrays.
struct BlockOutput {
  alignas(64) float visibility[kLanes];
  alignas(64) float depth[kLanes];
  alignas(64) float normal[3][kLanes];
  alignas(64) float albedo[3][kLanes];
};

/// Per-thread working memory of the evaluator; sized once for a model.
struct EvalScratch {
  AlignedBuffer<float> act_a, act_b;  ///< activations, [feature][lane]
  AlignedBuffer<float> rows;          ///< fp16 weight rows converted for the current output group
  AlignedBuffer<float> lane_in;       ///< entry (3 x lanes) and segment (3 x lanes)
  BlockOutput out;
  std::size_t bytes() const { return act_a.bytes() + act_b.bytes() + rows.bytes() + lane_in.bytes() + sizeof out; }
};

/// Everything a kernel needs, precomputed at open.
struct KernelModel {
  int levels, features, points, width, hidden;
  int input_width;
  float along[64];  ///< float32(k / (P - 1)), as np.linspace(0, 1, P, dtype=float32)
  float norm_min[3], norm_extent[3];
  float normal_scale;
  float depth_epsilon;
  bool point_normals;              ///< §7.5: the normal comes from the point MLP at the decoded hit point
  int normal_first, normal_count;  ///< its tensors (first index, layer count)
  int normal_width;
  std::uint32_t hash_mask;
  bool grid_gather_ok;  ///< every grid element index (rows x F) fits a signed 32-bit gather index
  struct Level {
    std::int64_t resolution;
    float res_m1, res_m2;  ///< float32(R - 1), float32(R - 2)
    std::uint32_t entry_offset;
    bool dense;
  } level[kMaxLevels];
  // Weights per tensor (0 grid, 1.. layers): fp16 or int8 into the mapping (null when the tensor has the other
  // dtype), or an owned fp32 copy (fp32 mode; an int8 grid stays int8).
  const std::uint16_t* w16[kMaxTensors];
  const std::int8_t* w8[kMaxTensors];
  const float* w32[kMaxTensors];
  const float* grid_scale;              ///< int8 grid: (levels x F) scales, else null
  const float* row_scale[kMaxTensors];  ///< int8 layer: one scale per output row, else null
  int rows[kMaxTensors], cols[kMaxTensors];
};

using KernelFn = void (*)(const KernelModel& m, const float* entry, const float* exit, int n, EvalScratch& s);

class Evaluator {
 public:
  Evaluator(const Bundle& bundle, bool fp32_weights, bool portable_kernels);
  Evaluator(const Evaluator&) = delete;
  Evaluator& operator=(const Evaluator&) = delete;

  /// Evaluate chords entry[i] -> exit[i] (xyz each), 1 <= n <= 64; results in s.out (lanes 0..n-1).
  /// A lane's result does not depend on the other lanes.
  void evaluate(const float* entry, const float* exit, int n, EvalScratch& s) const {
    kernel_(model_, entry, exit, n, s);
  }
  void init_scratch(EvalScratch& s) const;
  std::size_t owned_bytes() const { return fp32_.bytes(); }
  bool fp32() const { return fp32_mode_; }
  const char* kernels() const { return kernel_name_; }

 private:
  KernelModel model_{};
  AlignedBuffer<float> fp32_;
  bool fp32_mode_;
  KernelFn kernel_;
  const char* kernel_name_;
  std::size_t max_in_;
};

}  // namespace nbvh::detail
