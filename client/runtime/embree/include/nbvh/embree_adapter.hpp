// nbvh Embree 3 adapter: a .nbvh bundle as an Embree user geometry.
//
//   RTCDevice device = rtcNewDevice(nullptr);
//   RTCScene scene = rtcNewScene(device);
//   auto runtime = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open("asset.nbvh"));
//   nbvh::embree::NeuralGeometry neural(device, runtime);   // optional: transform, LoD
//   unsigned id = neural.attach(scene);
//   ... attach triangle meshes ..., rtcCommitScene(scene);
//
//   nbvh::embree::HitAttributes attr;                       // albedo side channel (one per ray / lane)
//   nbvh::embree::IntersectContext ctx(&attr);
//   rtcIntersect1(scene, ctx.embree(), &rayhit);
//   if (rayhit.hit.geomID == id) { /* attr.albedo is this hit's predicted albedo */ }
//
// The geometry has one primitive (primID 0) whose bounds are the bundle's root box, transformed to world space.
// The intersect callback runs Runtime::closest_hit on the ray(s) of the callback (object space, t in
// [tnear, tfar]); a hit writes tfar, Ng (the predicted normal in world space, not flipped towards the ray,
// unit length), u = v = 0, primID = 0, geomID, instID, and the albedo slot of the ray when the context is an
// IntersectContext. Embree keeps the closest of all geometries, so neural and triangle geometry mix freely.
// The occluded callback runs Runtime::occluded and sets tfar = -inf on a hit (the Embree convention).
//
// Albedo side channel: Embree's hit record has no room for a colour, so the callbacks write it into the
// caller's HitAttributes, reached through an IntersectContext (an RTCIntersectContext the callbacks recognise by
// its address among the calling thread's live IntersectContexts). Slot i belongs to lane i of the query:
// rtcIntersect1 uses slot 0, rtcIntersect4/8/16 use slots 0..N-1. A slot is written only when the neural hit becomes
// the ray's closest so far, so after the query it is valid exactly when rayhit.hit.geomID is a NeuralGeometry's id (it
// holds the last, i.e. closest, neural hit). Stream queries (rtcIntersect1M/NM/NP) pass rays to callbacks in an order
// this adapter cannot map back to stream indices: use them without an IntersectContext (albedo not reported) or use
// rtcIntersect1/4/8/16.
//
// Batches: BatchIntersector (below) traces many rays in two passes -- Embree first, the network afterwards in full
// blocks -- and gives the callbacks' answers at the runtime's own speed; use it wherever rays come in batches.
//
// Threading: callbacks may run concurrently; a Runtime answers concurrent queries side by side, each on its
// calling thread when its pool is busy (open it with threads = 1 when the renderer itself is multi-threaded).
// Exceptions never cross Embree: a failing query counts as a miss and is counted in failures(). Intersection filter
// functions are not invoked for neural hits.
#ifndef NBVH_EMBREE_ADAPTER_HPP
#define NBVH_EMBREE_ADAPTER_HPP

#include <embree3/rtcore.h>

#include <array>
#include <cstddef>
#include <cstdint>
#include <memory>

#include "nbvh/runtime.hpp"

namespace nbvh {
namespace embree {

/// Per-ray attributes Embree has no field for.
struct HitAttributes {
  float albedo[3] = {0.f, 0.f, 0.f};  ///< linear RGB predicted by the bundle
};

/// An RTCIntersectContext extended with the albedo side channel. Pass embree() to rtcIntersect*/rtcOccluded*.
/// Each live IntersectContext is registered with its constructing thread (a thread-local list, newest first), and
/// the callbacks recognise it by comparing addresses, so a plain RTCIntersectContext is never read past its end.
/// Use it on the thread that made it (elsewhere it acts as a plain context: no albedo). Not copyable or movable.
class IntersectContext {
 public:
  /// attributes: one slot per lane of the queries made with this context (1 for rtcIntersect1), or null.
  explicit IntersectContext(HitAttributes* attributes = nullptr, unsigned slots = 1) noexcept;
  ~IntersectContext();
  IntersectContext(const IntersectContext&) = delete;
  IntersectContext& operator=(const IntersectContext&) = delete;

  RTCIntersectContext* embree() noexcept { return &context_; }
  HitAttributes* attributes() const noexcept { return attributes_; }
  unsigned slots() const noexcept { return slots_; }

  /// The calling thread's live IntersectContext whose embree() is `context`, or null (a plain context).
  static IntersectContext* from(const RTCIntersectContext* context) noexcept;

