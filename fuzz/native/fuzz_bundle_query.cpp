// libFuzzer target: whatever Bundle::decode accepts is opened as a Runtime and queried (closest hit, any hit and
// segment queries on fixed rays through its normalisation box, every LoD), on both kernel families. Refusals
// are nbvh::Error; anything else is a finding.
#include <nbvh/runtime.hpp>

#include <array>
#include <cstdint>
#include <vector>

#include "fuzz_input.hpp"

namespace {

constexpr std::size_t kRays = 16;

void query(nbvh::Runtime& runtime) {
  std::array<float, 3 * kRays> origins{}, directions{};
  for (std::size_t i = 0; i < kRays; ++i) {
    // Rays from outside a unit-ish box towards its centre, plus axis-aligned and degenerate directions.
    const float s = static_cast<float>(i) / kRays;
    origins[3 * i] = -2.0f + s, origins[3 * i + 1] = 0.5f * s, origins[3 * i + 2] = 3.0f - 4.0f * s;
    directions[3 * i] = 1.0f, directions[3 * i + 1] = (i % 3) ? 0.1f * s : 0.0f, directions[3 * i + 2] = -s;
  }
  std::array<nbvh_hit, kRays> hits{};
  std::array<std::uint8_t, kRays> occluded{};
  for (std::uint32_t lod = 0; lod < runtime.lod_count() && lod < 4; ++lod) {
    std::vector<std::int32_t> lods(kRays, static_cast<std::int32_t>(lod));
    nbvh::Rays rays;
    rays.origins = origins.data(), rays.directions = directions.data(), rays.lods = lods.data(), rays.count = kRays;
    runtime.closest_hit(rays, hits.data());
    runtime.occluded(rays, occluded.data());
  }
  std::array<float, kRays> visibility{}, depth{};
  std::array<float, 3 * kRays> normal{}, albedo{};
  runtime.segment_query(origins.data(), directions.data(), kRays,
                        nbvh::SegmentOutputs{visibility.data(), depth.data(), normal.data(), albedo.data()});
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const nbvh_fuzz::AlignedInput input(data, size);
  for (const bool portable : {false, true}) {
    try {
      nbvh::OpenOptions options;
      options.threads = 1;
      options.portable_kernels = portable;
      options.max_bytes = nbvh_fuzz::kMaxBytes;
      nbvh::Runtime runtime(nbvh::Bundle::decode(input.data(), input.size(), nbvh_fuzz::kMaxBytes), options);
      query(runtime);
    } catch (const nbvh::Error&) {
      return 0;  // refused at decode (both passes would refuse alike) or by a query's argument check
    }
  }
  return 0;
}
