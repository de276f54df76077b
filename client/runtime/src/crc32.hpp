// CRC-32/ISO-HDLC (zlib, PNG, gzip): reflected polynomial 0xEDB88320, init and final XOR 0xFFFFFFFF.
#pragma once
#include <cstddef>
#include <cstdint>

namespace nbvh::detail {

/// Continue a CRC: crc32(crc32(0, a), b) == crc32(0, a + b), as zlib's crc32().
std::uint32_t crc32(std::uint32_t crc, const void* data, std::size_t size) noexcept;
inline std::uint32_t crc32(const void* data, std::size_t size) noexcept { return crc32(0, data, size); }

}  // namespace nbvh::detail
