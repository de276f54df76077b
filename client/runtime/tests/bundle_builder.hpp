// Test helper: writes .nbvh bundles byte for byte as the Python writer does (nbvh.client.bundle.write_bundle),
// so the C++ tests need no Python. Also small tools to damage them.
#pragma once
#include <cstdint>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "nbvh/runtime.hpp"

namespace nbvh::test {

struct ModelSpec {
  std::uint32_t levels = 2, features = 2, log2_table = 6, base_resolution = 4;
  float scale = 2.0f;
  std::uint32_t points = 3, width = 8, hidden = 1, lod_count = 2;
  float norm_min[3] = {-0.1f, -0.1f, -0.1f}, norm_max[3] = {1.1f, 1.1f, 1.1f};
  float depth_epsilon = 0.01f, normal_scale = 10.0f, self_hit_guard = 0.2f;
};

/// Round-to-nearest-even float -> half.
std::uint16_t float_to_half(float f);

/// The spec's worked-example tree: root -> (1, 2) at LoD 0; node 2 -> (3, 4) at LoD 1.
std::vector<Node> small_nodes();
/// A random tree of 2*splits+1 nodes inside [-1.6, 1.6]^3 (as tests/client/query/test_runtime.py random_tree);
/// splits from index lod_start[i] on get LoD i+1.
std::vector<Node> random_tree(std::mt19937& rng, int splits, std::vector<int> lod_starts = {});

/// Shapes (rows, cols) of the tensors of a model, grid first.
std::vector<std::pair<std::uint32_t, std::uint32_t>> tensor_shapes(const ModelSpec& m);
/// Random fp16 tensors uniform in [-amplitude, amplitude].
std::vector<std::vector<std::uint16_t>> random_tensors(const ModelSpec& m, std::mt19937& rng, float amplitude = 1.0f);

/// The 624-byte MODL section.
std::vector<std::uint8_t> pack_model(const ModelSpec& m, std::uint32_t node_count);

struct SectionData {
  std::string tag;
  std::vector<std::uint8_t> data;
};
/// A complete file from sections in the given order (64-byte aligned, CRCs filled in).
std::vector<std::uint8_t> write_sections(const std::vector<SectionData>& sections);
/// The five standard sections (MANI, MODL, NODE, WGHT, ONNX) of a model.
std::vector<SectionData> standard_sections(const ModelSpec& m, const std::vector<Node>& nodes,
                                           const std::vector<std::vector<std::uint16_t>>& tensors);
std::vector<std::uint8_t> build_bundle(const ModelSpec& m, const std::vector<Node>& nodes,
                                       const std::vector<std::vector<std::uint16_t>>& tensors);
/// The spec's worked example with random weights (seed).
std::vector<std::uint8_t> small_bundle(unsigned seed = 0);

struct SectionRef {
  std::uint64_t entry_offset;  ///< of the section-table entry
  std::uint64_t offset, size;
};
/// Section `tag` of a file (located through its table); throws std::runtime_error if absent.
SectionRef find_section(const std::vector<std::uint8_t>& file, const char* tag);
/// Recompute every section CRC (from the table) and then the header CRC, after a deliberate edit.
void fix_crcs(std::vector<std::uint8_t>& file);
void fix_header_crc(std::vector<std::uint8_t>& file);

template <class T>
void poke(std::vector<std::uint8_t>& file, std::uint64_t at, T value) {
  std::memcpy(file.data() + at, &value, sizeof(T));
}
template <class T>
T peek(const std::vector<std::uint8_t>& file, std::uint64_t at) {
  T v;
  std::memcpy(&v, file.data() + at, sizeof(T));
  return v;
}

/// Decode and return the status (ok when accepted) and message.
Status decode_status(const std::vector<std::uint8_t>& file, std::string* message = nullptr);

/// Write bytes to a file in a fresh temporary directory; returns the path.
std::string write_temp(const std::vector<std::uint8_t>& bytes, const std::string& name = "test.nbvh");
std::string temp_dir();

}  // namespace nbvh::test
