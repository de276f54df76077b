#include "evaluator.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <utility>

#include "half.hpp"

// The AVX2 kernels rely on `#pragma GCC target` applying to the templates of a region, which is GCC's behaviour;
// other compilers (Clang included, untested here) get the portable kernels only.
#if (defined(__x86_64__) || defined(__i386__)) && defined(__GNUC__) && !defined(__clang__)
#include <immintrin.h>
#define NBVH_HAVE_X86 1
#else
#define NBVH_HAVE_X86 0
#endif

// The kernels pass 256-bit vectors between static functions of this file only; no ABI is crossed.
#pragma GCC diagnostic ignored "-Wpsabi"

namespace nbvh::detail {

namespace portable {
#define NBVH_KERNEL_AVX2 0
#include "kernels.inc"
#undef NBVH_KERNEL_AVX2
}  // namespace portable

#if NBVH_HAVE_X86
#pragma GCC push_options
#pragma GCC target("avx2,fma,f16c")
namespace avx2 {
#define NBVH_KERNEL_AVX2 1
#include "kernels.inc"
#undef NBVH_KERNEL_AVX2
}  // namespace avx2
#pragma GCC pop_options
#endif

Evaluator::Evaluator(const Bundle& bundle, bool fp32_weights, bool portable_kernels) : fp32_mode_(fp32_weights) {
  const ModelHeader& h = bundle.model();
  KernelModel& m = model_;
  m.levels = int(h.levels);
  m.features = int(h.features_per_level);
  m.points = int(h.points_per_segment);
  m.width = int(h.mlp_width);
  m.hidden = int(h.mlp_hidden_layers);
  m.input_width = int(h.input_width());
  // np.linspace(0, 1, P, dtype=float32): k * (1 / (P - 1)) in double, the last point exactly 1, then float32.
  const double step = 1.0 / double(m.points - 1);
  for (int k = 0; k < m.points; ++k) m.along[k] = float(double(k) * step);
  m.along[m.points - 1] = 1.0f;
  for (int k = 0; k < 3; ++k) {
    m.norm_min[k] = h.norm_min[k];
    m.norm_extent[k] = h.norm_max[k] - h.norm_min[k];  // float32 subtraction, as the graph's constant
  }
  m.normal_scale = h.normal_scale;
  m.hash_mask = (1u << h.log2_table_size) - 1u;
  for (int l = 0; l < m.levels; ++l) {
    const GridLevel& g = h.grid[l];
    m.level[l].resolution = g.resolution;
    m.level[l].res_m1 = float(std::int64_t(g.resolution) - 1);
    m.level[l].res_m2 = float(std::int64_t(g.resolution) - 2);
    m.level[l].entry_offset = g.entry_offset;
    m.level[l].dense = g.dense;
  }
  std::size_t total = 0;
  max_in_ = 0;
  for (std::size_t i = 0; i < h.tensors.size(); ++i) {
    m.rows[i] = int(h.tensors[i].rows);
    m.cols[i] = int(h.tensors[i].cols);
    m.w16[i] = bundle.tensor(i);
    total += std::size_t(h.tensors[i].rows) * h.tensors[i].cols;
    if (i > 0) max_in_ = std::max<std::size_t>(max_in_, h.tensors[i].cols);
  }
  if (fp32_mode_) {
    fp32_.resize(total);
    std::size_t at = 0;
    for (std::size_t i = 0; i < h.tensors.size(); ++i) {
      const std::size_t count = std::size_t(h.tensors[i].rows) * h.tensors[i].cols;
      halves_to_floats(m.w16[i], fp32_.data() + at, count, portable_kernels);
      m.w32[i] = fp32_.data() + at;
      at += count;
    }
  }
  const bool fast = NBVH_HAVE_X86 && !portable_kernels && cpu_has_avx2_fma_f16c();
#if NBVH_HAVE_X86
  if (fast) {
    kernel_ = fp32_mode_ ? &avx2::evaluate_block<false> : &avx2::evaluate_block<true>;
    kernel_name_ = "avx2-fma-f16c";
    return;
  }
#endif
  (void)fast;
  kernel_ = fp32_mode_ ? &portable::evaluate_block<false> : &portable::evaluate_block<true>;
  kernel_name_ = "portable";
}

void Evaluator::init_scratch(EvalScratch& s) const {
  const std::size_t widest = std::max<std::size_t>({std::size_t(model_.input_width), std::size_t(model_.width),
                                                    std::size_t(kOutputCount)});
  s.act_a.resize(widest * kLanes);
  s.act_b.resize(widest * kLanes);
  s.rows.resize(fp32_mode_ ? 1 : 4 * max_in_);
  s.lane_in.resize(6 * kLanes);
}

}  // namespace nbvh::detail
