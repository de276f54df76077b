// Evaluator kernels, included twice by evaluator.cpp: once for the baseline ISA (NBVH_KERNEL_AVX2 = 0) and once
// inside `#pragma GCC target("avx2,fma,f16c")` (NBVH_KERNEL_AVX2 = 1), each time in its own namespace. Every
// function here therefore gets the target attributes of its region; the caller dispatches at run time.
//
// Arithmetic follows the reference ONNX graph operation by operation, in float32. Blocks are laid out
// [feature][lane] so the MLP is a broadcast-multiply-accumulate over 16-lane groups; every lane of a group runs the
// same instructions, so a chord's result never depends on which other chords share its block.

typedef float v8 __attribute__((vector_size(32)));

static inline v8 vload(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
static inline void vstore(float* p, v8 v) { std::memcpy(p, &v, sizeof v); }
static inline v8 vbroadcast(float s) { return v8{s, s, s, s, s, s, s, s}; }
static inline v8 vmadd(v8 acc, v8 a, v8 b) {
#if NBVH_KERNEL_AVX2
  return _mm256_fmadd_ps(a, b, acc);
#else
  return acc + a * b;
#endif
}

// Grid table storage, a template parameter of the encoding: fp32 (owned copy), fp16 or int8 (into the mapping).
enum GridKind : int { kGridF32 = 0, kGridF16 = 1, kGridI8 = 2 };

// F features of one grid row as float32 (for int8: the integers, scaled after the interpolation as the graph).
template <int G>
static inline void load_row(const KernelModel& m, std::size_t row, int F, float* dst) {
  if constexpr (G == kGridF16) {
    const std::uint16_t* src = m.w16[0] + row * std::size_t(F);
#if NBVH_KERNEL_AVX2
    if (F == 4) {
      _mm_storeu_ps(dst, _mm_cvtph_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(src))));
      return;
    }
    if (F == 8) {
      _mm256_storeu_ps(dst, _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src))));
      return;
    }
    for (int j = 0; j < F; ++j) dst[j] = _cvtsh_ss(src[j]);
#else
    for (int j = 0; j < F; ++j) dst[j] = half_to_float(src[j]);
#endif
  } else if constexpr (G == kGridI8) {
    const std::int8_t* src = m.w8[0] + row * std::size_t(F);
    for (int j = 0; j < F; ++j) dst[j] = float(src[j]);
  } else {
    const float* src = m.w32[0] + row * std::size_t(F);
    for (int j = 0; j < F; ++j) dst[j] = src[j];
  }
}

typedef float v4 __attribute__((vector_size(16)));

// Row `row` of the grid table as 4 / 8 floats.
template <int G>
static inline v4 load_row4(const KernelModel& m, std::size_t row) {
  v4 v;
  if constexpr (G == kGridF16) {
    const std::uint16_t* src = m.w16[0] + row * 4;
#if NBVH_KERNEL_AVX2
    v = _mm_cvtph_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(src)));
#else
    v = v4{half_to_float(src[0]), half_to_float(src[1]), half_to_float(src[2]), half_to_float(src[3])};
#endif
  } else if constexpr (G == kGridI8) {
    const std::int8_t* src = m.w8[0] + row * 4;
#if NBVH_KERNEL_AVX2
    std::int32_t packed;
    std::memcpy(&packed, src, 4);
    v = _mm_cvtepi32_ps(_mm_cvtepi8_epi32(_mm_cvtsi32_si128(packed)));
#else
    v = v4{float(src[0]), float(src[1]), float(src[2]), float(src[3])};
#endif
  } else {
    std::memcpy(&v, m.w32[0] + row * 4, sizeof v);
  }
  return v;
}

template <int G>
static inline v8 load_row8(const KernelModel& m, std::size_t row) {
  v8 v;
  if constexpr (G == kGridF16) {
    const std::uint16_t* src = m.w16[0] + row * 8;
#if NBVH_KERNEL_AVX2
    v = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src)));
#else
    for (int j = 0; j < 8; ++j) v[j] = half_to_float(src[j]);
#endif
  } else if constexpr (G == kGridI8) {
    const std::int8_t* src = m.w8[0] + row * 8;
#if NBVH_KERNEL_AVX2
    v = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(src))));
#else
    for (int j = 0; j < 8; ++j) v[j] = float(src[j]);
#endif
  } else {
    std::memcpy(&v, m.w32[0] + row * 8, sizeof v);
  }
  return v;
}

