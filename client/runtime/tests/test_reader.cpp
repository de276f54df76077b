// The bundle reader: accepts valid files, refuses every damage of docs/bundle-format.md §9 with the reference's
// status code, and never crashes on arbitrary bytes.
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <limits>

#include "bundle_builder.hpp"
#include "nbvh/runtime.hpp"

namespace nbvh::test {
namespace {

std::string message_of(const std::vector<std::uint8_t>& file) {
  std::string m;
  decode_status(file, &m);
  return m;
}

#define EXPECT_REFUSED(file, status, text)                                \
  do {                                                                    \
    std::string msg_;                                                     \
    EXPECT_EQ(decode_status(file, &msg_), status) << msg_;                \
    EXPECT_NE(msg_.find(text), std::string::npos) << "message: " << msg_; \
  } while (0)

// Offsets inside MODL (relative to the section).
constexpr std::uint64_t kLevels = 0, kFeatures = 4, kLog2 = 8, kBase = 12, kPoints = 16, kWidth = 20, kHidden = 24,
                        kOutputs = 28, kLods = 32, kNodes = 36, kGridEntries = 40, kTensorCount = 44, kScale = 64,
                        kNormMin = 68, kNormMax = 80, kEps = 92, kNormalScale = 96, kGuard = 100, kLevelTable = 112,
                        kTensorTable = 368;

// Apply an edit to MODL/NODE/any bytes and fix the CRCs, so the semantic check itself is what refuses the file.
template <class F>
std::vector<std::uint8_t> edited(F&& edit, unsigned seed = 0) {
  auto file = small_bundle(seed);
  edit(file);
  fix_crcs(file);
  return file;
}

std::uint64_t modl(const std::vector<std::uint8_t>& f) { return find_section(f, "MODL").offset; }

TEST(Reader, AcceptsAValidBundle) {
  const auto file = small_bundle();
  const Bundle b = Bundle::decode(file.data(), file.size());
  const ModelHeader& m = b.model();
  EXPECT_EQ(b.format_major(), 1);
  EXPECT_EQ(b.format_minor(), 0);
  EXPECT_EQ(b.file_size(), file.size());
  EXPECT_EQ(m.levels, 2u);
  EXPECT_EQ(m.features_per_level, 2u);
  EXPECT_EQ(m.grid_entries, 128u);
  ASSERT_EQ(m.grid.size(), 2u);
  EXPECT_EQ(m.grid[0].resolution, 4u);
  EXPECT_TRUE(m.grid[0].dense);
  EXPECT_EQ(m.grid[1].resolution, 8u);
  EXPECT_FALSE(m.grid[1].dense);
  EXPECT_EQ(m.grid[1].entry_offset, 64u);
  ASSERT_EQ(m.tensors.size(), 3u);
  EXPECT_EQ(m.tensors[1].offset, 512u);
  EXPECT_EQ(m.tensors[2].offset, 704u);
  EXPECT_EQ(b.node_count(), 5u);
  EXPECT_EQ(b.nodes()[2].child, 3u);
  EXPECT_EQ(b.nodes()[3].lod, 1u);
  EXPECT_FLOAT_EQ(m.depth_epsilon, 0.01f);
  EXPECT_EQ(b.sections().size(), 5u);
  EXPECT_EQ(b.weights_size(), 832u);
}

TEST(Reader, OpensAFileThroughMmap) {
  const auto file = small_bundle();
  const std::string path = write_temp(file);
  const Bundle b = Bundle::open(path);
  EXPECT_EQ(b.file_size(), file.size());
  EXPECT_EQ(b.node_count(), 5u);
  // The mapping stays valid when the Bundle moves.
  Bundle moved = std::move(const_cast<Bundle&>(b));
  EXPECT_EQ(moved.nodes()[0].child, 1u);
}

TEST(Reader, FileErrors) {
  const std::string dir = temp_dir();
  try {
    Bundle::open(dir + "/missing.nbvh");
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::unreadable);
    EXPECT_NE(std::string(e.what()).find("missing.nbvh"), std::string::npos);
  }
  try {
    Bundle::open(dir);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::unreadable);
  }
  const std::string empty = write_temp({}, "empty.nbvh");
  try {
    Bundle::open(empty);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::truncated);
    EXPECT_NE(std::string(e.what()).find("empty"), std::string::npos);
  }
  const std::string ok = write_temp(small_bundle());
  try {
    Bundle::open(ok, 1000);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::too_large);
  }
  if (::geteuid() != 0) {  // root reads anything
    ASSERT_EQ(::chmod(ok.c_str(), 0), 0);
    try {
      Bundle::open(ok);
      FAIL();
    } catch (const Error& e) {
      EXPECT_EQ(e.status(), Status::unreadable);
    }
  }
}

