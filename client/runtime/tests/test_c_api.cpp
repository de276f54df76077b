// The C API: status codes and messages, ownership, argument checks, and agreement with the C++ API.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <string>
#include <thread>

#include "bundle_builder.hpp"
#include "nbvh/nbvh.h"

namespace nbvh::test {
namespace {

TEST(CApi, StatusNames) {
  EXPECT_STREQ(nbvh_status_string(NBVH_OK), "ok");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_NOT_A_BUNDLE), "not_a_bundle");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_FUTURE_VERSION), "future_version");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_UNSUPPORTED), "unsupported");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_CORRUPT), "corrupt");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_TRUNCATED), "truncated");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_TOO_LARGE), "too_large");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_UNREADABLE), "unreadable");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_INVALID_ARGUMENT), "invalid_argument");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_OUT_OF_MEMORY), "out_of_memory");
  EXPECT_STREQ(nbvh_status_string(NBVH_ERROR_INTERNAL), "internal");
  EXPECT_STREQ(nbvh_status_string(static_cast<nbvh_status>(99)), "unknown");
  EXPECT_STREQ(status_name(Status::corrupt), "corrupt");
  EXPECT_STREQ(nbvh_runtime_version(), "0.1.0");
}

TEST(CApi, OpenErrorsSetStatusAndMessage) {
  nbvh_bundle* b = reinterpret_cast<nbvh_bundle*>(0x1);
  EXPECT_EQ(nbvh_open("/nonexistent/x.nbvh", nullptr, &b), NBVH_ERROR_UNREADABLE);
  EXPECT_EQ(b, nullptr);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("/nonexistent/x.nbvh"), std::string::npos);

  auto file = small_bundle();
  file[0] = 'X';
  EXPECT_EQ(nbvh_open(write_temp(file).c_str(), nullptr, &b), NBVH_ERROR_NOT_A_BUNDLE);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("bad magic"), std::string::npos);

  auto future = small_bundle();
  poke<std::uint16_t>(future, 8, 3);
  EXPECT_EQ(nbvh_open(write_temp(future).c_str(), nullptr, &b), NBVH_ERROR_FUTURE_VERSION);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("3.0 is newer"), std::string::npos);

  auto cut = small_bundle();
  cut.resize(cut.size() / 2);
  EXPECT_EQ(nbvh_open(write_temp(cut).c_str(), nullptr, &b), NBVH_ERROR_TRUNCATED);

  auto crc = small_bundle();
  crc[find_section(crc, "WGHT").offset + 10] ^= 4;
  EXPECT_EQ(nbvh_open(write_temp(crc).c_str(), nullptr, &b), NBVH_ERROR_CORRUPT);
  EXPECT_STREQ(nbvh_last_error_message(), "section WGHT checksum mismatch");

  nbvh_open_options o = nbvh_default_open_options();
  o.max_bytes = 128;
  EXPECT_EQ(nbvh_open(write_temp(small_bundle()).c_str(), &o, &b), NBVH_ERROR_TOO_LARGE);

  EXPECT_EQ(nbvh_open(nullptr, nullptr, &b), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_open("x", nullptr, nullptr), NBVH_ERROR_INVALID_ARGUMENT);
  nbvh_close(nullptr);
}

TEST(CApi, InfoAndQueries) {
  const std::string path = write_temp(small_bundle(11));
  nbvh_open_options o = nbvh_default_open_options();
  o.threads = 2;
  nbvh_bundle* b = nullptr;
  ASSERT_EQ(nbvh_open(path.c_str(), &o, &b), NBVH_OK) << nbvh_last_error_message();
  nbvh_bundle_info info;
  ASSERT_EQ(nbvh_info(b, &info), NBVH_OK);
  EXPECT_EQ(info.format_major, 1);
  EXPECT_EQ(info.node_count, 5u);
  EXPECT_EQ(info.lod_count, 2u);
  EXPECT_EQ(info.threads, 2u);
  EXPECT_EQ(info.fp32_weights, 0u);
  EXPECT_EQ(info.bounds_max[0], 1.0f);
  EXPECT_EQ(info.file_bytes, small_bundle(11).size());
  EXPECT_EQ(info.weight_bytes, 832u);
  EXPECT_GT(info.owned_bytes, 0u);

  const float org[6] = {0.25f, 0.5f, -1, 0.75f, 0.25f, -1}, dir[6] = {0, 0, 1, 0, 0, 1};
  nbvh_hit hits[2];
  ASSERT_EQ(nbvh_closest_hit(b, org, dir, nullptr, nullptr, nullptr, 2, hits), NBVH_OK);
  std::uint8_t occ[2];
  ASSERT_EQ(nbvh_occluded(b, org, dir, nullptr, nullptr, nullptr, 2, occ), NBVH_OK);
  for (int i = 0; i < 2; ++i) {
    EXPECT_EQ(occ[i], hits[i].hit);
    if (!hits[i].hit) {
      EXPECT_TRUE(std::isinf(hits[i].t));
    }
  }
  // Same answers as the C++ API.
  auto rt = Runtime::open(path);
  nbvh_hit cpp[2];
  rt->closest_hit({org, dir, nullptr, nullptr, nullptr, 2}, cpp);
  EXPECT_EQ(std::memcmp(cpp, hits, sizeof hits), 0);

  float vis[2], depth[2], normal[6], albedo[6];
  ASSERT_EQ(nbvh_segment_query(b, org, dir, 2, vis, depth, normal, albedo), NBVH_OK);
  ASSERT_EQ(nbvh_segment_query(b, org, dir, 2, nullptr, nullptr, nullptr, nullptr), NBVH_OK);

  const int32_t bad_lod[2] = {0, 2};
  EXPECT_EQ(nbvh_closest_hit(b, org, dir, nullptr, nullptr, bad_lod, 2, hits), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("lod must be in 0..1"), std::string::npos);
  EXPECT_EQ(nbvh_closest_hit(b, nullptr, dir, nullptr, nullptr, nullptr, 2, hits), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_closest_hit(b, org, dir, nullptr, nullptr, nullptr, 2, nullptr), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_closest_hit(nullptr, org, dir, nullptr, nullptr, nullptr, 2, hits), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_occluded(b, org, nullptr, nullptr, nullptr, nullptr, 1, occ), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_segment_query(b, nullptr, dir, 1, vis, nullptr, nullptr, nullptr), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_info(nullptr, &info), NBVH_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(nbvh_closest_hit(b, nullptr, nullptr, nullptr, nullptr, nullptr, 0, nullptr), NBVH_OK);
  nbvh_close(b);

  o.flags = NBVH_OPEN_FP32_WEIGHTS | NBVH_OPEN_PORTABLE_KERNELS;
  ASSERT_EQ(nbvh_open(path.c_str(), &o, &b), NBVH_OK);
  ASSERT_EQ(nbvh_info(b, &info), NBVH_OK);
  EXPECT_EQ(info.fp32_weights, 1u);
  nbvh_close(b);
}

TEST(CApi, MessagesAreThreadLocal) {
  nbvh_bundle* b = nullptr;
  EXPECT_EQ(nbvh_open("/nonexistent/main", nullptr, &b), NBVH_ERROR_UNREADABLE);
  std::string other;
  std::thread t([&] {
    nbvh_bundle* c = nullptr;
    nbvh_open("/nonexistent/worker", nullptr, &c);
    other = nbvh_last_error_message();
  });
  t.join();
  EXPECT_NE(other.find("worker"), std::string::npos);
  EXPECT_NE(std::string(nbvh_last_error_message()).find("main"), std::string::npos);
}

}  // namespace
}  // namespace nbvh::test
