#include <gtest/gtest.h>
#include <stdlib.h>
#include <unistd.h>

#include <cmath>
#include <fstream>
#include <stdexcept>

#include "bundle_builder.hpp"
#include "crc32.hpp"
#include "half.hpp"

namespace nbvh::test {

std::uint16_t float_to_half(float f) {
  std::uint32_t x;
  std::memcpy(&x, &f, 4);
  const std::uint32_t sign = (x >> 16) & 0x8000u;
  const std::uint32_t abs = x & 0x7FFFFFFFu;
  if (abs >= 0x7F800000u) return std::uint16_t(sign | 0x7C00u | (abs > 0x7F800000u ? 0x200u : 0u));
  if (abs >= 0x477FF000u) return std::uint16_t(sign | 0x7C00u);  // rounds to >= 65520: inf
  // Below the smallest normal half: subnormal or zero.
  if (abs < 0x38800000u) {
    const float v = std::fabs(f) * 16777216.0f;  // in units of 2^-24
    const float r = std::nearbyint(v);           // ties to even (default rounding mode)
    return std::uint16_t(sign | std::uint32_t(r));
  }
  std::uint32_t mant = abs & 0x7FFFFFu;
  std::uint32_t exp = (abs >> 23) - 112;
  std::uint32_t h = (exp << 10) | (mant >> 13);
  const std::uint32_t rest = mant & 0x1FFFu;
  if (rest > 0x1000u || (rest == 0x1000u && (h & 1u))) ++h;
  return std::uint16_t(sign | h);
}

std::vector<Node> small_nodes() {
  const float boxes[5][6] = {{0, 0, 0, 1, 1, 1},
                             {0, 0, 0, 0.5f, 1, 1},
                             {0.5f, 0, 0, 1, 1, 1},
                             {0.5f, 0, 0, 1, 0.5f, 1},
                             {0.5f, 0.5f, 0, 1, 1, 1}};
  const std::uint32_t child[5] = {1, 0, 3, 0, 0};
  const std::uint8_t lod[5] = {0, 0, 0, 1, 1};
  std::vector<Node> nodes(5);
  for (int i = 0; i < 5; ++i) {
    for (int k = 0; k < 3; ++k) {
      nodes[i].bmin[k] = boxes[i][k];
      nodes[i].bmax[k] = boxes[i][3 + k];
    }
    nodes[i].child = child[i];
    nodes[i].lod = lod[i];
    nodes[i].flags = 0;
    nodes[i].reserved = 0;
  }
  return nodes;
}

std::vector<Node> random_tree(std::mt19937& rng, int splits, std::vector<int> lod_starts) {
  std::vector<std::uint32_t> child{0}, leaves{0};
  std::vector<std::uint8_t> lod{0};
  for (int k = 0; k < splits; ++k) {
    std::uniform_int_distribution<std::size_t> pick(0, leaves.size() - 1);
    const std::size_t at = pick(rng);
    const std::uint32_t parent = leaves[at];
    leaves.erase(leaves.begin() + std::ptrdiff_t(at));
    child[parent] = std::uint32_t(child.size());
    std::uint8_t level = 0;
    for (int s : lod_starts) level += k >= s;
    leaves.push_back(std::uint32_t(child.size()));
    leaves.push_back(std::uint32_t(child.size() + 1));
    child.push_back(0);
    child.push_back(0);
    lod.push_back(level);
    lod.push_back(level);
  }
  const std::size_t n = child.size();
  std::uniform_real_distribution<float> centre(-1.0f, 1.0f), half(0.15f, 0.6f);
  std::vector<Node> nodes(n);
  for (std::size_t i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) {
      const float c = centre(rng), h = half(rng);
      nodes[i].bmin[k] = c - h;
      nodes[i].bmax[k] = c + h;
    }
    nodes[i].child = child[i];
    nodes[i].lod = lod[i];
    nodes[i].flags = 0;
    nodes[i].reserved = 0;
  }
  for (std::size_t i = n; i-- > 0;) {
    if (const std::uint32_t c = nodes[i].child)
      for (int k = 0; k < 3; ++k) {
        nodes[i].bmin[k] = std::min(nodes[c].bmin[k], nodes[c + 1].bmin[k]);
        nodes[i].bmax[k] = std::max(nodes[c].bmax[k], nodes[c + 1].bmax[k]);
      }
  }
  return nodes;
}

std::vector<std::pair<std::uint32_t, std::uint32_t>> tensor_shapes(const ModelSpec& m) {
  std::uint64_t entries = 0;
  for (const GridLevel& g : grid_levels(m.levels, m.log2_table, m.base_resolution, m.scale)) entries += g.entries;
  std::vector<std::pair<std::uint32_t, std::uint32_t>> shapes{{std::uint32_t(entries), m.features}};
  std::uint32_t in = m.points * m.levels * m.features;
  for (std::uint32_t i = 0; i < m.hidden; ++i) {
    shapes.emplace_back(m.width, in);
    in = m.width;
  }
  shapes.emplace_back(8, in);
  return shapes;
}