TEST(Reader, DecodeLimitsAndAlignment) {
  auto file = small_bundle();
  EXPECT_EQ(decode_status(file), Status::ok);
  try {
    Bundle::decode(file.data(), file.size(), 100);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::too_large);
  }
  std::vector<std::uint8_t> shifted(file.size() + 8);
  std::memcpy(shifted.data() + 1, file.data(), file.size());
  try {
    Bundle::decode(shifted.data() + 1, file.size());
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.status(), Status::invalid_argument);
  }
}

TEST(Reader, Magic) {
  auto file = small_bundle();
  file[1] = 'M';
  EXPECT_REFUSED(file, Status::not_a_bundle, "bad magic");
  // A text-mode transfer turns CR LF into LF: the magic is gone.
  auto text = small_bundle();
  text.erase(text.begin() + 5);
  EXPECT_REFUSED(text, Status::not_a_bundle, "magic");
  // 7-bit channel strips the high bit.
  auto seven = small_bundle();
  seven[0] &= 0x7F;
  EXPECT_REFUSED(seven, Status::not_a_bundle, "magic");
  EXPECT_REFUSED(std::vector<std::uint8_t>(64, 0), Status::not_a_bundle, "magic");
}

TEST(Reader, Versions) {
  auto future = small_bundle();
  poke<std::uint16_t>(future, 8, 2);  // header CRC now wrong too: the version is checked first
  EXPECT_REFUSED(future, Status::future_version, "2.0 is newer than this reader (1.2)");
  auto zero = small_bundle();
  poke<std::uint16_t>(zero, 8, 0);
  EXPECT_REFUSED(zero, Status::unsupported, "0.0 is not supported");
  auto minor = small_bundle();
  poke<std::uint16_t>(minor, 10, 7);  // a later minor is read
  fix_header_crc(minor);
  EXPECT_EQ(decode_status(minor), Status::ok);
}

TEST(Reader, Header) {
  auto crc = small_bundle();
  crc[40] ^= 1;  // a reserved byte: covered by the header CRC
  EXPECT_REFUSED(crc, Status::corrupt, "header checksum mismatch");
  auto hs = small_bundle();
  poke<std::uint32_t>(hs, 12, 65);
  fix_header_crc(hs);
  EXPECT_REFUSED(hs, Status::corrupt, "header size 65");
  auto es = small_bundle();
  poke<std::uint32_t>(es, 32, 16);
  fix_header_crc(es);
  EXPECT_REFUSED(es, Status::corrupt, "section entry size 16");
  auto longer = small_bundle();
  longer.resize(longer.size() + 64);
  EXPECT_REFUSED(longer, Status::corrupt, "but its header records");
  auto shorter = small_bundle();
  shorter.resize(shorter.size() - 64);
  EXPECT_REFUSED(shorter, Status::truncated, "but its header records");
  for (std::uint32_t count : {0u, 65u}) {
    auto f = small_bundle();
    poke<std::uint32_t>(f, 24, count);
    fix_header_crc(f);
    EXPECT_REFUSED(f, Status::corrupt, "section count");
  }
  auto low = small_bundle();
  poke<std::uint32_t>(low, 28, 32);
  fix_header_crc(low);
  EXPECT_REFUSED(low, Status::corrupt, "section table lies outside the file");
  auto past = small_bundle();
  poke<std::uint32_t>(past, 28, std::uint32_t(past.size() - 64));
  fix_header_crc(past);
  EXPECT_REFUSED(past, Status::corrupt, "section table lies outside the file");
  auto many = small_bundle();
  poke<std::uint32_t>(many, 28, 0xFFFFFFF0u);  // offset + table size overflows 32 bits
  fix_header_crc(many);
  EXPECT_REFUSED(many, Status::corrupt, "section table lies outside the file");
}

