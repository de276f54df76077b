// nbvh native runtime: C++ API.
//
//   nbvh::Runtime rt = ...;                       // see Runtime::open
//   auto rt = nbvh::Runtime::open("asset.nbvh", {/*threads*/ 0});
//   std::vector<nbvh_hit> hits(n);
//   rt->closest_hit({origins, directions, tmin, tmax, lods, n}, hits.data());
//
// Errors are reported by throwing nbvh::Error (a std::runtime_error carrying an nbvh::Status). The C API
// (nbvh.h) wraps this one and never lets an exception out.
#ifndef NBVH_RUNTIME_HPP
#define NBVH_RUNTIME_HPP

#include <array>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "nbvh/nbvh.h"

namespace nbvh {

enum class Status : int {
  ok = NBVH_OK,
  not_a_bundle = NBVH_ERROR_NOT_A_BUNDLE,
  future_version = NBVH_ERROR_FUTURE_VERSION,
  unsupported = NBVH_ERROR_UNSUPPORTED,
  corrupt = NBVH_ERROR_CORRUPT,
  truncated = NBVH_ERROR_TRUNCATED,
  too_large = NBVH_ERROR_TOO_LARGE,
  unreadable = NBVH_ERROR_UNREADABLE,
  invalid_argument = NBVH_ERROR_INVALID_ARGUMENT,
  out_of_memory = NBVH_ERROR_OUT_OF_MEMORY,
  internal = NBVH_ERROR_INTERNAL,
};

/// "ok", "not_a_bundle", "future_version", ... (the Python BundleError codes for the bundle errors).
NBVH_API const char* status_name(Status status) noexcept;

/// Thrown by every fallible function of this API.
class NBVH_API Error : public std::runtime_error {
 public:
  Error(Status status, const std::string& message) : std::runtime_error(message), status_(status) {}
  Status status() const noexcept { return status_; }

 private:
  Status status_;
};

/// Largest file accepted by default (as the Python reader's DEFAULT_MAX_BYTES).
constexpr std::uint64_t kDefaultMaxBytes = std::uint64_t(8) << 30;
constexpr std::uint32_t kMaxLevels = 16;
constexpr std::uint32_t kMaxTensors = 16;
constexpr std::uint32_t kOutputCount = 8;

/// One grid level of the MODL level table.
struct GridLevel {
  std::uint32_t resolution = 0;
  std::uint32_t entries = 0;
  std::uint32_t entry_offset = 0;
  bool dense = false;
};

/// Storage of a tensor (MODL dtype codes, docs/bundle-format.md §6.3).
enum class Dtype : std::uint32_t {
  fp16 = 1,  ///< IEEE half
  int8 = 2,  ///< format 1.2: symmetric int8, dequantized by the float32 scale tensor that follows the network's
  fp32 = 3,  ///< format 1.2: the scale tensors only
};
/// Bytes per element of a dtype.
constexpr std::uint32_t dtype_size(Dtype d) { return d == Dtype::fp16 ? 2u : d == Dtype::int8 ? 1u : 4u; }

/// One matrix inside WGHT (offset relative to the section).
struct TensorEntry {
  std::uint32_t offset = 0;
  std::uint32_t rows = 0;
  std::uint32_t cols = 0;
  Dtype dtype = Dtype::fp16;
  std::uint64_t nbytes() const { return std::uint64_t(rows) * cols * dtype_size(dtype); }
};

/// The decoded and validated MODL section.
struct ModelHeader {
  std::uint32_t levels = 0, features_per_level = 0, log2_table_size = 0, base_resolution = 0;
  std::uint32_t points_per_segment = 0, mlp_width = 0, mlp_hidden_layers = 0, output_count = 0;
  std::uint32_t lod_count = 0, node_count = 0, grid_entries = 0, tensor_count = 0;
  float per_level_scale = 0;
  std::array<float, 3> norm_min{}, norm_max{};
  float depth_epsilon = 0, normal_scale = 0, self_hit_guard = 0;
  /// Format 1.1: the asset's albedo is this one linear RGB colour (MODL flag bit 0); closest-hit answers report
  /// it instead of the network's albedo head. Raw segment evaluation still returns the network's output.
  bool has_constant_albedo = false;
  std::array<float, 3> constant_albedo{};
  /// Format 1.2: the normal comes from a second MLP at the predicted hit point (MODL flag bit 1, §7.5) with
  /// `point_normal_layers` hidden layers of `point_normal_width`; its layers follow the chord network's.
  bool has_point_normals = false;
  std::uint32_t point_normal_width = 0, point_normal_layers = 0;
  std::vector<GridLevel> grid;  ///< `levels` entries
  /// `tensor_count` entries: grid table, layer0 .. layer{H}, (1.2, point normals) normal_layer0 .. normal_layer{K};
  /// then (format 1.2) the float32 scales of the int8
  /// ones: (levels x F) for an int8 grid table, then one (sum of the layers' rows x 1) column for int8 layers.
  std::vector<TensorEntry> tensors;
  Dtype grid_dtype = Dtype::fp16;  ///< fp16 or int8
  Dtype mlp_dtype = Dtype::fp16;   ///< fp16 or int8, every layer alike