std::vector<std::vector<std::uint16_t>> random_tensors(const ModelSpec& m, std::mt19937& rng, float amplitude) {
  std::uniform_real_distribution<float> u(-amplitude, amplitude);
  std::vector<std::vector<std::uint16_t>> out;
  for (auto [rows, cols] : tensor_shapes(m)) {
    std::vector<std::uint16_t> t(std::size_t(rows) * cols);
    for (auto& v : t) v = float_to_half(u(rng));
    out.push_back(std::move(t));
  }
  return out;
}

namespace {
std::uint64_t align64(std::uint64_t n) { return (n + 63) / 64 * 64; }
void put_u32(std::vector<std::uint8_t>& b, std::uint32_t v) {
  for (int i = 0; i < 4; ++i) b.push_back(std::uint8_t(v >> (8 * i)));
}
void put_f32(std::vector<std::uint8_t>& b, float f) {
  std::uint32_t v;
  std::memcpy(&v, &f, 4);
  put_u32(b, v);
}
std::vector<TensorEntry> layout(const ModelSpec& m, std::uint64_t* total) {
  std::vector<TensorEntry> entries;
  std::uint64_t offset = 0;
  for (auto [rows, cols] : tensor_shapes(m)) {
    entries.push_back({std::uint32_t(offset), rows, cols});
    offset = align64(offset + std::uint64_t(rows) * cols * 2);
  }
  if (total) *total = offset;
  return entries;
}
}  // namespace

std::vector<std::uint8_t> pack_model(const ModelSpec& m, std::uint32_t node_count) {
  const auto grid = grid_levels(m.levels, m.log2_table, m.base_resolution, m.scale);
  std::uint32_t entries = 0;
  for (const auto& g : grid) entries += g.entries;
  const auto tensors = layout(m, nullptr);
  std::vector<std::uint8_t> b;
  for (std::uint32_t v : {m.levels, m.features, m.log2_table, m.base_resolution, m.points, m.width, m.hidden, 8u,
                          m.lod_count, node_count, entries, std::uint32_t(tensors.size()), 0u, 0u, 0u, 0u})
    put_u32(b, v);
  put_f32(b, m.scale);
  for (float v : m.norm_min) put_f32(b, v);
  for (float v : m.norm_max) put_f32(b, v);
  for (float v : {m.depth_epsilon, m.normal_scale, m.self_hit_guard, 0.0f, 0.0f}) put_f32(b, v);
  for (std::uint32_t l = 0; l < 16; ++l) {
    const GridLevel g = l < grid.size() ? grid[l] : GridLevel{};
    for (std::uint32_t v : {g.resolution, g.entries, g.entry_offset, std::uint32_t(g.dense)}) put_u32(b, v);
  }
  for (std::uint32_t i = 0; i < 16; ++i) {
    if (i < tensors.size())
      for (std::uint32_t v : {tensors[i].offset, tensors[i].rows, tensors[i].cols, 1u}) put_u32(b, v);
    else
      for (int k = 0; k < 4; ++k) put_u32(b, 0);
  }
  return b;
}

std::vector<std::uint8_t> write_sections(const std::vector<SectionData>& sections) {
  const std::uint64_t table = 64;
  std::uint64_t offset = align64(table + 32 * sections.size());
  std::vector<std::uint64_t> offsets;
  for (const auto& s : sections) {
    offsets.push_back(offset);
    offset = align64(offset + s.data.size());
  }
  std::vector<std::uint8_t> file(offset, 0);
  const std::uint8_t magic[8] = {0x89, 'N', 'B', 'V', 'H', '\r', '\n', 0x1A};
  std::memcpy(file.data(), magic, 8);
  poke<std::uint16_t>(file, 8, 1);
  poke<std::uint16_t>(file, 10, 0);
  poke<std::uint32_t>(file, 12, 64);
  poke<std::uint64_t>(file, 16, offset);
  poke<std::uint32_t>(file, 24, std::uint32_t(sections.size()));
  poke<std::uint32_t>(file, 28, std::uint32_t(table));
  poke<std::uint32_t>(file, 32, 32);
  for (std::size_t i = 0; i < sections.size(); ++i) {
    const std::uint64_t e = table + 32 * i;
    std::memcpy(file.data() + e, sections[i].tag.data(), 4);
    poke<std::uint64_t>(file, e + 8, offsets[i]);
    poke<std::uint64_t>(file, e + 16, sections[i].data.size());
    poke<std::uint32_t>(file, e + 24, detail::crc32(sections[i].data.data(), sections[i].data.size()));
    if (!sections[i].data.empty())
      std::memcpy(file.data() + offsets[i], sections[i].data.data(), sections[i].data.size());
  }
  fix_header_crc(file);
  return file;
}

