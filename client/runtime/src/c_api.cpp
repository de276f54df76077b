// The C API: a thin layer over nbvh::Runtime that turns every exception into a status code and a thread-local
// message.
#include <new>
#include <string>

#include "nbvh/nbvh.h"
#include "nbvh/runtime.hpp"
#include "nbvh/scene.hpp"

struct nbvh_bundle {
  std::unique_ptr<nbvh::Runtime> runtime;
};

struct nbvh_scene {
  std::unique_ptr<nbvh::Scene> scene;
};

namespace {

thread_local std::string g_last_error;

nbvh_status set_error(nbvh_status status, const char* message) noexcept {
  try {
    g_last_error = message;
  } catch (...) {
    // Keep the previous message rather than fail.
  }
  return status;
}

// Runs f, mapping exceptions to status codes.
template <class F>
nbvh_status guarded(F&& f) noexcept {
  try {
    f();
    return NBVH_OK;
  } catch (const nbvh::Error& e) {
    return set_error(static_cast<nbvh_status>(e.status()), e.what());
  } catch (const std::bad_alloc&) {
    return set_error(NBVH_ERROR_OUT_OF_MEMORY, "out of memory");
  } catch (const std::exception& e) {
    return set_error(NBVH_ERROR_INTERNAL, e.what());
  } catch (...) {
    return set_error(NBVH_ERROR_INTERNAL, "unknown error");
  }
}

nbvh::Rays make_rays(const float* origins, const float* directions, const float* tmin, const float* tmax,
                     const int32_t* lods, size_t n) {
  nbvh::Rays rays;
  rays.origins = origins;
  rays.directions = directions;
  rays.tmin = tmin;
  rays.tmax = tmax;
  rays.lods = lods;
  rays.count = n;
  return rays;
}

}  // namespace