// One level of §7.2 for `lanes` points q (per axis, [lane]) into out[j][lane]. FK is F when it is a compile-time
// specialisation (1, 2, 4, 8), 0 for any other F. The sum over the corners is, per feature,
// f = f + row * w with w = (wx * wy) * wz: the graph's Mul then ReduceSum, in float32; an int8 table's sum is
// then multiplied by the level's scale per feature (the graph's Mul after ReduceSum).
template <int G, int FK>
static void encode_level(const KernelModel& m, int level, const float* const q[3], int lanes, float* out) {
  const KernelModel::Level& lv = m.level[level];
  const int F = FK ? FK : m.features;
  const std::size_t offset = lv.entry_offset;
  const float* scale = G == kGridI8 ? m.grid_scale + std::size_t(level) * F : nullptr;
  float row[16];
  for (int b = 0; b < lanes; ++b) {
    std::int64_t cell[3];
    float w0[3], w1[3];
    for (int axis = 0; axis < 3; ++axis) {
      const float pos = q[axis][b] * lv.res_m1;
      float c = std::floor(pos);
      c = c < lv.res_m2 ? c : lv.res_m2;  // Min(floor, R-2)
      c = c > 0.0f ? c : 0.0f;            // Max(., 0)
      const float frac = pos - c;
      cell[axis] = static_cast<std::int64_t>(c);
      w0[axis] = 1.0f - frac;
      w1[axis] = frac;
    }
    std::uint32_t index[8];
    if (lv.dense) {  // R^3 <= T <= 2^26: 32 bits suffice
      const std::uint32_t R = static_cast<std::uint32_t>(lv.resolution);
      const std::uint32_t base = static_cast<std::uint32_t>(cell[0]) + static_cast<std::uint32_t>(cell[1]) * R +
                                 static_cast<std::uint32_t>(cell[2]) * R * R;
      for (int c = 0; c < 8; ++c) index[c] = base + (c & 1) + ((c >> 1) & 1) * R + ((c >> 2) & 1) * R * R;
    } else {
      // Only the low log2(T) <= 26 bits survive the mask: wrapping 32-bit arithmetic gives them.
      const std::uint32_t hx[2] = {static_cast<std::uint32_t>(cell[0]), static_cast<std::uint32_t>(cell[0] + 1)};
      const std::uint32_t hy[2] = {static_cast<std::uint32_t>(cell[1]) * 2654435761u,
                                   static_cast<std::uint32_t>(cell[1] + 1) * 2654435761u};
      const std::uint32_t hz[2] = {static_cast<std::uint32_t>(cell[2]) * 805459861u,
                                   static_cast<std::uint32_t>(cell[2] + 1) * 805459861u};
      for (int c = 0; c < 8; ++c) index[c] = (hx[c & 1] ^ hy[(c >> 1) & 1] ^ hz[(c >> 2) & 1]) & m.hash_mask;
    }
    float w[8];
    for (int c = 0; c < 8; ++c) {
      const float wx = (c & 1) ? w1[0] : w0[0], wy = ((c >> 1) & 1) ? w1[1] : w0[1],
                  wz = ((c >> 2) & 1) ? w1[2] : w0[2];
      w[c] = (wx * wy) * wz;
    }
    if constexpr (FK == 4) {
      v4 f{};
      for (int c = 0; c < 8; ++c) f = f + load_row4<G>(m, offset + index[c]) * w[c];
      for (int j = 0; j < 4; ++j) out[std::size_t(j) * kLanes + b] = G == kGridI8 ? f[j] * scale[j] : f[j];
    } else if constexpr (FK == 8) {
      v8 f{};
      for (int c = 0; c < 8; ++c) f = f + load_row8<G>(m, offset + index[c]) * w[c];
      for (int j = 0; j < 8; ++j) out[std::size_t(j) * kLanes + b] = G == kGridI8 ? f[j] * scale[j] : f[j];
    } else {
      float f[16] = {};
      for (int c = 0; c < 8; ++c) {
        load_row<G>(m, offset + index[c], F, row);
        for (int j = 0; j < F; ++j) {
          const float t = row[j] * w[c];
          f[j] = f[j] + t;
        }
      }
      for (int j = 0; j < F; ++j) out[std::size_t(j) * kLanes + b] = G == kGridI8 ? f[j] * scale[j] : f[j];
    }
  }
}

// Every level's features of one point per lane (q: [axis][lane], in [0, 1]) into act[l*F + j][lane].
template <int G>
static void encode_point(const KernelModel& m, const float* const q[3], int lanes, float* act) {
  const int L = m.levels, F = m.features;
  for (int l = 0; l < L; ++l) {
    float* out = act + std::size_t(l * F) * kLanes;
    switch (F) {
      case 1: encode_level<G, 1>(m, l, q, lanes, out); break;
      case 2: encode_level<G, 2>(m, l, q, lanes, out); break;
      case 4: encode_level<G, 4>(m, l, q, lanes, out); break;
      case 8: encode_level<G, 8>(m, l, q, lanes, out); break;
      default: encode_level<G, 0>(m, l, q, lanes, out); break;
    }
  }
}