  std::uint32_t input_width() const { return points_per_segment * levels * features_per_level; }
  std::uint32_t network_tensor_count() const {
    return mlp_hidden_layers + 2 + (has_point_normals ? point_normal_layers + 1 : 0);
  }
  /// Index of the scale tensor of network tensor `i` (0 grid, 1.. layers); -1 when that one is fp16. Layer i's
  /// scales start at row `scale_row(i)` of its (shared) scale column.
  int scale_index(std::uint32_t i) const {
    const bool grid8 = grid_dtype == Dtype::int8, mlp8 = mlp_dtype == Dtype::int8;
    const int base = int(network_tensor_count());
    if (i == 0) return grid8 ? base : -1;
    return mlp8 ? base + (grid8 ? 1 : 0) : -1;
  }
  std::uint32_t scale_row(std::uint32_t i) const {
    std::uint32_t row = 0;
    for (std::uint32_t k = 1; k < i; ++k) row += tensors[k].rows;
    return row;
  }
};

/// The level table implied by a grid configuration (docs/bundle-format.md §6.2), from the stored f32 scale.
/// Resolutions that do not fit 32 bits are returned as UINT32_MAX (such a file cannot match its table).
NBVH_API std::vector<GridLevel> grid_levels(std::uint32_t levels, std::uint32_t log2_table_size,
                                            std::uint32_t base_resolution, float per_level_scale);

/// One NODE record, exactly the file layout (32 bytes, little-endian).
struct Node {
  float bmin[3];
  float bmax[3];
  std::uint32_t child;  ///< first of two consecutive children; 0 = none
  std::uint8_t lod;     ///< coarsest LoD at which the node is part of the tree
  std::uint8_t flags;
  std::uint16_t reserved;
};
static_assert(sizeof(Node) == 32, "NODE records are 32 bytes");

struct MappedFile;

/// A validated bundle: either a memory-mapped file it owns or a caller's buffer it borrows. All views point
/// into that memory (nothing is copied). Movable, not copyable.
class NBVH_API Bundle {
 public:
  /// Open, memory-map and validate a file (every check of docs/bundle-format.md §9 except parsing MANI).
  static Bundle open(const std::string& path, std::uint64_t max_bytes = kDefaultMaxBytes);
  /// Validate a bundle held in memory. The buffer is borrowed: it must outlive the Bundle and every Runtime
  /// made from it, and must be 8-byte aligned.
  static Bundle decode(const void* data, std::size_t size, std::uint64_t max_bytes = kDefaultMaxBytes);

  Bundle(Bundle&&) noexcept;
  Bundle& operator=(Bundle&&) noexcept;
  Bundle(const Bundle&) = delete;
  Bundle& operator=(const Bundle&) = delete;
  ~Bundle();

