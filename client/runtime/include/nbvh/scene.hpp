// nbvh native runtime: scene packages, C++ API (the C API's nbvh_scene_* wrap it; semantics in nbvh.h).
//
//   auto scene = nbvh::Scene::open("teapots_pkg/");
//   std::vector<nbvh_scene_hit> hits(n);
//   scene->closest_hit({origins, directions, tmin, tmax, nullptr, n}, hits.data());
//
// Errors are thrown as nbvh::Error.
#ifndef NBVH_SCENE_HPP
#define NBVH_SCENE_HPP

#include <cstdint>
#include <memory>
#include <string>

#include "nbvh/nbvh.h"
#include "nbvh/runtime.hpp"

namespace nbvh {

/// Largest manifest read by default (a 1,000-instance manifest is about 240 kB).
constexpr std::uint64_t kDefaultMaxManifestBytes = std::uint64_t(256) << 20;

struct SceneOptions {
  OpenOptions bundle;  ///< for every bundle of the package
  std::uint64_t max_manifest_bytes = kDefaultMaxManifestBytes;
};

/// An opened scene package: its checked manifest, one Runtime per neural prototype and the top-level BVH over the
/// instances' world boxes. Queries allocate their working memory per call (proportional to the rays of a chunk).
/// Thread-safe for queries; set_triangle_tracer must not race with them.
class NBVH_API Scene {
 public:
  static std::unique_ptr<Scene> open(const std::string& folder, const SceneOptions& options = {});
  ~Scene();
  Scene(const Scene&) = delete;
  Scene& operator=(const Scene&) = delete;

  nbvh_scene_properties info() const;
  std::uint32_t prototype_count() const;
  std::uint32_t instance_count() const;
  nbvh_scene_prototype_info prototype(std::uint32_t index) const;  ///< Error(invalid_argument) out of range
  nbvh_scene_instance_info instance(std::uint32_t index) const;    ///< Error(invalid_argument) out of range
  /// The prototype's Runtime; null for one kept as triangles.
  Runtime* bundle(std::uint32_t prototype) const;
  void set_triangle_tracer(nbvh_triangle_tracer tracer, void* user);

  /// Closest hit over every instance (rays.lods must be null: each instance has its LoD).
  void closest_hit(const Rays& rays, nbvh_scene_hit* out);
  /// Any hit over every instance.
  void occluded(const Rays& rays, std::uint8_t* out);

  struct Impl;

 private:
  explicit Scene(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace nbvh

#endif  // NBVH_SCENE_HPP
