// Evaluator kernels, included three times by evaluator.cpp: for the baseline ISA (NBVH_KERNEL_ISA 0), inside
// `#pragma GCC target("avx2,fma,f16c")` (1) and inside the AVX-512 target (2), each time in its own namespace. Every
// function here therefore gets the target attributes of its region; the caller dispatches at run time.
//
// Arithmetic follows the reference ONNX graph operation by operation, in float32. Blocks are laid out
// [feature][lane] so the MLP is a broadcast-multiply-accumulate over groups of 16 lanes; every lane of a group runs
// the same instructions, so a chord's result never depends on which other chords share its block. The AVX2 and
// AVX-512 kernels run the same operations per lane in the same order (one FMA per weight, the grid's products and
// sums unfused), only on 8 or 16 lanes per instruction, so they give bit-identical answers.
#define NBVH_KERNEL_AVX2 (NBVH_KERNEL_ISA >= 1)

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

// The widest vector of the ISA (8 lanes for the portable and AVX2 kernels, 16 for AVX-512), for the MLP tiles and
// the vectorised grid encoding.
#if NBVH_KERNEL_ISA == 2
constexpr int kVW = 16;
typedef __m512 vw;
typedef __m512i vwi;
static inline vw wload(const float* p) { return _mm512_loadu_ps(p); }
static inline void wstore(float* p, vw v) { _mm512_storeu_ps(p, v); }
static inline vw wset1(float s) { return _mm512_set1_ps(s); }
static inline vw wmadd(vw acc, vw a, vw b) { return _mm512_fmadd_ps(a, b, acc); }
static inline vw wrelu(vw v) { return _mm512_max_ps(v, _mm512_setzero_ps()); }  // max(NaN, 0) = 0, as the scalar
#elif NBVH_KERNEL_ISA == 1
constexpr int kVW = 8;
typedef __m256 vw;
typedef __m256i vwi;
static inline vw wload(const float* p) { return _mm256_loadu_ps(p); }
static inline void wstore(float* p, vw v) { _mm256_storeu_ps(p, v); }
static inline vw wset1(float s) { return _mm256_set1_ps(s); }
static inline vw wmadd(vw acc, vw a, vw b) { return _mm256_fmadd_ps(a, b, acc); }
static inline vw wrelu(vw v) { return _mm256_max_ps(v, _mm256_setzero_ps()); }
#else
constexpr int kVW = 8;
typedef v8 vw;
static inline vw wload(const float* p) { return vload(p); }
static inline void wstore(float* p, vw v) { vstore(p, v); }
static inline vw wset1(float s) { return vbroadcast(s); }
static inline vw wmadd(vw acc, vw a, vw b) { return vmadd(acc, a, b); }
static inline vw wrelu(vw v) {
  for (int k = 0; k < 8; ++k) v[k] = v[k] > 0.0f ? v[k] : 0.0f;
  return v;
}
#endif
constexpr int kGroupVectors = kLaneGroup / kVW;  // vectors per 16-lane group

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

