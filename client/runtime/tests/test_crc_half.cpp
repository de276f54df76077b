#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "bundle_builder.hpp"
#include "crc32.hpp"
#include "half.hpp"

namespace nbvh::detail {
namespace {

TEST(Crc32, CheckValueAndIncremental) {
  EXPECT_EQ(crc32("123456789", 9), 0xCBF43926u);
  EXPECT_EQ(crc32("", 0), 0u);
  EXPECT_EQ(crc32("a", 1), 0xE8B7BE43u);
  const std::string text = "The quick brown fox jumps over the lazy dog";
  EXPECT_EQ(crc32(text.data(), text.size()), 0x414FA339u);
  // Any split gives the same CRC (the slicing-by-8 path and the byte path agree).
  std::vector<unsigned char> data(1000);
  for (std::size_t i = 0; i < data.size(); ++i) data[i] = static_cast<unsigned char>(i * 7 + 3);
  const std::uint32_t whole = crc32(data.data(), data.size());
  for (std::size_t cut : {0u, 1u, 3u, 8u, 13u, 500u, 999u, 1000u})
    EXPECT_EQ(crc32(crc32(data.data(), cut), data.data() + cut, data.size() - cut), whole);
  // Unaligned starts.
  std::uint32_t bytewise = 0xFFFFFFFFu;
  for (std::size_t i = 1; i < data.size(); ++i) {
    bytewise ^= data[i];
    for (int k = 0; k < 8; ++k) bytewise = (bytewise & 1u) ? 0xEDB88320u ^ (bytewise >> 1) : bytewise >> 1;
  }
  EXPECT_EQ(crc32(data.data() + 1, data.size() - 1), ~bytewise);
}

TEST(Half, KnownValues) {
  EXPECT_EQ(half_to_float(0x0000), 0.0f);
  EXPECT_TRUE(std::signbit(half_to_float(0x8000)));
  EXPECT_EQ(half_to_float(0x3C00), 1.0f);
  EXPECT_EQ(half_to_float(0xC000), -2.0f);
  EXPECT_EQ(half_to_float(0x7BFF), 65504.0f);
  EXPECT_EQ(half_to_float(0x0400), 6.103515625e-05f);         // smallest normal
  EXPECT_EQ(half_to_float(0x0001), 5.9604644775390625e-08f);  // smallest subnormal
  EXPECT_EQ(half_to_float(0x03FF), 6.097555160522461e-05f);   // largest subnormal
  EXPECT_TRUE(std::isinf(half_to_float(0x7C00)));
  EXPECT_TRUE(std::isinf(half_to_float(0xFC00)) && half_to_float(0xFC00) < 0);
  EXPECT_TRUE(std::isnan(half_to_float(0x7E00)));
}

TEST(Half, SoftwareAndF16cAgreeOnEveryValue) {
  std::vector<std::uint16_t> all(65536);
  for (std::size_t i = 0; i < all.size(); ++i) all[i] = std::uint16_t(i);
  std::vector<float> soft(all.size()), fast(all.size());
  halves_to_floats_portable(all.data(), soft.data(), all.size());
  halves_to_floats(all.data(), fast.data(), all.size());
  if (!cpu_has_f16c()) GTEST_SKIP() << "no F16C on this CPU: only the software path exists";
  for (std::size_t i = 0; i < all.size(); ++i) {
    std::uint32_t a, b;
    std::memcpy(&a, &soft[i], 4);
    std::memcpy(&b, &fast[i], 4);
    if (std::isnan(soft[i])) {
      EXPECT_TRUE(std::isnan(fast[i])) << i;  // F16C quiets signalling NaNs
      EXPECT_EQ(a | 0x00400000u, b | 0x00400000u) << i;
    } else {
      EXPECT_EQ(a, b) << std::hex << i;
    }
  }
  // And the test writer's float -> half is the inverse on every finite half.
  for (std::size_t i = 0; i < all.size(); ++i)
    if (std::isfinite(soft[i])) {
      EXPECT_EQ(nbvh::test::float_to_half(soft[i]), all[i]) << std::hex << i;
    }
}

}  // namespace
}  // namespace nbvh::detail
