// IEEE binary16 -> binary32 conversion: a portable software version and an F16C version chosen at run time.
#pragma once
#include <cstddef>
#include <cstdint>
#include <cstring>

namespace nbvh::detail {

/// Exact conversion of one half (all classes: zero, subnormal, normal, inf, NaN keeps its payload bits).
inline float half_to_float(std::uint16_t h) noexcept {
  const std::uint32_t sign = std::uint32_t(h & 0x8000u) << 16;
  const std::uint32_t exponent = (h >> 10) & 0x1Fu;
  const std::uint32_t mantissa = h & 0x3FFu;
  std::uint32_t bits;
  if (exponent == 0x1Fu) {
    bits = sign | 0x7F800000u | (mantissa << 13);
  } else if (exponent != 0) {
    bits = sign | ((exponent + 112u) << 23) | (mantissa << 13);
  } else if (mantissa == 0) {
    bits = sign;
  } else {  // subnormal: mantissa * 2^-24, exact in binary32
    float f = float(mantissa) * 5.9604644775390625e-8f;
    std::memcpy(&bits, &f, 4);
    bits |= sign;
  }
  float out;
  std::memcpy(&out, &bits, 4);
  return out;
}

/// True when the CPU has F16C (and AVX), so halves_to_floats uses vcvtph2ps.
bool cpu_has_f16c() noexcept;
/// True when the CPU has AVX2, FMA and F16C (the fast evaluator kernels).
bool cpu_has_avx2_fma_f16c() noexcept;
/// AVX-512 F, BW, VL and DQ (with the OS's support for the zmm state), besides AVX2, FMA and F16C.
bool cpu_has_avx512() noexcept;

/// Convert n halves; uses F16C when available unless `portable`.
void halves_to_floats(const std::uint16_t* src, float* dst, std::size_t n, bool portable = false) noexcept;
void halves_to_floats_portable(const std::uint16_t* src, float* dst, std::size_t n) noexcept;

}  // namespace nbvh::detail