 private:
  RTCIntersectContext context_;
  HitAttributes* attributes_;
  unsigned slots_;
  IntersectContext* older_;  // the thread's previously registered live context
};

struct GeometryOptions {
  /// Object-to-world affine transform, row-major 4x4 (last row 0 0 0 1). Identity by default.
  std::array<float, 16> transform{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  /// LoD used for every ray; -1 = finest.
  int lod = -1;
};

/// RAII owner of one Embree user geometry that traces a bundle. Movable (the callbacks' state lives on the heap),
/// not copyable. The geometry is committed at construction; attach() it to any number of scenes. Destroying it
/// releases this reference to the RTCGeometry (scenes it is attached to keep theirs). The Runtime is shared; it is
/// thread-safe and answers concurrent callbacks side by side.
class NeuralGeometry {
 public:
  /// Throws nbvh::Error(invalid_argument) for a null device/runtime, a singular or non-affine transform or a
  /// LoD out of range, and nbvh::Error(internal) when Embree refuses the geometry.
  NeuralGeometry(RTCDevice device, std::shared_ptr<Runtime> runtime, const GeometryOptions& options = {});
  ~NeuralGeometry();
  NeuralGeometry(NeuralGeometry&&) noexcept;
  NeuralGeometry& operator=(NeuralGeometry&&) noexcept;
  NeuralGeometry(const NeuralGeometry&) = delete;
  NeuralGeometry& operator=(const NeuralGeometry&) = delete;

  /// rtcAttachGeometry; returns the geomID in that scene (also kept as geom_id(), the last attachment's id).
  unsigned attach(RTCScene scene);
  unsigned geom_id() const;
  RTCGeometry handle() const;
  Runtime& runtime() const;
  /// World-space bounds of the bundle's root box (after the transform).
  void world_bounds(float lower[3], float upper[3]) const;
  /// Queries whose runtime call threw (treated as misses).
  std::uint64_t failures() const;

  struct State;

 private:
  std::unique_ptr<State> state_;
};

/// Many rays through a scene with NeuralGeometry at the runtime's own speed: two passes instead of one network
/// query per ray inside Embree's traversal (docs/runtime.md, "Embree adapter").
///   1. collect: each ray is traced by rtcIntersect1 (rtcOccluded1) with a context the callbacks recognise; a
///      NeuralGeometry the ray reaches records the ray in its object space (with tnear, geomID, instance IDs)
///      instead of answering, so Embree finds the closest hit among the other geometry;
///   2. evaluate: per geometry, one Runtime::closest_hit (occluded) over all its records, tmax = the ray's tfar after
///      pass 1: full network blocks, on the runtime's threads;
///   3. resolve: a neural hit within the ray's interval is written as the callback writes it (tfar, Ng, u = v = 0,
///      primID, geomID, instID) with its albedo slot; for occlusion tfar = -inf.
/// The answers are rtcIntersect1's with an IntersectContext per ray (the closest of all geometries: the runtime's
/// closest hit below tmax is the same whatever tmax, docs/bundle-format.md §8.6), up to exact ties in t. Rays are
/// initialised as for rtcIntersect1 (tnear, tfar, mask, flags, hit.geomID = RTC_INVALID_GEOMETRY_ID). Intersection
/// filters run for the other geometry as usual and, as with the callbacks, not for neural hits. Open the runtimes
/// with the threads they may use (pass 2 is one query per geometry); pass 1 runs on `threads` threads of its own.
/// Not thread-safe: one BatchIntersector per renderer thread that batches. Its buffers grow to the largest batch and
/// are kept.
class BatchIntersector {
 public:
  /// threads: pass 1's threads (0 = hardware threads), a pool started here (threads - 1 threads; the caller is one).
  explicit BatchIntersector(unsigned threads = 0);
  ~BatchIntersector();
  BatchIntersector(const BatchIntersector&) = delete;
  BatchIntersector& operator=(const BatchIntersector&) = delete;

  /// Closest hits of rays[0..n) in a committed scene; attributes: n albedo slots (slot i for ray i), or null.
  void intersect(RTCScene scene, RTCRayHit* rays, std::size_t n, HitAttributes* attributes = nullptr);
  /// Any hit: rays[i].tfar = -inf where something lies within [tnear, tfar].
  void occluded(RTCScene scene, RTCRay* rays, std::size_t n);
  /// Neural queries of the last call (ray-geometry pairs that reached a NeuralGeometry's bounds).
  std::size_t neural_queries() const;
  /// Runtime queries of the last call that threw (their rays count as neural misses).
  std::uint64_t failures() const;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace embree
}  // namespace nbvh

#endif  // NBVH_EMBREE_ADAPTER_HPP