TEST(Reader, SectionTable) {
  const auto base = small_bundle();
  const auto mani = find_section(base, "MANI"), modl_s = find_section(base, "MODL");
  auto dup = base;
  std::memcpy(dup.data() + modl_s.entry_offset, "MANI", 4);
  EXPECT_REFUSED(dup, Status::corrupt, "section MANI appears twice");
  auto misaligned = base;
  poke<std::uint64_t>(misaligned, mani.entry_offset + 8, mani.offset + 8);
  EXPECT_REFUSED(misaligned, Status::corrupt, "misaligned or outside the file");
  auto before_table = base;
  poke<std::uint64_t>(before_table, mani.entry_offset + 8, 128);  // inside the table
  EXPECT_REFUSED(before_table, Status::corrupt, "misaligned or outside the file");
  auto outside = base;
  poke<std::uint64_t>(outside, mani.entry_offset + 16, base.size());
  EXPECT_REFUSED(outside, Status::corrupt, "misaligned or outside the file");
  auto huge = base;
  poke<std::uint64_t>(huge, mani.entry_offset + 16, ~std::uint64_t(0) - 100);  // offset + size overflows
  EXPECT_REFUSED(huge, Status::corrupt, "misaligned or outside the file");
  auto crc = base;
  crc[mani.offset] ^= 0x20;
  EXPECT_REFUSED(crc, Status::corrupt, "section MANI checksum mismatch");
  auto overlap = base;  // MODL grows over NODE (CRC fixed: the overlap check refuses it)
  const auto node_s = find_section(base, "NODE");
  poke<std::uint64_t>(overlap, modl_s.entry_offset + 16, node_s.offset - modl_s.offset + 8);
  fix_crcs(overlap);
  EXPECT_REFUSED(overlap, Status::corrupt, "overlap");
  auto missing = base;
  std::memcpy(missing.data() + find_section(base, "ONNX").entry_offset, "XTRA", 4);
  EXPECT_REFUSED(missing, Status::corrupt, "required section ONNX is missing");
  auto nonascii = base;
  nonascii[find_section(base, "ONNX").entry_offset] = 0xC3;
  EXPECT_REFUSED(nonascii, Status::corrupt, "required section ONNX is missing");
}

TEST(Reader, IgnoresWhatAMinorVersionMayAdd) {
  ModelSpec m;
  std::mt19937 rng(1);
  auto sections = standard_sections(m, small_nodes(), random_tensors(m, rng));
  // An unknown section, a zero-length unknown section, sections in another order.
  sections.insert(sections.begin() + 2, SectionData{"XTRA", {1, 2, 3}});
  sections.push_back(SectionData{"ZERO", {}});
  std::swap(sections[0], sections[4]);
  auto file = write_sections(sections);
  EXPECT_EQ(decode_status(file), Status::ok) << message_of(file);
  // Nonzero flags / reserved fields of section entries and nodes are ignored.
  const auto e = find_section(file, "NODE");
  poke<std::uint32_t>(file, e.entry_offset + 4, 0xFFFFFFFFu);
  poke<std::uint32_t>(file, e.entry_offset + 28, 0x12345678u);
  file[e.offset + 29] = 0xAB;  // node 0 flags
  fix_crcs(file);
  EXPECT_EQ(decode_status(file), Status::ok) << message_of(file);
  // A zero-length section inside another overlaps nothing (§5).
  auto zero_inside = file;
  const auto z = find_section(zero_inside, "ZERO");
  poke<std::uint64_t>(zero_inside, z.entry_offset + 8, find_section(zero_inside, "WGHT").offset + 64);
  fix_crcs(zero_inside);
  EXPECT_EQ(decode_status(zero_inside), Status::ok) << message_of(zero_inside);
}

