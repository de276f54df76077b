// RAII read-only memory mapping of a whole file (POSIX mmap).
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>

#include "nbvh/runtime.hpp"

namespace nbvh {

struct MappedFile {
  /// Opens and maps `path`. Follows the Python reader's order of checks: cannot open/stat -> unreadable,
  /// empty -> truncated, over max_bytes -> too_large, mmap fails -> unreadable.
  static std::unique_ptr<MappedFile> open(const std::string& path, std::uint64_t max_bytes);
  ~MappedFile();
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  const std::uint8_t* data() const { return data_; }
  std::size_t size() const { return size_; }

 private:
  struct Key {};  // only open() can construct one

 public:
  MappedFile(Key, const std::uint8_t* data, std::size_t size) : data_(data), size_(size) {}

 private:
  const std::uint8_t* data_;
  std::size_t size_;
};

}  // namespace nbvh