#if NBVH_KERNEL_AVX2
// encode_level for F = 4 on kVW lanes per instruction: the same operations as the scalar code, lane for lane (floor,
// Min, Max, the weights' products, the hash in wrapping 32-bit integers, then f = f + row * w per corner, unfused),
// with the corner rows fetched by gathers (an int8 row is one 32-bit word, an fp16 row two).
#if NBVH_KERNEL_ISA == 2
static inline vwi iset1(std::uint32_t v) { return _mm512_set1_epi32(int(v)); }
static inline vwi iadd(vwi a, vwi b) { return _mm512_add_epi32(a, b); }
static inline vwi imul(vwi a, vwi b) { return _mm512_mullo_epi32(a, b); }
static inline vwi ixor(vwi a, vwi b) { return _mm512_xor_si512(a, b); }
static inline vwi iand(vwi a, vwi b) { return _mm512_and_si512(a, b); }
static inline vw wfloor(vw v) { return _mm512_roundscale_ps(v, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC); }
static inline vw wmin(vw a, vw b) { return _mm512_min_ps(a, b); }
static inline vw wmax(vw a, vw b) { return _mm512_max_ps(a, b); }
static inline vw wmul(vw a, vw b) { return _mm512_mul_ps(a, b); }
static inline vw wadd(vw a, vw b) { return _mm512_add_ps(a, b); }
static inline vw wsub(vw a, vw b) { return _mm512_sub_ps(a, b); }
static inline vwi wtoi(vw v) { return _mm512_cvttps_epi32(v); }
static inline vwi gather32(const void* base, vwi index) { return _mm512_i32gather_epi32(index, base, 4); }
static inline vwi gather32x8(const void* base, vwi index) { return _mm512_i32gather_epi32(index, base, 8); }
static inline vw gatherps16(const float* base, vwi index) {  // rows of 4 floats: index * 4 floats (< 2^31)
  return _mm512_i32gather_ps(_mm512_slli_epi32(index, 2), base, 4);
}
static inline vw sbyte(vwi x, int j) {  // signed byte j of each 32-bit word, as float
  return _mm512_cvtepi32_ps(_mm512_srai_epi32(_mm512_slli_epi32(x, 24 - 8 * j), 24));
}
static inline void halves(vwi x, vw& lo, vw& hi) {  // the two halves of each 32-bit word, as floats
  lo = _mm512_cvtph_ps(_mm512_cvtepi32_epi16(x));
  hi = _mm512_cvtph_ps(_mm512_cvtepi32_epi16(_mm512_srli_epi32(x, 16)));
}
#else
static inline vwi iset1(std::uint32_t v) { return _mm256_set1_epi32(int(v)); }
static inline vwi iadd(vwi a, vwi b) { return _mm256_add_epi32(a, b); }
static inline vwi imul(vwi a, vwi b) { return _mm256_mullo_epi32(a, b); }
static inline vwi ixor(vwi a, vwi b) { return _mm256_xor_si256(a, b); }
static inline vwi iand(vwi a, vwi b) { return _mm256_and_si256(a, b); }
static inline vw wfloor(vw v) { return _mm256_floor_ps(v); }
static inline vw wmin(vw a, vw b) { return _mm256_min_ps(a, b); }
static inline vw wmax(vw a, vw b) { return _mm256_max_ps(a, b); }
static inline vw wmul(vw a, vw b) { return _mm256_mul_ps(a, b); }
static inline vw wadd(vw a, vw b) { return _mm256_add_ps(a, b); }
static inline vw wsub(vw a, vw b) { return _mm256_sub_ps(a, b); }
static inline vwi wtoi(vw v) { return _mm256_cvttps_epi32(v); }
static inline vwi gather32(const void* base, vwi index) {
  return _mm256_i32gather_epi32(static_cast<const int*>(base), index, 4);
}
static inline vwi gather32x8(const void* base, vwi index) {
  return _mm256_i32gather_epi32(static_cast<const int*>(base), index, 8);
}
static inline vw gatherps16(const float* base, vwi index) {
  return _mm256_i32gather_ps(base, _mm256_slli_epi32(index, 2), 4);
}
static inline vw sbyte(vwi x, int j) {
  return _mm256_cvtepi32_ps(_mm256_srai_epi32(_mm256_slli_epi32(x, 24 - 8 * j), 24));
}
static inline void halves(vwi x, vw& lo, vw& hi) {
  const __m256i mask = _mm256_set1_epi32(0xFFFF);
  // packus of two zero-extended halves per word gives the words in 128-bit lane order; the permute restores it.
  const __m256i packed =
      _mm256_permute4x64_epi64(_mm256_packus_epi32(_mm256_and_si256(x, mask), _mm256_srli_epi32(x, 16)), 0xD8);
  lo = _mm256_cvtph_ps(_mm256_castsi256_si128(packed));
  hi = _mm256_cvtph_ps(_mm256_extracti128_si256(packed, 1));
}
#endif