extern "C" {

const char* nbvh_status_string(nbvh_status status) {
  switch (status) {
    case NBVH_OK: return "ok";
    case NBVH_ERROR_NOT_A_BUNDLE: return "not_a_bundle";
    case NBVH_ERROR_FUTURE_VERSION: return "future_version";
    case NBVH_ERROR_UNSUPPORTED: return "unsupported";
    case NBVH_ERROR_CORRUPT: return "corrupt";
    case NBVH_ERROR_TRUNCATED: return "truncated";
    case NBVH_ERROR_TOO_LARGE: return "too_large";
    case NBVH_ERROR_UNREADABLE: return "unreadable";
    case NBVH_ERROR_INVALID_ARGUMENT: return "invalid_argument";
    case NBVH_ERROR_OUT_OF_MEMORY: return "out_of_memory";
    case NBVH_ERROR_INTERNAL: return "internal";
  }
  return "unknown";
}

const char* nbvh_last_error_message(void) { return g_last_error.c_str(); }

const char* nbvh_runtime_version(void) { return "0.1.0"; }

nbvh_open_options nbvh_default_open_options(void) {
  nbvh_open_options o;
  o.threads = 0;
  o.flags = 0;
  o.max_bytes = 0;
  return o;
}

nbvh_status nbvh_open(const char* path, const nbvh_open_options* options, nbvh_bundle** out) {
  if (!out) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_open: out must not be NULL");
  *out = nullptr;
  if (!path) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_open: path must not be NULL");
  return guarded([&] {
    nbvh::OpenOptions o;
    if (options) {
      o.threads = options->threads;
      o.fp32_weights = (options->flags & NBVH_OPEN_FP32_WEIGHTS) != 0;
      o.portable_kernels = (options->flags & NBVH_OPEN_PORTABLE_KERNELS) != 0;
      if (options->max_bytes) o.max_bytes = options->max_bytes;
    }
    auto handle = std::make_unique<nbvh_bundle>();
    handle->runtime = nbvh::Runtime::open(path, o);
    *out = handle.release();  // ownership passes to the caller, back in nbvh_close
  });
}

void nbvh_close(nbvh_bundle* bundle) {
  std::unique_ptr<nbvh_bundle> owned(bundle);  // destroys the runtime (joins its threads)
}

nbvh_status nbvh_info(const nbvh_bundle* bundle, nbvh_bundle_info* out) {
  if (!bundle || !out) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_info: bundle and out must not be NULL");
  return guarded([&] { *out = bundle->runtime->info(); });
}

nbvh_status nbvh_closest_hit(nbvh_bundle* bundle, const float* origins, const float* directions, const float* tmin,
                             const float* tmax, const int32_t* lods, size_t n, nbvh_hit* out) {
  if (!bundle) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_closest_hit: bundle must not be NULL");
  return guarded([&] { bundle->runtime->closest_hit(make_rays(origins, directions, tmin, tmax, lods, n), out); });
}

nbvh_status nbvh_occluded(nbvh_bundle* bundle, const float* origins, const float* directions, const float* tmin,
                          const float* tmax, const int32_t* lods, size_t n, uint8_t* out) {
  if (!bundle) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_occluded: bundle must not be NULL");
  return guarded([&] { bundle->runtime->occluded(make_rays(origins, directions, tmin, tmax, lods, n), out); });
}

nbvh_status nbvh_segment_query(nbvh_bundle* bundle, const float* entry, const float* exit, size_t n, float* visibility,
                               float* depth, float* normal, float* albedo) {
  if (!bundle) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_segment_query: bundle must not be NULL");
  return guarded([&] {
    nbvh::SegmentOutputs o;
    o.visibility = visibility;
    o.depth = depth;
    o.normal = normal;
    o.albedo = albedo;
    bundle->runtime->segment_query(entry, exit, n, o);
  });
}

nbvh_scene_options nbvh_default_scene_options(void) {
  nbvh_scene_options o;
  o.bundle = nbvh_default_open_options();
  o.max_manifest_bytes = 0;
  return o;
}

nbvh_status nbvh_scene_open(const char* path, const nbvh_scene_options* options, nbvh_scene** out) {
  if (!out) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_open: out must not be NULL");
  *out = nullptr;
  if (!path) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_open: path must not be NULL");
  return guarded([&] {
    nbvh::SceneOptions o;
    if (options) {
      o.bundle.threads = options->bundle.threads;
      o.bundle.fp32_weights = (options->bundle.flags & NBVH_OPEN_FP32_WEIGHTS) != 0;
      o.bundle.portable_kernels = (options->bundle.flags & NBVH_OPEN_PORTABLE_KERNELS) != 0;
      if (options->bundle.max_bytes) o.bundle.max_bytes = options->bundle.max_bytes;
      if (options->max_manifest_bytes) o.max_manifest_bytes = options->max_manifest_bytes;
    }
    auto handle = std::make_unique<nbvh_scene>();
    handle->scene = nbvh::Scene::open(path, o);
    *out = handle.release();  // ownership passes to the caller, back in nbvh_scene_close
  });
}

void nbvh_scene_close(nbvh_scene* scene) { std::unique_ptr<nbvh_scene> owned(scene); }

nbvh_status nbvh_scene_info(const nbvh_scene* scene, nbvh_scene_properties* out) {
  if (!scene || !out) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_info: scene and out must not be NULL");
  return guarded([&] { *out = scene->scene->info(); });
}

nbvh_status nbvh_scene_prototype(const nbvh_scene* scene, uint32_t prototype, nbvh_scene_prototype_info* out) {
  if (!scene || !out)
    return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_prototype: scene and out must not be NULL");
  return guarded([&] { *out = scene->scene->prototype(prototype); });
}

nbvh_status nbvh_scene_instance(const nbvh_scene* scene, uint32_t instance, nbvh_scene_instance_info* out) {
  if (!scene || !out)
    return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_instance: scene and out must not be NULL");
  return guarded([&] { *out = scene->scene->instance(instance); });
}

nbvh_status nbvh_scene_set_triangle_tracer(nbvh_scene* scene, nbvh_triangle_tracer tracer, void* user) {
  if (!scene) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_set_triangle_tracer: scene must not be NULL");
  return guarded([&] { scene->scene->set_triangle_tracer(tracer, user); });
}

nbvh_status nbvh_scene_closest_hit(nbvh_scene* scene, const float* origins, const float* directions, const float* tmin,
                                   const float* tmax, size_t n, nbvh_scene_hit* out) {
  if (!scene) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_closest_hit: scene must not be NULL");
  return guarded([&] { scene->scene->closest_hit(make_rays(origins, directions, tmin, tmax, nullptr, n), out); });
}

nbvh_status nbvh_scene_occluded(nbvh_scene* scene, const float* origins, const float* directions, const float* tmin,
                                const float* tmax, size_t n, uint8_t* out) {
  if (!scene) return set_error(NBVH_ERROR_INVALID_ARGUMENT, "nbvh_scene_occluded: scene must not be NULL");
  return guarded([&] { scene->scene->occluded(make_rays(origins, directions, tmin, tmax, nullptr, n), out); });
}

}  // extern "C"