std::vector<SectionData> standard_sections(const ModelSpec& m, const std::vector<Node>& nodes,
                                           const std::vector<std::vector<std::uint16_t>>& tensors) {
  const std::string manifest = "{\n \"format_major\": 1,\n \"producer\": \"nbvh runtime tests\"\n}";
  const std::string onnx = "not really ONNX: the runtime never reads it";
  std::uint64_t total = 0;
  const auto entries = layout(m, &total);
  std::vector<std::uint8_t> weights(total, 0);
  for (std::size_t i = 0; i < entries.size(); ++i)
    std::memcpy(weights.data() + entries[i].offset, tensors.at(i).data(), tensors[i].size() * 2);
  std::vector<std::uint8_t> node_bytes(nodes.size() * sizeof(Node));
  std::memcpy(node_bytes.data(), nodes.data(), node_bytes.size());
  return {{"MANI", std::vector<std::uint8_t>(manifest.begin(), manifest.end())},
          {"MODL", pack_model(m, std::uint32_t(nodes.size()))},
          {"NODE", node_bytes},
          {"WGHT", weights},
          {"ONNX", std::vector<std::uint8_t>(onnx.begin(), onnx.end())}};
}

std::vector<std::uint8_t> build_bundle(const ModelSpec& m, const std::vector<Node>& nodes,
                                       const std::vector<std::vector<std::uint16_t>>& tensors) {
  return write_sections(standard_sections(m, nodes, tensors));
}

std::vector<std::uint8_t> small_bundle(unsigned seed) {
  ModelSpec m;
  std::mt19937 rng(seed);
  return build_bundle(m, small_nodes(), random_tensors(m, rng));
}

SectionRef find_section(const std::vector<std::uint8_t>& file, const char* tag) {
  const auto count = peek<std::uint32_t>(file, 24);
  const auto table = peek<std::uint32_t>(file, 28);
  for (std::uint32_t i = 0; i < count; ++i) {
    const std::uint64_t e = table + 32ull * i;
    if (std::memcmp(file.data() + e, tag, 4) == 0)
      return {e, peek<std::uint64_t>(file, e + 8), peek<std::uint64_t>(file, e + 16)};
  }
  throw std::runtime_error(std::string("no section ") + tag);
}

void fix_header_crc(std::vector<std::uint8_t>& file) {
  if (file.size() < 64) return;
  std::uint8_t header[64];
  std::memcpy(header, file.data(), 64);
  std::memset(header + 36, 0, 4);
  poke<std::uint32_t>(file, 36, detail::crc32(header, 64));
}

void fix_crcs(std::vector<std::uint8_t>& file) {
  if (file.size() < 64) return;
  const auto count = peek<std::uint32_t>(file, 24);
  const auto table = peek<std::uint32_t>(file, 28);
  for (std::uint32_t i = 0; i < count && i < 64; ++i) {
    const std::uint64_t e = table + 32ull * i;
    if (e + 32 > file.size()) break;
    const auto off = peek<std::uint64_t>(file, e + 8), size = peek<std::uint64_t>(file, e + 16);
    if (off <= file.size() && size <= file.size() - off)
      poke<std::uint32_t>(file, e + 24, detail::crc32(file.data() + off, size));
  }
  fix_header_crc(file);
}

Status decode_status(const std::vector<std::uint8_t>& file, std::string* message) {
  try {
    Bundle::decode(file.data(), file.size());
    if (message) message->clear();
    return Status::ok;
  } catch (const Error& e) {
    if (message) *message = e.what();
    return e.status();
  }
}

std::string temp_dir() {
  const char* base = std::getenv("TMPDIR");
  std::string pattern = std::string(base && *base ? base : "/tmp") + "/nbvh_runtime_test_XXXXXX";
  std::vector<char> buf(pattern.begin(), pattern.end());
  buf.push_back(0);
  if (!::mkdtemp(buf.data())) throw std::runtime_error("mkdtemp failed");
  return std::string(buf.data());
}

std::string write_temp(const std::vector<std::uint8_t>& bytes, const std::string& name) {
  const std::string path = temp_dir() + "/" + name;
  std::ofstream out(path, std::ios::binary);
  out.write(reinterpret_cast<const char*>(bytes.data()), std::streamsize(bytes.size()));
  return path;
}

// ---- the builder itself ---------------------------------------------------------------------------------------

TEST(BundleBuilder, FloatToHalfRoundTrips) {
  for (float f : {0.0f, -0.0f, 1.0f, -2.5f, 0.1f, 65504.0f, 6.1035156e-05f, 5.9604645e-08f, 1e-9f})
    EXPECT_NEAR(double(detail::half_to_float(float_to_half(f))), double(f), std::fabs(double(f)) * 1e-3 + 6e-8) << f;
}

TEST(BundleBuilder, MatchesTheSpecWorkedExample) {
  // docs/bundle-format.md §11: the MODL and NODE sections of the example are fully determined.
  const auto file = small_bundle();
  const auto modl = find_section(file, "MODL"), node = find_section(file, "NODE");
  EXPECT_EQ(modl.size, 624u);
  EXPECT_EQ(node.size, 160u);
  EXPECT_EQ(peek<std::uint32_t>(file, modl.entry_offset + 24), 0x30203B95u);
  EXPECT_EQ(peek<std::uint32_t>(file, node.entry_offset + 24), 0x93FF8120u);
  EXPECT_EQ(modl.offset % 64, 0u);
  EXPECT_EQ(file.size() % 64, 0u);
  const auto wght = find_section(file, "WGHT");
  EXPECT_EQ(wght.size, 832u);
}

}  // namespace nbvh::test
