// The scene manifest reader: scene.nbvh.json, the proto3 JSON of nbvh.v1.SceneManifest (proto/nbvh/v1/scene.proto),
// read as strictly as the Python reader (nbvh.proto.scene.parse_manifest: json_format.Parse, then check_manifest).
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace nbvh {
namespace detail {

/// What a scene tracer needs of one prototype (the manifest's other fields are checked, then dropped).
struct ManifestPrototype {
  std::string name;
  std::uint32_t representation = 0;  ///< 1 neural, 2 triangles (checked)
  std::string file;                  ///< relative to the package root (checked: inside it)
  std::uint32_t lod_count = 0;
  std::array<double, 3> bounds_min{}, bounds_max{};
};

struct ManifestInstance {
  std::uint32_t prototype = 0;         ///< checked: a prototype of the manifest
  std::array<double, 16> transform{};  ///< checked: finite, affine, invertible
  bool has_lod = false;
  std::uint32_t lod = 0;  ///< checked: below the prototype's lod_count, neural prototypes only
};

struct SceneManifestData {
  std::vector<ManifestPrototype> prototypes;
  std::vector<ManifestInstance> instances;
};

/// Parses and checks manifest text; throws Error(corrupt) naming `where` and the field at fault.
SceneManifestData parse_scene_manifest(const std::string& text, const std::string& where);

}  // namespace detail
}  // namespace nbvh