TEST(Reader, ModelRanges) {
  struct Case {
    std::uint64_t at;
    std::uint32_t value;
    const char* text;
  };
  const Case u32_cases[] = {
      {kLevels, 0, "levels = 0"},
      {kLevels, 17, "levels = 17"},
      {kFeatures, 0, "features_per_level"},
      {kFeatures, 17, "features_per_level"},
      {kLog2, 3, "log2_table_size"},
      {kLog2, 27, "log2_table_size"},
      {kBase, 1, "base_resolution"},
      {kBase, 65537, "base_resolution"},
      {kPoints, 1, "points_per_segment"},
      {kPoints, 65, "points_per_segment"},
      {kWidth, 0, "MLP"},
      {kWidth, 1025, "MLP"},
      {kHidden, 0, "MLP"},
      {kHidden, 15, "MLP"},
      {kOutputs, 7, "output_count"},
      {kLods, 0, "lod_count"},
      {kLods, 17, "lod_count"},
      {kNodes, 0, "node_count"},
      {kTensorCount, 2, "tensor_count"},
      {kTensorCount, 17, "tensor_count"},
  };
  for (const Case& c : u32_cases) {
    const auto f = edited([&](auto& file) { poke<std::uint32_t>(file, modl(file) + c.at, c.value); });
    EXPECT_REFUSED(f, Status::corrupt, std::string("MODL: invalid ") + c.text);
  }
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  const struct {
    std::uint64_t at;
    float value;
    const char* text;
  } f32_cases[] = {
      {kScale, 0.99f, "per_level_scale"},
      {kScale, 4.01f, "per_level_scale"},
      {kScale, nan, "per_level_scale"},
      {kNormMin, nan, "normalisation box"},
      {kNormMax + 4, -0.1f, "normalisation box"},
      {kNormMax + 8, inf, "normalisation box"},
      {kEps, 0.0f, "depth epsilon"},
      {kEps, nan, "depth epsilon"},
      {kNormalScale, -1.0f, "depth epsilon"},
      {kGuard, inf, "depth epsilon"},
  };
  for (const auto& c : f32_cases) {
    const auto f = edited([&](auto& file) { poke<float>(file, modl(file) + c.at, c.value); });
    EXPECT_REFUSED(f, Status::corrupt, std::string("MODL: invalid ") + c.text);
  }
  // A negative guard is allowed (only finiteness is required).
  const auto guard = edited([&](auto& file) { poke<float>(file, modl(file) + kGuard, -0.5f); });
  EXPECT_EQ(decode_status(guard), Status::ok);
}

TEST(Reader, ConstantAlbedo) {
  // Format 1.1: MODL flag bit 0 and the three words after it hold a constant linear RGB albedo.
  constexpr std::uint64_t kFlags = 48, kAlbedo = 52;
  const auto plain = edited([](auto&) {});
  EXPECT_FALSE(Bundle::decode(plain.data(), plain.size()).model().has_constant_albedo);
  const auto set = edited([&](auto& f) {
    poke<std::uint32_t>(f, modl(f) + kFlags, 1);
    poke<float>(f, modl(f) + kAlbedo, 0.8f);
    poke<float>(f, modl(f) + kAlbedo + 4, 0.25f);
    poke<float>(f, modl(f) + kAlbedo + 8, 0.5f);
  });
  const Bundle b = Bundle::decode(set.data(), set.size());
  ASSERT_TRUE(b.model().has_constant_albedo);
  EXPECT_EQ(b.model().constant_albedo[0], 0.8f);
  EXPECT_EQ(b.model().constant_albedo[1], 0.25f);
  EXPECT_EQ(b.model().constant_albedo[2], 0.5f);
  for (float bad : {1.5f, -0.1f, std::numeric_limits<float>::quiet_NaN()}) {
    const auto f = edited([&](auto& file) {
      poke<std::uint32_t>(file, modl(file) + kFlags, 1);
      poke<float>(file, modl(file) + kAlbedo + 4, bad);
    });
    EXPECT_REFUSED(f, Status::corrupt, "constant albedo");
  }
  // Unknown flag bits are ignored (1.x readers), and without bit 0 the words mean nothing.
  const auto other = edited([&](auto& f) {
    poke<std::uint32_t>(f, modl(f) + kFlags, 12);
    poke<float>(f, modl(f) + kAlbedo, 7.0f);
  });
  EXPECT_EQ(decode_status(other), Status::ok);
}

