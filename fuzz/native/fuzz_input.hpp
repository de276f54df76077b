// The fuzz input as the runtime wants a bundle in memory: an 8-byte aligned copy (Bundle::decode's contract).
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <vector>

namespace nbvh_fuzz {

class AlignedInput {
 public:
  AlignedInput(const std::uint8_t* data, std::size_t size) : words_((size + 7) / 8 + 1), size_(size) {
    if (size) std::memcpy(words_.data(), data, size);
  }
  const void* data() const { return words_.data(); }
  std::size_t size() const { return size_; }

 private:
  std::vector<std::uint64_t> words_;
  std::size_t size_;
};

// Small enough that a hostile header cannot make the fuzzer spend its memory budget in one input.
constexpr std::uint64_t kMaxBytes = std::uint64_t{1} << 24;

}  // namespace nbvh_fuzz
