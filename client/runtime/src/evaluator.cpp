#include "evaluator.hpp"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <string>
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
#define NBVH_KERNEL_ISA 0
#include "kernels.inc"
#undef NBVH_KERNEL_ISA
#undef NBVH_KERNEL_AVX2
}  // namespace portable

#if NBVH_HAVE_X86
#pragma GCC push_options
#pragma GCC target("avx2,fma,f16c")
namespace avx2 {
#define NBVH_KERNEL_ISA 1
#include "kernels.inc"
#undef NBVH_KERNEL_ISA
#undef NBVH_KERNEL_AVX2
}  // namespace avx2
#pragma GCC pop_options

// GCC 12 reports its own AVX-512 intrinsics' _mm512_undefined_* operands as maybe uninitialized (a false positive).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,f16c")
namespace avx512 {
#define NBVH_KERNEL_ISA 2
#include "kernels.inc"
#undef NBVH_KERNEL_ISA
#undef NBVH_KERNEL_AVX2
}  // namespace avx512
#pragma GCC pop_options
#pragma GCC diagnostic pop
#endif

namespace {

// The widest kernels this CPU runs, capped by $NBVH_RUNTIME_ISA ("portable", "avx2", "avx512"; unset or anything
// else: no cap). Read at every open, so tests and benchmarks can force each path in one process.
int kernel_isa(bool portable_kernels) {
  if (portable_kernels || !NBVH_HAVE_X86) return 0;
  int cap = 2;
  if (const char* env = std::getenv("NBVH_RUNTIME_ISA")) {
    const std::string v = env;
    if (v == "portable") cap = 0;
    else if (v == "avx2") cap = 1;
  }
  if (cap >= 2 && cpu_has_avx512()) return 2;
  if (cap >= 1 && cpu_has_avx2_fma_f16c()) return 1;
  return 0;
}

}  // namespace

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
  m.depth_epsilon = h.depth_epsilon;
  m.point_normals = h.has_point_normals;
  m.normal_first = int(h.mlp_hidden_layers) + 2;
  m.normal_count = h.has_point_normals ? int(h.point_normal_layers) + 1 : 0;
  m.normal_width = h.has_point_normals ? int(h.point_normal_width) : 0;
  m.hash_mask = (1u << h.log2_table_size) - 1u;
  m.grid_gather_ok = std::uint64_t(h.grid_entries) * h.features_per_level < (std::uint64_t(1) << 31);
  for (int l = 0; l < m.levels; ++l) {
    const GridLevel& g = h.grid[l];
    m.level[l].resolution = g.resolution;
    m.level[l].res_m1 = float(std::int64_t(g.resolution) - 1);
    m.level[l].res_m2 = float(std::int64_t(g.resolution) - 2);
    m.level[l].entry_offset = g.entry_offset;
    m.level[l].dense = g.dense;
  }
  // Only the network's tensors (grid, layers) are evaluated; the int8 ones' scales are looked up below.
  const std::uint32_t network = h.network_tensor_count();
  const bool grid8 = h.grid_dtype == Dtype::int8;
  std::size_t total = 0;
  max_in_ = 0;
  m.grid_scale = nullptr;
  for (std::uint32_t i = 0; i < network; ++i) {
    const TensorEntry& t = h.tensors[i];
    m.rows[i] = int(t.rows);
    m.cols[i] = int(t.cols);
    m.w16[i] = t.dtype == Dtype::fp16 ? bundle.tensor(i) : nullptr;
    m.w8[i] = t.dtype == Dtype::int8 ? reinterpret_cast<const std::int8_t*>(bundle.tensor_bytes(i)) : nullptr;
    const int si = h.scale_index(i);
    const float* scale = si < 0 ? nullptr : reinterpret_cast<const float*>(bundle.tensor_bytes(std::size_t(si)));
    if (i == 0) m.grid_scale = scale;
    else m.row_scale[i] = scale ? scale + h.scale_row(i) : nullptr;
    if (!(i == 0 && grid8)) total += std::size_t(t.rows) * t.cols;
    if (i > 0) max_in_ = std::max<std::size_t>(max_in_, t.cols);
  }
  if (fp32_mode_) {
    fp32_.resize(total);
    std::size_t at = 0;
    for (std::uint32_t i = 0; i < network; ++i) {
      if (i == 0 && grid8) continue;  // int8 converts exactly on the fly; its scale applies after interpolation
      const std::size_t count = std::size_t(h.tensors[i].rows) * h.tensors[i].cols;
      float* dst = fp32_.data() + at;
      if (m.w16[i]) {
        halves_to_floats(m.w16[i], dst, count, portable_kernels);
      } else {  // an int8 layer: float(q) * row scale, the product the graph's Cast and Mul give
        const std::size_t cols = h.tensors[i].cols;
        for (std::size_t k = 0; k < count; ++k) dst[k] = float(m.w8[i][k]) * m.row_scale[i][k / cols];
      }
      m.w32[i] = dst;
      at += count;
    }
  }
  const int isa = kernel_isa(portable_kernels);
#if NBVH_HAVE_X86
  if (isa == 2) {
    kernel_ = avx512::pick_kernel(fp32_mode_, grid8);
    kernel_name_ = "avx512-fma-f16c";
    return;
  }
  if (isa == 1) {
    kernel_ = avx2::pick_kernel(fp32_mode_, grid8);
    kernel_name_ = "avx2-fma-f16c";
    return;
  }
#endif
  (void)isa;
  kernel_ = portable::pick_kernel(fp32_mode_, grid8);
  kernel_name_ = "portable";
}

void Evaluator::init_scratch(EvalScratch& s) const {
  const std::size_t widest = std::max<std::size_t>({std::size_t(model_.input_width), std::size_t(model_.width),
                                                    std::size_t(model_.normal_width), std::size_t(kOutputCount)});
  s.act_a.resize(widest * kLanes);
  s.act_b.resize(widest * kLanes);
  s.rows.resize(fp32_mode_ ? 1 : 4 * max_in_);
  s.lane_in.resize(6 * kLanes);
}

}  // namespace nbvh::detail