  const ModelHeader& model() const { return model_; }
  const Node* nodes() const { return nodes_; }
  std::uint32_t node_count() const { return model_.node_count; }
  std::uint16_t format_major() const { return major_; }
  std::uint16_t format_minor() const { return minor_; }
  std::uint64_t file_size() const { return size_; }
  const std::uint8_t* data() const { return data_; }
  /// The WGHT section.
  const std::uint8_t* weights() const { return weights_; }
  std::uint64_t weights_size() const { return weights_size_; }
  /// Tensor `i` of the tensor table as raw fp16 bits (row-major, rows x cols); Error(invalid_argument) when
  /// it is not an fp16 tensor.
  const std::uint16_t* tensor(std::size_t i) const;
  /// Tensor `i` as stored, any dtype (row-major, rows x cols).
  const std::uint8_t* tensor_bytes(std::size_t i) const;

  struct Section {
    char tag[5];
    std::uint64_t offset, size;
  };
  /// Every section of the table, in table order (unknown tags included).
  const std::vector<Section>& sections() const { return sections_; }

 private:
  Bundle() = default;
  void validate(std::uint64_t max_bytes);

  std::unique_ptr<MappedFile> file_;
  const std::uint8_t* data_ = nullptr;
  std::uint64_t size_ = 0;
  std::uint16_t major_ = 0, minor_ = 0;
  ModelHeader model_;
  const Node* nodes_ = nullptr;
  const std::uint8_t* weights_ = nullptr;
  std::uint64_t weights_size_ = 0;
  std::vector<Section> sections_;
};

struct OpenOptions {
  unsigned threads = 0;           ///< worker threads (the calling thread is one of them); 0 = hardware threads
  bool fp32_weights = false;      ///< convert the fp16 / int8 MLP weights once into an owned fp32 buffer
  bool portable_kernels = false;  ///< never use the AVX2/FMA/F16C kernels
  std::uint64_t max_bytes = kDefaultMaxBytes;
};

/// A batch of rays o + t d, t in [tmin, tmax]. Vectors are packed xyz. tmin/tmax may be null (0 / +inf),
/// lods may be null (finest LoD).
struct Rays {
  const float* origins = nullptr;
  const float* directions = nullptr;
  const float* tmin = nullptr;
  const float* tmax = nullptr;
  const std::int32_t* lods = nullptr;
  std::size_t count = 0;
};

/// Output arrays of segment_query; any may be null.
struct SegmentOutputs {
  float* visibility = nullptr;  ///< n
  float* depth = nullptr;       ///< n
  float* normal = nullptr;      ///< n*3
  float* albedo = nullptr;      ///< n*3
};

struct QueryStats {
  std::uint64_t segments_evaluated = 0;  ///< leaf chords sent to the network
  std::uint64_t blocks_evaluated = 0;    ///< network blocks (of up to 64 chords) they were sent in
};

/// A bundle ready for queries: the evaluator (fp16 weights read in place, or an owned fp32 copy), a thread pool
/// and per-thread scratch, all made at construction. Queries never allocate. Thread-safe: a query runs on the
/// Runtime's threads when they are free, else on its calling thread alone, so concurrent queries (a renderer's
/// threads sharing one handle) proceed side by side (up to 8 besides the pool's; more wait for a slot).
class NBVH_API Runtime {
 public:
  static std::unique_ptr<Runtime> open(const std::string& path, const OpenOptions& options = {});
  explicit Runtime(Bundle bundle, const OpenOptions& options = {});
  ~Runtime();
  Runtime(const Runtime&) = delete;
  Runtime& operator=(const Runtime&) = delete;

  const Bundle& bundle() const;
  nbvh_bundle_info info() const;
  unsigned threads() const;
  std::uint32_t lod_count() const;
  /// Name of the kernels in use: "avx2-fma-f16c" or "portable".
  const char* kernels() const;

  /// Closest hit of every ray (throws Error(invalid_argument) for a LoD out of range or missing arrays).
  QueryStats closest_hit(const Rays& rays, nbvh_hit* out);
  /// Any hit: out[i] = 1 when ray i hits (same answer as closest_hit's hit).
  QueryStats occluded(const Rays& rays, std::uint8_t* out);
  /// Decoded network outputs for chords entry -> exit (n*3 floats each).
  void segment_query(const float* entry, const float* exit, std::size_t n, const SegmentOutputs& out);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace nbvh

#endif  // NBVH_RUNTIME_HPP