// §7.1-7.3 input vector of `lanes` chords into act[(k*L + l)*F + j][lane].
template <int G>
static void encode(const KernelModel& m, const float* lane_in, int lanes, float* act) {
  const int L = m.levels, F = m.features, P = m.points;
  const float* ex = lane_in;               // entry, [axis][lane]
  const float* sg = lane_in + 3 * kLanes;  // exit - entry, [axis][lane]
  alignas(64) float q[3][kLanes];
  const float* const qs[3] = {q[0], q[1], q[2]};
  for (int k = 0; k < P; ++k) {
    const float a = m.along[k];
    for (int axis = 0; axis < 3; ++axis) {
      const float lo = m.norm_min[axis], extent = m.norm_extent[axis];
      for (int b = 0; b < lanes; ++b) {
        const float p = ex[axis * kLanes + b] + sg[axis * kLanes + b] * a;
        float v = (p - lo) / extent;
        v = v < 0.0f ? 0.0f : v;  // Clip(x, 0, 1); NaN (absurd inputs) becomes 0 below
        v = v > 1.0f ? 1.0f : v;
        q[axis][b] = v >= 0.0f ? v : 0.0f;
      }
    }
    encode_point<G>(m, qs, lanes, act + std::size_t(k * L * F) * kLanes);
  }
}

// y[o][lane] = (relu?) sum_i W[o][i] * x[i][lane] for `groups` groups of 16 lanes.
template <bool Half, int NR>
static inline void dense_rows(const float* const* r, int in, const float* x, float* y, int groups, bool relu) {
  for (int g = 0; g < groups; ++g) {
    v8 acc[NR][2];
    for (int k = 0; k < NR; ++k) acc[k][0] = acc[k][1] = v8{};
    const float* xg = x + g * kLaneGroup;
    for (int i = 0; i < in; ++i) {
      const v8 x0 = vload(xg + std::size_t(i) * kLanes), x1 = vload(xg + std::size_t(i) * kLanes + 8);
      for (int k = 0; k < NR; ++k) {
        const v8 w = vbroadcast(r[k][i]);
        acc[k][0] = vmadd(acc[k][0], w, x0);
        acc[k][1] = vmadd(acc[k][1], w, x1);
      }
    }
    for (int k = 0; k < NR; ++k) {
      float* dst = y + std::size_t(k) * kLanes + g * kLaneGroup;
      vstore(dst, acc[k][0]);
      vstore(dst + 8, acc[k][1]);
      if (relu)
        for (int b = 0; b < kLaneGroup; ++b) dst[b] = dst[b] > 0.0f ? dst[b] : 0.0f;
    }
  }
}

template <bool Half>
static void dense_layer(const KernelModel& m, int tensor, const float* x, float* y, int groups, bool relu,
                        float* rowbuf) {
  const int out = m.rows[tensor], in = m.cols[tensor];
  constexpr int NR = 4;
  const float* r[NR];
  auto row_ptr = [&](int o, int k) -> const float* {
    if constexpr (Half) {
      float* dst = rowbuf + std::size_t(k) * in;
      if (m.w8[tensor]) {  // int8: Cast then Mul by the row's scale, as the graph
        const std::int8_t* src = m.w8[tensor] + std::size_t(o) * in;
        const float s = m.row_scale[tensor][o];
        for (int i = 0; i < in; ++i) dst[i] = float(src[i]) * s;
        return dst;
      }
      const std::uint16_t* src = m.w16[tensor] + std::size_t(o) * in;
#if NBVH_KERNEL_AVX2
      int i = 0;
      for (; i + 8 <= in; i += 8)
        _mm256_storeu_ps(dst + i, _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src + i))));
      for (; i < in; ++i) dst[i] = _cvtsh_ss(src[i]);
#else
      for (int i = 0; i < in; ++i) dst[i] = half_to_float(src[i]);
#endif
      return dst;
    } else {
      return m.w32[tensor] + std::size_t(o) * in;
    }
  };
  int o = 0;
  for (; o + NR <= out; o += NR) {
    for (int k = 0; k < NR; ++k) r[k] = row_ptr(o + k, k);
    dense_rows<Half, NR>(r, in, x, y + std::size_t(o) * kLanes, groups, relu);
  }
  for (; o < out; ++o) {
    r[0] = row_ptr(o, 0);
    dense_rows<Half, 1>(r, in, x, y + std::size_t(o) * kLanes, groups, relu);
  }
}

