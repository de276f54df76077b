// libFuzzer target: Bundle::decode on arbitrary bytes. A bundle is accepted or refused with nbvh::Error; any other
// exception, a crash, or a sanitizer report is a finding.
#include <nbvh/runtime.hpp>

#include "fuzz_input.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const nbvh_fuzz::AlignedInput input(data, size);
  try {
    const nbvh::Bundle bundle = nbvh::Bundle::decode(input.data(), input.size(), nbvh_fuzz::kMaxBytes);
    (void)bundle;
  } catch (const nbvh::Error&) {
  }
  return 0;
}