TEST(Reader, PointNormalFlag) {
  // Format 1.2: flag bit 1 declares a point-normal MLP whose shape is at offsets 104 / 108 and whose layers
  // follow the chord network's: without them the tensor count is short.
  constexpr std::uint64_t kFlags = 48, kWidth = 104, kLayers = 108;
  const auto bad_shape = edited([&](auto& f) {
    poke<std::uint32_t>(f, modl(f) + kFlags, 2);
    poke<std::uint32_t>(f, modl(f) + kWidth, 0);
    poke<std::uint32_t>(f, modl(f) + kLayers, 2);
  });
  EXPECT_REFUSED(bad_shape, Status::corrupt, "point-normal MLP 2 x 0");
  const auto missing = edited([&](auto& f) {
    poke<std::uint32_t>(f, modl(f) + kFlags, 2);
    poke<std::uint32_t>(f, modl(f) + kWidth, 4);
    poke<std::uint32_t>(f, modl(f) + kLayers, 1);
  });
  EXPECT_REFUSED(missing, Status::corrupt, "tensor_count = 3, expected at least 5");
  // Without the flag the two words are reserved and ignored.
  const auto reserved = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kWidth, 7); });
  EXPECT_EQ(decode_status(reserved), Status::ok);
}

TEST(Reader, ModelTables) {
  const auto dtype = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 16 + 12, 5); });
  EXPECT_REFUSED(dtype, Status::unsupported, "tensor 1 has dtype code 5");
  // Format 1.2 codes, but one int8 layer among fp16 ones (the layers must be alike) / an fp32 network tensor.
  const auto mixed = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 16 + 12, 2); });
  EXPECT_REFUSED(mixed, Status::unsupported, "the layers all alike");
  const auto fp32 = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 12, 3); });
  EXPECT_REFUSED(fp32, Status::unsupported, "must each be fp16 or int8");
  // One more tensor than fp16 weights imply: the count disagrees with the dtypes.
  const auto count = edited([&](auto& f) {
    poke<std::uint32_t>(f, modl(f) + kTensorCount, 4);
    poke<std::uint32_t>(f, modl(f) + kTensorTable + 48 + 4, 1);
    poke<std::uint32_t>(f, modl(f) + kTensorTable + 48 + 8, 1);
    poke<std::uint32_t>(f, modl(f) + kTensorTable + 48 + 12, 1);
  });
  EXPECT_REFUSED(count, Status::corrupt, "tensor_count = 4, expected 3 for grid fp16 and layers fp16");
  const auto entries = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kGridEntries, 127); });
  EXPECT_REFUSED(entries, Status::corrupt, "grid has 127 entries, its configuration implies 128");
  for (std::uint64_t field = 0; field < 4; ++field) {
    const auto level = edited([&](auto& f) {
      const std::uint64_t at = modl(f) + kLevelTable + 16 + 4 * field;
      poke<std::uint32_t>(f, at, peek<std::uint32_t>(f, at) ^ 1u);
    });
    EXPECT_REFUSED(level, Status::corrupt, "level 1 table");
  }
  // The scale changes the implied table: the stored one then disagrees.
  const auto scale = edited([&](auto& f) { poke<float>(f, modl(f) + kScale, 2.5f); });
  EXPECT_REFUSED(scale, Status::corrupt, "level 1 table (8, 64, 64, 0) disagrees");
  const auto rows = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 16 + 4, 9); });
  EXPECT_REFUSED(rows, Status::corrupt, "tensor 1 is 9x12 fp16, expected 8x12 fp16");
  const auto odd = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 32, 705); });
  EXPECT_REFUSED(odd, Status::corrupt, "tensor 2 [705, +128) lies outside WGHT");
  const auto beyond = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 32, 706); });
  EXPECT_REFUSED(beyond, Status::corrupt, "lies outside WGHT (832 bytes)");
  const auto wrap = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 32, 0xFFFFFFFEu); });
  EXPECT_REFUSED(wrap, Status::corrupt, "lies outside WGHT");
  // Unused table entries are not checked.
  const auto unused = edited([&](auto& f) { poke<std::uint32_t>(f, modl(f) + kTensorTable + 16 * 10, 99); });
  EXPECT_EQ(decode_status(unused), Status::ok);
}

TEST(Reader, ModelSectionSize) {
  ModelSpec m;
  std::mt19937 rng(0);
  auto sections = standard_sections(m, small_nodes(), random_tensors(m, rng));
  sections[1].data.push_back(0);
  EXPECT_REFUSED(write_sections(sections), Status::corrupt, "MODL section is 625 bytes, expected 624");
  sections[1].data.resize(100);
  EXPECT_REFUSED(write_sections(sections), Status::corrupt, "MODL section is 100 bytes");
}