template <bool Half, int G>
static void evaluate_block(const KernelModel& m, const float* entry, const float* exit, int n, EvalScratch& s) {
  const int groups = (n + kLaneGroup - 1) / kLaneGroup;
  const int lanes = groups * kLaneGroup;
  float* lane_in = s.lane_in.data();
  for (int b = 0; b < lanes; ++b) {
    for (int axis = 0; axis < 3; ++axis) {
      const float e = b < n ? entry[3 * b + axis] : 0.0f;
      const float x = b < n ? exit[3 * b + axis] : 0.0f;
      lane_in[axis * kLanes + b] = e;
      lane_in[(3 + axis) * kLanes + b] = x - e;  // Sub(exit, entry)
    }
  }
  float* a = s.act_a.data();
  float* b = s.act_b.data();
  encode<G>(m, lane_in, lanes, a);
  for (int i = 0; i <= m.hidden; ++i) {
    dense_layer<Half>(m, 1 + i, a, b, groups, i < m.hidden, s.rows.data());
    std::swap(a, b);
  }
  // a holds the 8 logits [channel][lane].
  float sg[kOutputCount][kLanes];
  for (int c = 0; c < int(kOutputCount); ++c)
    for (int l = 0; l < lanes; ++l) sg[c][l] = 1.0f / (1.0f + std::exp(-a[c * kLanes + l]));
  BlockOutput& o = s.out;
  const float scale = m.normal_scale;
  // §7.4's normal decoding of three sigmoid outputs (rows k of `s3`, [row][lane]) into o.normal.
  auto decode_normal = [&](const float* s3) {
    for (int l = 0; l < lanes; ++l) {
      float v[3];
      for (int k = 0; k < 3; ++k) {
        float t = (s3[k * kLanes + l] - 0.5f) * scale + 0.5f;
        t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
        v[k] = t * 2.0f - 1.0f;
      }
      const float len = std::sqrt((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2]);
      const float d = len > 1e-12f ? len : 1e-12f;
      for (int k = 0; k < 3; ++k) o.normal[k][l] = v[k] / d;
    }
  };
  for (int l = 0; l < lanes; ++l) {
    o.visibility[l] = sg[0][l];
    o.depth[l] = sg[1][l];
    for (int k = 0; k < 3; ++k) o.albedo[k][l] = sg[5 + k][l];
  }
  if (!m.point_normals) {
    decode_normal(&sg[2][0]);
    return;
  }
  // §7.5: the point MLP at the hit point the decoded depth gives, operation by operation as the graph:
  // hit = entry + seg * ((depth * (|seg| + eps)) / max(|seg|, 1e-12)), then clip((hit - min) / extent, 0, 1).
  alignas(64) float q[3][kLanes];
  const float* const qs[3] = {q[0], q[1], q[2]};
  for (int l = 0; l < lanes; ++l) {
    const float sx = lane_in[3 * kLanes + l], sy = lane_in[4 * kLanes + l], sz = lane_in[5 * kLanes + l];
    const float len = std::sqrt((sx * sx + sy * sy) + sz * sz);
    const float safe = len > 1e-12f ? len : 1e-12f;
    const float frac = (sg[1][l] * (len + m.depth_epsilon)) / safe;
    const float seg[3] = {sx, sy, sz};
    for (int axis = 0; axis < 3; ++axis) {
      const float p = lane_in[axis * kLanes + l] + seg[axis] * frac;
      float v = (p - m.norm_min[axis]) / m.norm_extent[axis];
      v = v < 0.0f ? 0.0f : v;
      v = v > 1.0f ? 1.0f : v;
      q[axis][l] = v >= 0.0f ? v : 0.0f;
    }
  }
  encode_point<G>(m, qs, lanes, a);
  for (int i = 0; i < m.normal_count; ++i) {
    dense_layer<Half>(m, m.normal_first + i, a, b, groups, i < m.normal_count - 1, s.rows.data());
    std::swap(a, b);
  }
  float s3[3 * kLanes];
  for (int k = 0; k < 3; ++k)
    for (int l = 0; l < lanes; ++l) s3[k * kLanes + l] = 1.0f / (1.0f + std::exp(-a[k * kLanes + l]));
  decode_normal(s3);
}

// The kernel for a weight layout: MLP rows fp16 / int8 converted per block, or the owned fp32 copies; grid fp16,
// fp32 (fp32 mode) or int8 (either mode: int8 converts exactly).
static KernelFn pick_kernel(bool fp32_weights, bool int8_grid) {
  if (int8_grid) return fp32_weights ? &evaluate_block<false, kGridI8> : &evaluate_block<true, kGridI8>;
  return fp32_weights ? &evaluate_block<false, kGridF32> : &evaluate_block<true, kGridF16>;
}
