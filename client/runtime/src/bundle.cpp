// Bundle reader: every check of docs/bundle-format.md §9, in the order of the Python reference reader
// (nbvh.client.bundle.codec / model_header), with the same status codes. MANI and ONNX are not parsed.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <sstream>
#include <string>
#include <utility>

#include "crc32.hpp"
#include "mapped_file.hpp"
#include "nbvh/runtime.hpp"

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "the runtime reads the little-endian file in place");

namespace nbvh {
namespace {

constexpr unsigned char kMagic[8] = {0x89, 'N', 'B', 'V', 'H', '\r', '\n', 0x1A};
constexpr std::uint32_t kHeaderSize = 64;
constexpr std::uint32_t kEntrySize = 32;
constexpr std::uint32_t kMaxSections = 64;
constexpr std::uint64_t kAlignment = 64;
constexpr std::size_t kModelFixedSize = 112;
constexpr std::size_t kModelSectionSize = kModelFixedSize + kMaxLevels * 16 + kMaxTensors * 16;  // 624
const char* dtype_name(std::uint32_t code) {
  switch (code) {
    case 1: return "fp16";
    case 2: return "int8";
    case 3: return "fp32";
    default: return "unknown";
  }
}
static_assert(kModelSectionSize == 624, "MODL is 624 bytes");

template <class T>
T load(const std::uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

[[noreturn]] void fail(Status status, const std::string& message) { throw Error(status, message); }

std::string tag_name(const std::uint8_t* tag) {
  // As Python's tag.decode("ascii", "replace"): non-ASCII bytes become U+FFFD.
  std::string s;
  for (int i = 0; i < 4; ++i) {
    if (tag[i] < 0x80) s += char(tag[i]);
    else s += "\xEF\xBF\xBD";
  }
  return s;
}

std::string fmt_float(double v) {
  std::ostringstream out;
  out.precision(9);
  out << v;
  return out.str();
}

struct Level64 {
  std::uint64_t resolution, entries, entry_offset;
  bool dense;
};

// The level rule of §6.2 with unbounded (64-bit) results, as the Python reference computes it with ints.
std::vector<Level64> levels64(std::uint32_t levels, std::uint32_t log2_table_size, std::uint32_t base_resolution,
                              float per_level_scale) {
  const std::uint64_t table = std::uint64_t(1) << std::min<std::uint32_t>(log2_table_size, 62);
  const double scale = per_level_scale;  // the stored f32 value, widened (Python: float(np.float32(s)))
  std::vector<Level64> out;
  std::uint64_t offset = 0;
  for (std::uint32_t l = 0; l < levels; ++l) {
    const double r = std::floor(double(base_resolution) * std::pow(scale, double(l)) + 1e-9);
    std::uint64_t res;
    if (!(r >= 2.0)) res = 2;
    else if (r >= 1.8e19) res = std::numeric_limits<std::uint64_t>::max();
    else res = static_cast<std::uint64_t>(r);
    const bool dense = res < (1u << 21) && res * res * res <= table;
    const std::uint64_t entries = dense ? res * res * res : table;
    out.push_back({res, entries, offset, dense});
    offset += entries;
  }
  return out;
}

const char* const kRequired[] = {"MANI", "MODL", "NODE", "WGHT", "ONNX"};

ModelHeader unpack_model(const std::uint8_t* data, std::uint64_t size, std::uint64_t weights_size) {
  if (size != kModelSectionSize)
    fail(Status::corrupt,
         "MODL section is " + std::to_string(size) + " bytes, expected " + std::to_string(kModelSectionSize));
  ModelHeader m;
  std::uint32_t u[16];
  float f[12];
  std::memcpy(u, data, sizeof u);
  std::memcpy(f, data + 64, sizeof f);
  m.levels = u[0];
  m.features_per_level = u[1];
  m.log2_table_size = u[2];
  m.base_resolution = u[3];
  m.points_per_segment = u[4];
  m.mlp_width = u[5];
  m.mlp_hidden_layers = u[6];
  m.output_count = u[7];
  m.lod_count = u[8];
  m.node_count = u[9];
  m.grid_entries = u[10];
  m.tensor_count = u[11];
  m.per_level_scale = f[0];
  for (int k = 0; k < 3; ++k) {
    m.norm_min[k] = f[1 + k];
    m.norm_max[k] = f[4 + k];
  }
  m.depth_epsilon = f[7];
  m.normal_scale = f[8];
  m.self_hit_guard = f[9];
  constexpr std::uint32_t kFlagConstantAlbedo = 1;  // docs/bundle-format.md 6.2; other bits are ignored (1.x)
  if (u[12] & kFlagConstantAlbedo) {
    std::memcpy(m.constant_albedo.data(), &u[13], sizeof(float) * 3);
    for (float a : m.constant_albedo)
      if (!(std::isfinite(a) && a >= 0.0f && a <= 1.0f))
        fail(Status::corrupt, "MODL: constant albedo is not in [0, 1]");
    m.has_constant_albedo = true;
  }
  constexpr std::uint32_t kFlagPointNormals = 2;  // 1.2: offsets 104 and 108 then hold the point MLP's shape
  if (u[12] & kFlagPointNormals) {
    m.has_point_normals = true;
    m.point_normal_width = load<std::uint32_t>(data + 104);
    m.point_normal_layers = load<std::uint32_t>(data + 108);
  }
  const std::uint64_t point_tensors = m.has_point_normals ? std::uint64_t(m.point_normal_layers) + 1 : 0;

  const double scale = m.per_level_scale;
  bool norm_ok = true;
  for (int k = 0; k < 3; ++k)
    norm_ok = norm_ok && std::isfinite(m.norm_min[k]) && std::isfinite(m.norm_max[k]) && m.norm_max[k] > m.norm_min[k];
  const bool params_ok = std::isfinite(m.depth_epsilon) && std::isfinite(m.normal_scale) &&
                         std::isfinite(m.self_hit_guard) && m.depth_epsilon > 0 && m.normal_scale > 0;
  const std::uint32_t H = m.mlp_hidden_layers;
  const struct {
    bool ok;
    std::string what;
  } checks[] = {
      {1 <= m.levels && m.levels <= kMaxLevels, "levels = " + std::to_string(m.levels) + " (1..16)"},
      {1 <= m.features_per_level && m.features_per_level <= 16,
       "features_per_level = " + std::to_string(m.features_per_level) + " (1..16)"},
      {4 <= m.log2_table_size && m.log2_table_size <= 26,
       "log2_table_size = " + std::to_string(m.log2_table_size) + " (4..26)"},
      {2 <= m.base_resolution && m.base_resolution <= (1u << 16),
       "base_resolution = " + std::to_string(m.base_resolution)},
      {1.0 <= scale && scale <= 4.0, "per_level_scale = " + fmt_float(scale)},
      {2 <= m.points_per_segment && m.points_per_segment <= 64,
       "points_per_segment = " + std::to_string(m.points_per_segment) + " (2..64)"},
      {1 <= m.mlp_width && m.mlp_width <= 1024 && 1 <= H && H <= kMaxTensors - 2,
       "MLP " + std::to_string(H) + " x " + std::to_string(m.mlp_width) + " (at most " +
           std::to_string(kMaxTensors - 2) + " layers)"},
      {m.output_count == kOutputCount, "output_count = " + std::to_string(m.output_count) + " (this version reads 8)"},
      {1 <= m.lod_count && m.lod_count <= 16, "lod_count = " + std::to_string(m.lod_count) + " (1..16)"},
      {m.node_count >= 1, "node_count = " + std::to_string(m.node_count)},
      {!m.has_point_normals || (1 <= m.point_normal_width && m.point_normal_width <= 1024 &&
                                1 <= m.point_normal_layers && m.point_normal_layers <= 13),
       "point-normal MLP " + std::to_string(m.point_normal_layers) + " x " + std::to_string(m.point_normal_width)},
      {std::uint64_t(H) + 2 + point_tensors <= m.tensor_count && m.tensor_count <= kMaxTensors,
       "tensor_count = " + std::to_string(m.tensor_count) + ", expected at least " +
           std::to_string(std::uint64_t(H) + 2 + point_tensors)},
      {norm_ok, "normalisation box is empty or not finite"},
      {params_ok, "depth epsilon / normal scale invalid"},
  };
  for (const auto& c : checks)
    if (!c.ok) fail(Status::corrupt, "MODL: invalid " + c.what);

  const std::size_t tensor_table = kModelFixedSize + kMaxLevels * 16;
  m.tensors.resize(m.tensor_count);
  for (std::uint32_t i = 0; i < m.tensor_count; ++i) {
    const std::uint8_t* e = data + tensor_table + 16 * i;
    const auto dtype = load<std::uint32_t>(e + 12);
    if (dtype < 1 || dtype > 3)
      fail(Status::unsupported, "MODL: tensor " + std::to_string(i) + " has dtype code " + std::to_string(dtype) +
                                    "; this reader knows fp16 (1), int8 (2), fp32 (3)");
    m.tensors[i] = TensorEntry{load<std::uint32_t>(e), load<std::uint32_t>(e + 4), load<std::uint32_t>(e + 8),
                               static_cast<Dtype>(dtype)};
  }
  const std::uint32_t network = std::uint32_t(H + 2 + point_tensors);
  {
    const auto grid = m.tensors[0].dtype, layer = m.tensors[1].dtype;
    bool alike = true;
    for (std::uint32_t i = 1; i < network; ++i) alike = alike && m.tensors[i].dtype == layer;
    auto storable = [](Dtype d) { return d == Dtype::fp16 || d == Dtype::int8; };
    if (!storable(grid) || !storable(layer) || !alike) {
      std::string got;
      for (std::uint32_t i = 0; i < network; ++i)
        got += std::string(i ? ", " : "") + dtype_name(std::uint32_t(m.tensors[i].dtype));
      fail(Status::unsupported,
           "MODL: the grid table and the layers must each be fp16 or int8, the layers all alike (got " + got + ")");
    }
    m.grid_dtype = grid;
    m.mlp_dtype = layer;
    const std::uint64_t expected =
        std::uint64_t(network) + (grid == Dtype::int8 ? 1 : 0) + (layer == Dtype::int8 ? 1 : 0);
    if (m.tensor_count != expected)
      fail(Status::corrupt, "MODL: tensor_count = " + std::to_string(m.tensor_count) + ", expected " +
                                std::to_string(expected) + " for grid " + dtype_name(std::uint32_t(grid)) +
                                " and layers " + dtype_name(std::uint32_t(layer)));
  }

  const std::vector<Level64> rule = levels64(m.levels, m.log2_table_size, m.base_resolution, m.per_level_scale);
  std::uint64_t implied = 0;
  for (const auto& g : rule) implied += g.entries;
  if (implied != m.grid_entries)
    fail(Status::corrupt, "MODL: grid has " + std::to_string(m.grid_entries) + " entries, its configuration implies " +
                              std::to_string(implied));
  for (std::uint32_t l = 0; l < m.levels; ++l) {
    const std::uint8_t* e = data + kModelFixedSize + 16 * l;
    const std::uint32_t stored[4] = {load<std::uint32_t>(e), load<std::uint32_t>(e + 4), load<std::uint32_t>(e + 8),
                                     load<std::uint32_t>(e + 12)};
    const Level64& g = rule[l];
    if (stored[0] != g.resolution || stored[1] != g.entries || stored[2] != g.entry_offset ||
        stored[3] != std::uint32_t(g.dense))
      fail(Status::corrupt, "MODL: level " + std::to_string(l) + " table (" + std::to_string(stored[0]) + ", " +
                                std::to_string(stored[1]) + ", " + std::to_string(stored[2]) + ", " +
                                std::to_string(stored[3]) + ") disagrees with the configuration");
  }

  m.grid = grid_levels(m.levels, m.log2_table_size, m.base_resolution, m.per_level_scale);

  // Required shapes: grid (entries x F), layer0 (W x P*L*F), W x W ..., output (8 x W); then the scales.
  struct Spec {
    std::uint64_t rows, cols;
    Dtype dtype;
  };
  std::vector<Spec> shapes;
  shapes.push_back({m.grid_entries, m.features_per_level, m.grid_dtype});
  std::uint64_t in = std::uint64_t(m.points_per_segment) * m.levels * m.features_per_level;
  for (std::uint32_t i = 0; i < H; ++i) {
    shapes.push_back({m.mlp_width, in, m.mlp_dtype});
    in = m.mlp_width;
  }
  shapes.push_back({m.output_count, in, m.mlp_dtype});
  if (m.has_point_normals) {  // grid features of one point -> W_n x K -> 3
    std::uint64_t pin = std::uint64_t(m.levels) * m.features_per_level;
    for (std::uint32_t i = 0; i < m.point_normal_layers; ++i) {
      shapes.push_back({m.point_normal_width, pin, m.mlp_dtype});
      pin = m.point_normal_width;
    }
    shapes.push_back({3, pin, m.mlp_dtype});
  }
  if (m.grid_dtype == Dtype::int8) shapes.push_back({m.levels, m.features_per_level, Dtype::fp32});
  if (m.mlp_dtype == Dtype::int8) {
    std::uint64_t rows = 0;
    for (std::uint32_t i = 1; i < network; ++i) rows += shapes[i].rows;
    shapes.push_back({rows, 1, Dtype::fp32});
  }
  for (std::uint32_t i = 0; i < m.tensor_count; ++i) {
    const TensorEntry& t = m.tensors[i];
    if (t.rows != shapes[i].rows || t.cols != shapes[i].cols || t.dtype != shapes[i].dtype)
      fail(Status::corrupt, "MODL: tensor " + std::to_string(i) + " is " + std::to_string(t.rows) + "x" +
                                std::to_string(t.cols) + " " + dtype_name(std::uint32_t(t.dtype)) + ", expected " +
                                std::to_string(shapes[i].rows) + "x" + std::to_string(shapes[i].cols) + " " +
                                dtype_name(std::uint32_t(shapes[i].dtype)));
    if (t.offset % dtype_size(t.dtype) || std::uint64_t(t.offset) + t.nbytes() > weights_size)
      fail(Status::corrupt, "MODL: tensor " + std::to_string(i) + " [" + std::to_string(t.offset) + ", +" +
                                std::to_string(t.nbytes()) + ") lies outside WGHT (" + std::to_string(weights_size) +
                                " bytes)");
  }
  return m;
}

void validate_nodes(const Node* nodes, std::uint64_t count, const ModelHeader& m) {
  if (count != m.node_count)
    fail(Status::corrupt, "NODE holds " + std::to_string(count) + " nodes, MODL says " + std::to_string(m.node_count));
  // One pass per rule, as the vectorised reference applies them (the first failing rule is reported).
  for (std::uint64_t i = 0; i < count; ++i) {
    const std::uint64_t c = nodes[i].child;
    if (c != 0 && c + 1 >= count) fail(Status::corrupt, "NODE: a child index points outside the node array");
  }
  for (std::uint64_t i = 0; i < count; ++i) {
    const std::uint64_t c = nodes[i].child;
    if (c != 0 && c <= i) fail(Status::corrupt, "NODE: a child precedes its parent (the tree must be stored top-down)");
  }
  for (std::uint64_t i = 0; i < count; ++i)
    if (nodes[i].lod >= m.lod_count)
      fail(Status::corrupt, "NODE: a node's LoD is beyond lod_count " + std::to_string(m.lod_count));
  for (std::uint64_t i = 0; i < count; ++i)
    for (int k = 0; k < 3; ++k)
      if (!std::isfinite(nodes[i].bmin[k]) || !std::isfinite(nodes[i].bmax[k]))
        fail(Status::corrupt, "NODE: non-finite box");
  for (std::uint64_t i = 0; i < count; ++i)
    for (int k = 0; k < 3; ++k)
      if (nodes[i].bmin[k] > nodes[i].bmax[k]) fail(Status::corrupt, "NODE: a box has min > max");
}

}  // namespace

const char* status_name(Status status) noexcept { return nbvh_status_string(static_cast<nbvh_status>(status)); }

std::vector<GridLevel> grid_levels(std::uint32_t levels, std::uint32_t log2_table_size, std::uint32_t base_resolution,
                                   float per_level_scale) {
  std::vector<GridLevel> out;
  for (const Level64& g : levels64(levels, log2_table_size, base_resolution, per_level_scale)) {
    const std::uint64_t cap = std::numeric_limits<std::uint32_t>::max();
    GridLevel level;
    level.resolution = static_cast<std::uint32_t>(std::min(g.resolution, cap));
    level.entries = static_cast<std::uint32_t>(std::min(g.entries, cap));
    level.entry_offset = static_cast<std::uint32_t>(std::min(g.entry_offset, cap));
    level.dense = g.dense;
    out.push_back(level);
  }
  return out;
}

Bundle::Bundle(Bundle&&) noexcept = default;
Bundle& Bundle::operator=(Bundle&&) noexcept = default;
Bundle::~Bundle() = default;

const std::uint16_t* Bundle::tensor(std::size_t i) const {
  if (i >= model_.tensors.size()) throw Error(Status::invalid_argument, "tensor index out of range");
  if (model_.tensors[i].dtype != Dtype::fp16) throw Error(Status::invalid_argument, "tensor is not fp16");
  return reinterpret_cast<const std::uint16_t*>(weights_ + model_.tensors[i].offset);
}

const std::uint8_t* Bundle::tensor_bytes(std::size_t i) const {
  if (i >= model_.tensors.size()) throw Error(Status::invalid_argument, "tensor index out of range");
  return weights_ + model_.tensors[i].offset;
}

Bundle Bundle::open(const std::string& path, std::uint64_t max_bytes) {
  Bundle b;
  b.file_ = MappedFile::open(path, max_bytes);
  b.data_ = b.file_->data();
  b.size_ = b.file_->size();
  b.validate(max_bytes);
  return b;
}

Bundle Bundle::decode(const void* data, std::size_t size, std::uint64_t max_bytes) {
  if (!data && size) throw Error(Status::invalid_argument, "null buffer");
  if (reinterpret_cast<std::uintptr_t>(data) % 8)
    throw Error(Status::invalid_argument, "the bundle buffer must be 8-byte aligned");
  Bundle b;
  b.data_ = static_cast<const std::uint8_t*>(data);
  b.size_ = size;
  b.validate(max_bytes);
  return b;
}

void Bundle::validate(std::uint64_t max_bytes) {
  const std::uint8_t* buf = data_;
  const std::uint64_t size = size_;
  if (size > max_bytes)
    fail(Status::too_large,
         "bundle is " + std::to_string(size) + " bytes, over the limit of " + std::to_string(max_bytes));
  if (size < kHeaderSize)
    fail(Status::truncated, "file is " + std::to_string(size) + " bytes, shorter than the 64-byte header");
  if (std::memcmp(buf, kMagic, 8) != 0) fail(Status::not_a_bundle, "bad magic: not an .nbvh bundle");
  const auto major = load<std::uint16_t>(buf + 8), minor = load<std::uint16_t>(buf + 10);
  const auto header_size = load<std::uint32_t>(buf + 12);
  const auto file_size = load<std::uint64_t>(buf + 16);
  const auto count = load<std::uint32_t>(buf + 24);
  const auto table_offset = load<std::uint32_t>(buf + 28);
  const auto entry_size = load<std::uint32_t>(buf + 32);
  const auto header_crc = load<std::uint32_t>(buf + 36);
  const std::string version = std::to_string(major) + "." + std::to_string(minor);
  if (major > NBVH_FORMAT_MAJOR)
    fail(Status::future_version, "bundle format " + version + " is newer than this reader (" +
                                     std::to_string(NBVH_FORMAT_MAJOR) + "." + std::to_string(NBVH_FORMAT_MINOR) +
                                     "); upgrade nbvh");
  if (major < 1) fail(Status::unsupported, "bundle format " + version + " is not supported");
  std::uint8_t header[kHeaderSize];
  std::memcpy(header, buf, kHeaderSize);
  std::memset(header + 36, 0, 4);
  if (detail::crc32(header, kHeaderSize) != header_crc) fail(Status::corrupt, "header checksum mismatch");
  if (header_size != kHeaderSize || entry_size != kEntrySize)
    fail(Status::corrupt, "header size " + std::to_string(header_size) + " / section entry size " +
                              std::to_string(entry_size) + " unexpected");
  if (file_size != size)
    fail(size < file_size ? Status::truncated : Status::corrupt,
         "file is " + std::to_string(size) + " bytes but its header records " + std::to_string(file_size));
  if (count < 1 || count > kMaxSections)
    fail(Status::corrupt, "section count " + std::to_string(count) + " out of range");
  const std::uint64_t table_end = std::uint64_t(table_offset) + std::uint64_t(count) * entry_size;
  if (table_offset < kHeaderSize || table_end > size) fail(Status::corrupt, "section table lies outside the file");

  struct Span {
    std::uint64_t begin, end;
    std::string name;
  };
  std::vector<Span> spans;
  sections_.clear();
  for (std::uint32_t i = 0; i < count; ++i) {
    const std::uint8_t* e = buf + table_offset + std::uint64_t(i) * entry_size;
    const auto off = load<std::uint64_t>(e + 8), length = load<std::uint64_t>(e + 16);
    const auto crc = load<std::uint32_t>(e + 24);
    const std::string name = tag_name(e);
    for (const auto& s : sections_)
      if (std::memcmp(s.tag, e, 4) == 0) fail(Status::corrupt, "section " + name + " appears twice");
    if (off % kAlignment || off < table_end || length > size || off > size - length)
      fail(Status::corrupt, "section " + name + " [" + std::to_string(off) + ", +" + std::to_string(length) +
                                ") is misaligned or outside the file");
    if (detail::crc32(buf + off, static_cast<std::size_t>(length)) != crc)
      fail(Status::corrupt, "section " + name + " checksum mismatch");
    Section s{};
    std::memcpy(s.tag, e, 4);
    s.tag[4] = 0;
    s.offset = off;
    s.size = length;
    sections_.push_back(s);
    spans.push_back({off, off + length, name});
  }
  // Overlap: zero-length sections overlap nothing (§5).
  std::sort(spans.begin(), spans.end(),
            [](const Span& a, const Span& b) { return a.begin != b.begin ? a.begin < b.begin : a.end < b.end; });
  const Span* previous = nullptr;
  for (const Span& s : spans) {
    if (s.begin == s.end) continue;
    if (previous && s.begin < previous->end)
      fail(Status::corrupt, "sections " + previous->name + " and " + s.name + " overlap");
    if (!previous || s.end > previous->end) previous = &s;
  }
  auto find = [&](const char* tag) -> const Section* {
    for (const auto& s : sections_)
      if (std::memcmp(s.tag, tag, 4) == 0) return &s;
    return nullptr;
  };
  for (const char* tag : kRequired)
    if (!find(tag)) fail(Status::corrupt, std::string("required section ") + tag + " is missing");

  const Section* wght = find("WGHT");
  const Section* modl = find("MODL");
  const Section* node = find("NODE");
  weights_ = buf + wght->offset;
  weights_size_ = wght->size;
  model_ = unpack_model(buf + modl->offset, modl->size, weights_size_);
  if (node->size % sizeof(Node))
    fail(Status::corrupt, "NODE section is " + std::to_string(node->size) + " bytes, not a multiple of 32");
  nodes_ = reinterpret_cast<const Node*>(buf + node->offset);
  validate_nodes(nodes_, node->size / sizeof(Node), model_);
  for (std::uint32_t i = model_.network_tensor_count(); i < model_.tensor_count; ++i) {
    const TensorEntry& t = model_.tensors[i];
    const std::uint64_t count = std::uint64_t(t.rows) * t.cols;
    for (std::uint64_t k = 0; k < count; ++k) {
      const float v = load<float>(weights_ + t.offset + 4 * k);
      if (!(std::isfinite(v) && v > 0.0f))
        fail(Status::corrupt,
             "MODL: scale tensor " + std::to_string(i) + " holds a value that is not finite and positive");
    }
  }
  major_ = major;
  minor_ = minor;
}

}  // namespace nbvh