template <int G>
static void encode_level4_simd(const KernelModel& m, int level, const float* const q[3], int lanes, float* out) {
  const KernelModel::Level& lv = m.level[level];
  const std::uint32_t offset = lv.entry_offset;
  const vw res_m1 = wset1(lv.res_m1), res_m2 = wset1(lv.res_m2), zero = wset1(0.0f), one = wset1(1.0f);
  const std::uint32_t R = static_cast<std::uint32_t>(lv.resolution);
  const vwi vr = iset1(R), vrr = iset1(R * R), voff = iset1(offset), mask = iset1(m.hash_mask), k1 = iset1(1);
  for (int b = 0; b < lanes; b += kVW) {
    vwi cell[3];
    vw w0[3], w1[3];
    for (int axis = 0; axis < 3; ++axis) {
      const vw pos = wmul(wload(q[axis] + b), res_m1);
      const vw c = wmax(wmin(wfloor(pos), res_m2), zero);  // Min(floor, R-2) then Max(., 0), NaN-free here
      const vw frac = wsub(pos, c);
      cell[axis] = wtoi(c);
      w0[axis] = wsub(one, frac);
      w1[axis] = frac;
    }
    vwi index[8];
    if (lv.dense) {
      const vwi base = iadd(iadd(cell[0], imul(cell[1], vr)), imul(cell[2], vrr));
      for (int c = 0; c < 8; ++c) {
        vwi i = base;
        if (c & 1) i = iadd(i, k1);
        if (c & 2) i = iadd(i, vr);
        if (c & 4) i = iadd(i, vrr);
        index[c] = iadd(i, voff);
      }
    } else {
      const vwi p1 = iset1(2654435761u), p2 = iset1(805459861u);
      const vwi hx[2] = {cell[0], iadd(cell[0], k1)};
      const vwi hy[2] = {imul(cell[1], p1), imul(iadd(cell[1], k1), p1)};
      const vwi hz[2] = {imul(cell[2], p2), imul(iadd(cell[2], k1), p2)};
      for (int c = 0; c < 8; ++c)
        index[c] = iadd(iand(ixor(ixor(hx[c & 1], hy[(c >> 1) & 1]), hz[(c >> 2) & 1]), mask), voff);
    }
    vw f[4] = {zero, zero, zero, zero};
    for (int c = 0; c < 8; ++c) {
      const vw w = wmul(wmul((c & 1) ? w1[0] : w0[0], ((c >> 1) & 1) ? w1[1] : w0[1]), ((c >> 2) & 1) ? w1[2] : w0[2]);
      vw row[4];
      if constexpr (G == kGridI8) {
        const vwi x = gather32(m.w8[0], index[c]);
        for (int j = 0; j < 4; ++j) row[j] = sbyte(x, j);
      } else if constexpr (G == kGridF16) {
        halves(gather32x8(m.w16[0], index[c]), row[0], row[1]);
        halves(gather32x8(m.w16[0] + 2, index[c]), row[2], row[3]);
      } else {
        for (int j = 0; j < 4; ++j) row[j] = gatherps16(m.w32[0] + j, index[c]);
      }
      for (int j = 0; j < 4; ++j) f[j] = wadd(f[j], wmul(row[j], w));
    }
    for (int j = 0; j < 4; ++j) {
      const vw v = G == kGridI8 ? wmul(f[j], wset1(m.grid_scale[std::size_t(level) * 4 + j])) : f[j];
      wstore(out + std::size_t(j) * kLanes + b, v);
    }
  }
}
#endif