TEST(Reader, LevelRuleEdgeCases) {
  // Resolutions beyond 32 bits (B = 65536, s = 4, 16 levels) cannot match any stored table.
  const auto levels = grid_levels(16, 26, 65536, 4.0f);
  EXPECT_EQ(levels[15].resolution, 0xFFFFFFFFu);
  EXPECT_FALSE(levels[15].dense);
  // The f32 scale: B = 10, s = 1.4 -> 10 * 1.39999998 = 13.9999998 -> 13 (docs §12.1).
  EXPECT_EQ(grid_levels(2, 20, 10, 1.4f)[1].resolution, 13u);
  EXPECT_EQ(grid_levels(2, 20, 4, 2.0f)[1].resolution, 8u);
  EXPECT_EQ(grid_levels(1, 4, 2, 1.0f)[0].entries, 8u);   // 2^3 = 8 <= 16: dense
  EXPECT_EQ(grid_levels(1, 4, 3, 1.0f)[0].entries, 16u);  // 27 > 16: hashed
}

TEST(Reader, Nodes) {
  ModelSpec m;
  std::mt19937 rng(0);
  auto sections = standard_sections(m, small_nodes(), random_tensors(m, rng));
  auto odd = sections;
  odd[2].data.resize(150);
  EXPECT_REFUSED(write_sections(odd), Status::corrupt, "NODE section is 150 bytes, not a multiple of 32");
  auto fewer = sections;
  fewer[2].data.resize(128);
  EXPECT_REFUSED(write_sections(fewer), Status::corrupt, "NODE holds 4 nodes, MODL says 5");
  auto nodes = [&](auto&& edit) {
    auto n = small_nodes();
    edit(n);
    return build_bundle(m, n, random_tensors(m, rng));
  };
  EXPECT_REFUSED(nodes([](auto& n) { n[2].child = 4; }), Status::corrupt, "points outside the node array");
  EXPECT_REFUSED(nodes([](auto& n) { n[2].child = 0xFFFFFFFFu; }), Status::corrupt, "points outside");
  EXPECT_REFUSED(nodes([](auto& n) { n[3].child = 1; }), Status::corrupt, "precedes its parent");
  EXPECT_REFUSED(nodes([](auto& n) { n[1].child = 1; }), Status::corrupt, "precedes its parent");
  EXPECT_REFUSED(nodes([](auto& n) { n[4].lod = 2; }), Status::corrupt, "beyond lod_count 2");
  EXPECT_REFUSED(nodes([](auto& n) { n[3].bmax[1] = std::numeric_limits<float>::quiet_NaN(); }), Status::corrupt,
                 "non-finite box");
  EXPECT_REFUSED(nodes([](auto& n) { n[0].bmin[2] = -std::numeric_limits<float>::infinity(); }), Status::corrupt,
                 "non-finite box");
  EXPECT_REFUSED(nodes([](auto& n) { n[1].bmin[0] = 0.75f; }), Status::corrupt, "min > max");
  // Flat boxes are allowed; the tree properties the reference does not check are not checked either.
  EXPECT_EQ(decode_status(nodes([](auto& n) { n[1].bmax[0] = n[1].bmin[0]; })), Status::ok);
  EXPECT_EQ(decode_status(nodes([](auto& n) { n[3].lod = 0; })), Status::ok);
}

// Every single-bit flip: refused exactly where the spec says bytes are covered, accepted where they are ignored
// (padding, section-entry flags/reserved).
TEST(Reader, EverySingleBitFlip) {
  const auto base = small_bundle(3);
  const std::size_t size = base.size();
  std::vector<char> ignored(size, 1);
  for (std::size_t i = 0; i < 64; ++i) ignored[i] = 0;
  const auto count = peek<std::uint32_t>(base, 24);
  for (std::uint32_t s = 0; s < count; ++s) {
    const std::uint64_t e = 64 + 32ull * s;
    for (std::uint64_t i = 0; i < 32; ++i) ignored[e + i] = (i >= 4 && i < 8) || i >= 28;
    const auto off = peek<std::uint64_t>(base, e + 8), len = peek<std::uint64_t>(base, e + 16);
    for (std::uint64_t i = 0; i < len; ++i) ignored[off + i] = 0;
  }
  int refused = 0, accepted = 0;
  auto file = base;
  for (std::size_t i = 0; i < size; ++i) {
    for (int bit = 0; bit < 8; ++bit) {
      file[i] ^= std::uint8_t(1u << bit);
      std::string msg;
      const Status st = decode_status(file, &msg);
      if (ignored[i]) {
        EXPECT_EQ(st, Status::ok) << "byte " << i << " bit " << bit << ": " << msg;
        ++accepted;
      } else {
        EXPECT_NE(st, Status::ok) << "byte " << i << " bit " << bit;
        EXPECT_FALSE(msg.empty());
        ++refused;
      }
      file[i] ^= std::uint8_t(1u << bit);
    }
  }
  EXPECT_GT(refused, 8 * 1800);  // header, table and the ~1.8 KB of section data
  EXPECT_GT(accepted, 8 * 100);
}

