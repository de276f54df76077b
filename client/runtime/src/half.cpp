#include "half.hpp"

#include <immintrin.h>

#if defined(__x86_64__) || defined(__i386__)
#include <cpuid.h>
#endif

namespace nbvh::detail {

#if defined(__x86_64__) || defined(__i386__)
// F16C from CPUID leaf 1 (ECX bit 29): clang (14 at least) has no "f16c" for __builtin_cpu_supports, GCC does.
// The instructions use the YMM state, which the "avx" check below confirms the OS saves.
static bool cpuid_f16c() noexcept {
  unsigned eax = 0, ebx = 0, ecx = 0, edx = 0;
  return __get_cpuid(1, &eax, &ebx, &ecx, &edx) && (ecx & bit_F16C) != 0;
}
#endif

bool cpu_has_f16c() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  static const bool has = __builtin_cpu_supports("avx") && cpuid_f16c();
  return has;
#else
  return false;
#endif
}

bool cpu_has_avx2_fma_f16c() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  static const bool has = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && cpu_has_f16c();
  return has;
#else
  return false;
#endif
}

bool cpu_has_avx512() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  static const bool has = cpu_has_avx2_fma_f16c() && __builtin_cpu_supports("avx512f") &&
                          __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl") &&
                          __builtin_cpu_supports("avx512dq");
  return has;
#else
  return false;
#endif
}

void halves_to_floats_portable(const std::uint16_t* src, float* dst, std::size_t n) noexcept {
  for (std::size_t i = 0; i < n; ++i) dst[i] = half_to_float(src[i]);
}

#if defined(__x86_64__) || defined(__i386__)
__attribute__((target("avx,f16c"))) static void halves_to_floats_f16c(const std::uint16_t* src, float* dst,
                                                                      std::size_t n) noexcept {
  std::size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m128i h = _mm_loadu_si128(reinterpret_cast<const __m128i*>(src + i));
    _mm256_storeu_ps(dst + i, _mm256_cvtph_ps(h));
  }
  for (; i < n; ++i) dst[i] = _cvtsh_ss(src[i]);
}
#endif

void halves_to_floats(const std::uint16_t* src, float* dst, std::size_t n, bool portable) noexcept {
#if defined(__x86_64__) || defined(__i386__)
  if (!portable && cpu_has_f16c()) {
    halves_to_floats_f16c(src, dst, n);
    return;
  }
#endif
  (void)portable;
  halves_to_floats_portable(src, dst, n);
}

}  // namespace nbvh::detail
