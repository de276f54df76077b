// libFuzzer target: the scene manifest reader (scene.nbvh.json, proto3 JSON of nbvh.v1.SceneManifest) on arbitrary
// text. A manifest is accepted or refused with nbvh::Error; any other exception, a crash, or a sanitizer report is a
// finding.
#include <cstddef>
#include <cstdint>
#include <string>

#include "nbvh/runtime.hpp"
#include "scene_manifest.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  try {
    const nbvh::detail::SceneManifestData manifest = nbvh::detail::parse_scene_manifest(text, "fuzz");
    (void)manifest;
  } catch (const nbvh::Error&) {
  }
  return 0;
}