TEST(Reader, EveryTruncation) {
  const auto base = small_bundle(4);
  for (std::size_t n = 0; n < base.size(); ++n) {
    std::vector<std::uint8_t> cut(base.begin(), base.begin() + std::ptrdiff_t(n));
    std::string msg;
    const Status st = decode_status(cut, &msg);
    EXPECT_EQ(st, Status::truncated) << n << ": " << msg;
  }
}

// Random damage of every kind must never crash (run under NBVH_SANITIZE=ON to catch memory errors), and any
// file that is accepted must be safe to trace.
TEST(Reader, RandomDamageNeverCrashes) {
  std::mt19937 rng(12345);
  const auto base = small_bundle(5);
  int accepted = 0;
  for (int iter = 0; iter < 4000; ++iter) {
    auto file = base;
    std::uniform_int_distribution<int> kind(0, 5);
    const int k = kind(rng);
    const int flips = 1 + int(rng() % 8);
    for (int j = 0; j < flips; ++j) file[rng() % file.size()] ^= std::uint8_t(1 + rng() % 255);
    if (k == 1) file.resize(rng() % (file.size() + 1));
    if (k == 2) file.resize(file.size() + rng() % 200, std::uint8_t(rng()));
    if (k >= 3) fix_crcs(file);  // damage that checksums do not catch: the semantic checks must
    if (k == 4) fix_header_crc(file);
    std::string msg;
    const Status st = decode_status(file, &msg);
    if (st == Status::ok) ++accepted;
    else EXPECT_FALSE(msg.empty());
  }
  EXPECT_GT(accepted, 0);
}

// Structured damage with valid checksums: random values in every MODL and NODE field. Accepted files are traced.
TEST(Reader, RandomFieldValuesWithValidChecksums) {
  std::mt19937 rng(777);
  const auto base = small_bundle(6);
  const auto m = find_section(base, "MODL"), n = find_section(base, "NODE");
  int accepted = 0;
  for (int iter = 0; iter < 3000; ++iter) {
    auto file = base;
    const int edits = 1 + int(rng() % 3);
    for (int j = 0; j < edits; ++j) {
      const bool in_model = rng() % 2;
      const std::uint64_t base_off = in_model ? m.offset : n.offset;
      const std::uint64_t words = (in_model ? m.size : n.size) / 4;
      const std::uint64_t at = base_off + 4 * (rng() % words);
      const std::uint32_t choices[] = {
          0u,  1u,  2u,          3u,          5u,          7u,          8u,
          16u, 64u, 0xFFFFFFFFu, 0x7FC00000u, 0x3F800000u, 0xBF800000u, std::uint32_t(rng())};
      poke<std::uint32_t>(file, at, choices[rng() % (sizeof choices / sizeof choices[0])]);
    }
    fix_crcs(file);
    try {
      Bundle b = Bundle::decode(file.data(), file.size());
      ++accepted;
      OpenOptions o;
      o.threads = 1;
      Runtime rt(std::move(b), o);
      std::vector<float> org = {0.5f, 0.5f, -1.0f, 0.2f, 0.7f, 0.5f}, dir = {0, 0, 1, 1, 0.1f, 0};
      std::vector<nbvh_hit> hits(2);
      rt.closest_hit({org.data(), dir.data(), nullptr, nullptr, nullptr, 2}, hits.data());
    } catch (const Error& e) {
      EXPECT_NE(e.status(), Status::ok);
    }
  }
  EXPECT_GT(accepted, 0);
}

}  // namespace
}  // namespace nbvh::test