// Every level's features of one point per lane (q: [axis][lane], in [0, 1]) into act[l*F + j][lane].
template <int G>
static void encode_point(const KernelModel& m, const float* const q[3], int lanes, float* act) {
  const int L = m.levels, F = m.features;
  for (int l = 0; l < L; ++l) {
    float* out = act + std::size_t(l * F) * kLanes;
    switch (F) {
      case 1: encode_level<G, 1>(m, l, q, lanes, out); break;
      case 2: encode_level<G, 2>(m, l, q, lanes, out); break;
      case 4:
#if NBVH_KERNEL_AVX2
        if (m.grid_gather_ok) {
          encode_level4_simd<G>(m, l, q, lanes, out);
          break;
        }
#endif
        encode_level<G, 4>(m, l, q, lanes, out);
        break;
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

// y[o][lane] = (relu?) sum_i W[o][i] * x[i][lane] for NR rows and NV vectors of lanes from lane `at`: a register
// tile of NR x NV accumulators, one broadcast weight and NV activation loads per input. Each accumulator starts at
// zero and adds one FMA per input in input order, whatever the tile's shape.
template <int NR, int NV>
static inline void dense_tile(const float* const* r, int in, const float* x, float* y, int at, bool relu) {
  vw acc[NR][NV];
  for (int k = 0; k < NR; ++k)
    for (int v = 0; v < NV; ++v) acc[k][v] = wset1(0.0f);
  const float* xa = x + at;
  for (int i = 0; i < in; ++i) {
    vw xv[NV];
    for (int v = 0; v < NV; ++v) xv[v] = wload(xa + std::size_t(i) * kLanes + v * kVW);
    for (int k = 0; k < NR; ++k) {
      const vw w = wset1(r[k][i]);
      for (int v = 0; v < NV; ++v) acc[k][v] = wmadd(acc[k][v], w, xv[v]);
    }
  }
  for (int k = 0; k < NR; ++k)
    for (int v = 0; v < NV; ++v) {
      float* dst = y + std::size_t(k) * kLanes + at + v * kVW;
      wstore(dst, relu ? wrelu(acc[k][v]) : acc[k][v]);
    }
}

// NR rows over `groups` groups of 16 lanes: whole-block tiles where the ISA has the registers (AVX-512: 4 x 64
// lanes), else one group at a time.
template <int NR>
static inline void dense_rows(const float* const* r, int in, const float* x, float* y, int groups, bool relu) {
#if NBVH_KERNEL_ISA == 2
  if (groups == 4) {
    dense_tile<NR, 4>(r, in, x, y, 0, relu);
    return;
  }
  if (groups == 2) {
    dense_tile<NR, 2>(r, in, x, y, 0, relu);
    return;
  }
#endif
  for (int g = 0; g < groups; ++g) dense_tile<NR, kGroupVectors>(r, in, x, y, g * kLaneGroup, relu);
}

// One weight row as float32 into dst: fp16 converted, or int8 cast and multiplied by the row's scale (the graph's
// Cast then Mul; float(q) is exact, the product rounds once, as the scalar code's).
static inline void convert_row(const KernelModel& m, int tensor, int o, int in, float* dst) {
  if (m.w8[tensor]) {
    const std::int8_t* src = m.w8[tensor] + std::size_t(o) * in;
    const float s = m.row_scale[tensor][o];
    int i = 0;
#if NBVH_KERNEL_ISA == 2
    const __m512 sv = _mm512_set1_ps(s);
    for (; i + 16 <= in; i += 16) {
      const __m128i q = _mm_loadu_si128(reinterpret_cast<const __m128i*>(src + i));
      _mm512_storeu_ps(dst + i, _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(q)), sv));
    }
#elif NBVH_KERNEL_ISA == 1
    const __m256 sv = _mm256_set1_ps(s);
    for (; i + 8 <= in; i += 8) {
      const __m128i q = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(src + i));
      _mm256_storeu_ps(dst + i, _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q)), sv));
    }
#endif
    for (; i < in; ++i) dst[i] = float(src[i]) * s;
    return;
  }
  const std::uint16_t* src = m.w16[tensor] + std::size_t(o) * in;
#if NBVH_KERNEL_AVX2
  int i = 0;
#if NBVH_KERNEL_ISA == 2
  for (; i + 16 <= in; i += 16)
    _mm512_storeu_ps(dst + i, _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(src + i))));
#endif
  for (; i + 8 <= in; i += 8)
    _mm256_storeu_ps(dst + i, _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src + i))));
  for (; i < in; ++i) dst[i] = _cvtsh_ss(src[i]);
#else
  for (int i = 0; i < in; ++i) dst[i] = half_to_float(src[i]);
#endif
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
      convert_row(m, tensor, o, in, dst);
      return dst;
    } else {
      return m.w32[tensor] + std::size_t(o) * in;
    }
  };
  int o = 0;
  for (; o + NR <= out; o += NR) {
    for (int k = 0; k < NR; ++k) r[k] = row_ptr(o + k, k);
    dense_rows<NR>(r, in, x, y + std::size_t(o) * kLanes, groups, relu);
  }
  for (; o < out; ++o) {
    r[0] = row_ptr(o, 0);
    dense_rows<1>(r, in, x, y + std::size_t(o) * kLanes, groups, relu);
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
