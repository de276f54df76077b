// nbvh Embree 3 adapter (see include/nbvh/embree_adapter.hpp).
#include "nbvh/embree_adapter.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <utility>
#include <vector>

#include "common/parallel_for.hpp"

namespace nbvh {
namespace embree {

namespace {
// This thread's live IntersectContexts, newest first (usually one: the renderer's current query).
thread_local IntersectContext* t_live = nullptr;
}  // namespace

IntersectContext::IntersectContext(HitAttributes* attributes, unsigned slots) noexcept
    : attributes_(attributes), slots_(attributes ? slots : 0), older_(t_live) {
  rtcInitIntersectContext(&context_);
  t_live = this;
}

IntersectContext::~IntersectContext() {
  // Usually the newest (automatic storage); otherwise unlink it wherever it is.
  for (IntersectContext** p = &t_live; *p; p = &(*p)->older_)
    if (*p == this) {
      *p = older_;
      break;
    }
}

IntersectContext* IntersectContext::from(const RTCIntersectContext* context) noexcept {
  // Address comparison only: a plain RTCIntersectContext is never dereferenced beyond its own fields.
  for (IntersectContext* p = t_live; p; p = p->older_)
    if (&p->context_ == context) return p;
  return nullptr;
}

struct NeuralGeometry::State {
  RTCGeometry geometry = nullptr;
  std::shared_ptr<Runtime> runtime;
  double m[12];    // object -> world, rows 0..2 of the 4x4
  double inv[12];  // world -> object
  std::int32_t lod = 0;
  float lower[3], upper[3];  // world bounds
  unsigned geom_id = RTC_INVALID_GEOMETRY_ID;
  std::atomic<std::uint64_t> failures{0};
};

namespace {

using State = NeuralGeometry::State;

// Pass 1 of BatchIntersector: a neural ray recorded instead of answered.
struct Record {
  State* geometry;
  std::uint32_t ray;
  unsigned geom_id;
  unsigned inst_id[RTC_MAX_INSTANCE_LEVEL_COUNT];
  float o[3], d[3], tmin;  // object space; tmin = max(tnear, 0)
};

// One pass-1 thread's context and records. The callbacks recognise it by address (the calling thread's current
// collector), as IntersectContext.
struct Collector {
  RTCIntersectContext context;
  std::uint32_t ray = 0;  // the ray being traced
  std::vector<Record> records;
};

thread_local Collector* t_collector = nullptr;

Collector* collecting(const RTCIntersectContext* context) {
  return t_collector && &t_collector->context == context ? t_collector : nullptr;
}

void to_object(const State& s, const double wo[3], const double wd[3], float* o, float* d) {
  for (int r = 0; r < 3; ++r) {
    const double* row = s.inv + r * 4;
    o[r] = float(row[0] * wo[0] + row[1] * wo[1] + row[2] * wo[2] + row[3]);
    d[r] = float(row[0] * wd[0] + row[1] * wd[1] + row[2] * wd[2]);
  }
}

bool invert_affine(const double* m, double* inv) {
  const double a = m[0], b = m[1], c = m[2], d = m[4], e = m[5], f = m[6], g = m[8], h = m[9], i = m[10];
  const double det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  if (!(std::fabs(det) > 1e-30) || !std::isfinite(det)) return false;
  const double r = 1.0 / det;
  const double l[9] = {(e * i - f * h) * r, (c * h - b * i) * r, (b * f - c * e) * r,
                       (f * g - d * i) * r, (a * i - c * g) * r, (c * d - a * f) * r,
                       (d * h - e * g) * r, (b * g - a * h) * r, (a * e - b * d) * r};
  for (int row = 0; row < 3; ++row) {
    for (int col = 0; col < 3; ++col) inv[row * 4 + col] = l[row * 3 + col];
    inv[row * 4 + 3] = -(l[row * 3] * m[3] + l[row * 3 + 1] * m[7] + l[row * 3 + 2] * m[11]);
  }
  return true;
}

void bounds_cb(const RTCBoundsFunctionArguments* args) {
  const auto* s = static_cast<const State*>(args->geometryUserPtr);
  args->bounds_o->lower_x = s->lower[0];
  args->bounds_o->lower_y = s->lower[1];
  args->bounds_o->lower_z = s->lower[2];
  args->bounds_o->upper_x = s->upper[0];
  args->bounds_o->upper_y = s->upper[1];
  args->bounds_o->upper_z = s->upper[2];
}

// Object-space rays of the valid lanes of a callback (at most 16 lanes: small fixed arrays, no allocation).
struct Batch {
  static constexpr unsigned kMax = 16;
  float o[kMax * 3], d[kMax * 3], tmin[kMax], tmax[kMax];
  std::int32_t lod[kMax];
  unsigned lane[kMax];
  unsigned n = 0;
};

template <class Ray>
void gather(const State& s, const int* valid, unsigned N, unsigned first, Ray ray, Batch& b) {
  b.n = 0;
  for (unsigned i = first; i < N && b.n < Batch::kMax; ++i) {
    if (valid[i] != -1) continue;
    const double wo[3] = {ray.ox(i), ray.oy(i), ray.oz(i)};
    const double wd[3] = {ray.dx(i), ray.dy(i), ray.dz(i)};
    const float tn = ray.tnear(i), tf = ray.tfar(i);
    if (!(tf >= tn)) continue;  // already occluded (tfar = -inf) or empty interval
    const unsigned k = b.n++;
    to_object(s, wo, wd, b.o + 3 * k, b.d + 3 * k);
    b.tmin[k] = std::max(tn, 0.f);
    b.tmax[k] = tf;
    b.lod[k] = s.lod;
    b.lane[k] = i;
  }
}

// Accessors over Embree's SOA ray layout (RTCRayN / RTCRayHitN with N lanes).
struct RayView {
  RTCRayN* r;
  unsigned N;
  float ox(unsigned i) const { return RTCRayN_org_x(r, N, i); }
  float oy(unsigned i) const { return RTCRayN_org_y(r, N, i); }
  float oz(unsigned i) const { return RTCRayN_org_z(r, N, i); }
  float dx(unsigned i) const { return RTCRayN_dir_x(r, N, i); }
  float dy(unsigned i) const { return RTCRayN_dir_y(r, N, i); }
  float dz(unsigned i) const { return RTCRayN_dir_z(r, N, i); }
  float tnear(unsigned i) const { return RTCRayN_tnear(r, N, i); }
  float tfar(unsigned i) const { return RTCRayN_tfar(r, N, i); }
};

unsigned next_first(const Batch& b, unsigned N) { return b.n ? b.lane[b.n - 1] + 1 : N; }

// Pass 1 of BatchIntersector: records the (single) ray of a callback made with a collector's context.
template <class Ray>
void collect(State& s, Collector& c, const int* valid, Ray ray, unsigned geom_id, const RTCIntersectContext* ctx) {
  if (valid[0] != -1) return;
  const float tn = ray.tnear(0), tf = ray.tfar(0);
  if (!(tf >= tn)) return;
  Record rec;
  rec.geometry = &s;
  rec.ray = c.ray;
  rec.geom_id = geom_id;
  for (unsigned l = 0; l < RTC_MAX_INSTANCE_LEVEL_COUNT; ++l) rec.inst_id[l] = ctx->instID[l];
  const double wo[3] = {ray.ox(0), ray.oy(0), ray.oz(0)};
  const double wd[3] = {ray.dx(0), ray.dy(0), ray.dz(0)};
  to_object(s, wo, wd, rec.o, rec.d);
  rec.tmin = std::max(tn, 0.f);
  c.records.push_back(rec);
}

// A neural hit into lane i of a ray/hit packet: t, Ng (the predicted normal through the inverse transpose,
// normalised), u = v = 0, the IDs.
void write_hit(const State& s, RTCRayN* rays, RTCHitN* hits, unsigned N, unsigned i, const nbvh_hit& h,
               unsigned prim_id, unsigned geom_id, const unsigned* inst_id) {
  // Normals transform with the inverse transpose: n_world[j] = sum_r inv[r][j] n[r].
  double n[3];
  for (int j = 0; j < 3; ++j)
    n[j] = s.inv[0 * 4 + j] * h.normal[0] + s.inv[1 * 4 + j] * h.normal[1] + s.inv[2 * 4 + j] * h.normal[2];
  const double len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
  const double sc = len > 0 ? 1.0 / len : 0.0;
  RTCRayN_tfar(rays, N, i) = h.t;
  RTCHitN_Ng_x(hits, N, i) = float(n[0] * sc);
  RTCHitN_Ng_y(hits, N, i) = float(n[1] * sc);
  RTCHitN_Ng_z(hits, N, i) = float(n[2] * sc);
  RTCHitN_u(hits, N, i) = 0.f;
  RTCHitN_v(hits, N, i) = 0.f;
  RTCHitN_primID(hits, N, i) = prim_id;
  RTCHitN_geomID(hits, N, i) = geom_id;
  for (unsigned l = 0; l < RTC_MAX_INSTANCE_LEVEL_COUNT; ++l) RTCHitN_instID(hits, N, i, l) = inst_id[l];
}

void intersect_cb(const RTCIntersectFunctionNArguments* args) {
  auto* s = static_cast<State*>(args->geometryUserPtr);
  const unsigned N = args->N;
  RTCRayN* rays = RTCRayHitN_RayN(args->rayhit, N);
  RTCHitN* hits = RTCRayHitN_HitN(args->rayhit, N);
  if (Collector* c = collecting(args->context); c && N == 1) {
    collect(*s, *c, args->valid, RayView{rays, N}, args->geomID, args->context);
    return;
  }
  IntersectContext* ext = IntersectContext::from(args->context);
  Batch b;
  nbvh_hit out[Batch::kMax];
  for (unsigned first = 0; first < N;) {
    gather(*s, args->valid, N, first, RayView{rays, N}, b);
    if (b.n == 0) break;
    first = next_first(b, N);
    try {
      s->runtime->closest_hit({b.o, b.d, b.tmin, b.tmax, b.lod, b.n}, out);
    } catch (...) {
      s->failures.fetch_add(1, std::memory_order_relaxed);
      continue;
    }
    for (unsigned k = 0; k < b.n; ++k) {
      const nbvh_hit& h = out[k];
      const unsigned i = b.lane[k];
      if (!h.hit || !(h.t >= b.tmin[k]) || !(h.t <= RTCRayN_tfar(rays, N, i))) continue;
      write_hit(*s, rays, hits, N, i, h, args->primID, args->geomID, args->context->instID);
      if (ext && i < ext->slots())
        for (int c = 0; c < 3; ++c) ext->attributes()[i].albedo[c] = h.albedo[c];
    }
  }
}

void occluded_cb(const RTCOccludedFunctionNArguments* args) {
  auto* s = static_cast<State*>(args->geometryUserPtr);
  const unsigned N = args->N;
  if (Collector* c = collecting(args->context); c && N == 1) {
    collect(*s, *c, args->valid, RayView{args->ray, N}, args->geomID, args->context);
    return;
  }
  Batch b;
  std::uint8_t out[Batch::kMax];
  for (unsigned first = 0; first < N;) {
    gather(*s, args->valid, N, first, RayView{args->ray, N}, b);
    if (b.n == 0) break;
    first = next_first(b, N);
    try {
      s->runtime->occluded({b.o, b.d, b.tmin, b.tmax, b.lod, b.n}, out);
    } catch (...) {
      s->failures.fetch_add(1, std::memory_order_relaxed);
      continue;
    }
    for (unsigned k = 0; k < b.n; ++k)
      if (out[k]) RTCRayN_tfar(args->ray, N, b.lane[k]) = -std::numeric_limits<float>::infinity();
  }
}

}  // namespace

NeuralGeometry::NeuralGeometry(RTCDevice device, std::shared_ptr<Runtime> runtime, const GeometryOptions& options)
    : state_(new State) {
  if (!device || !runtime) throw Error(Status::invalid_argument, "NeuralGeometry: null device or runtime");
  State& s = *state_;
  s.runtime = std::move(runtime);
  const auto& t = options.transform;
  if (t[12] != 0.f || t[13] != 0.f || t[14] != 0.f || t[15] != 1.f)
    throw Error(Status::invalid_argument, "NeuralGeometry: transform is not affine (last row must be 0 0 0 1)");
  for (int k = 0; k < 12; ++k) {
    if (!std::isfinite(t[k])) throw Error(Status::invalid_argument, "NeuralGeometry: non-finite transform");
    s.m[k] = t[k];
  }
  if (!invert_affine(s.m, s.inv)) throw Error(Status::invalid_argument, "NeuralGeometry: singular transform");
  const std::uint32_t lods = s.runtime->lod_count();
  if (options.lod < -1 || options.lod >= std::int64_t(lods))
    throw Error(Status::invalid_argument, "NeuralGeometry: LoD out of range");
  s.lod = options.lod < 0 ? std::int32_t(lods) - 1 : options.lod;

  const nbvh_bundle_info info = s.runtime->info();
  for (int c = 0; c < 3; ++c) {
    s.lower[c] = std::numeric_limits<float>::infinity();
    s.upper[c] = -std::numeric_limits<float>::infinity();
  }
  for (int corner = 0; corner < 8; ++corner) {
    const double p[3] = {(corner & 1) ? info.bounds_max[0] : info.bounds_min[0],
                         (corner & 2) ? info.bounds_max[1] : info.bounds_min[1],
                         (corner & 4) ? info.bounds_max[2] : info.bounds_min[2]};
    for (int r = 0; r < 3; ++r) {
      const double* row = s.m + r * 4;
      const double w = row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + row[3];
      // Widen by one float ulp-ish margin so rounding never culls a ray the runtime would hit.
      s.lower[r] = std::min(s.lower[r], std::nextafter(float(w), -std::numeric_limits<float>::infinity()));
      s.upper[r] = std::max(s.upper[r], std::nextafter(float(w), std::numeric_limits<float>::infinity()));
    }
  }

  s.geometry = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_USER);
  if (!s.geometry) throw Error(Status::internal, "NeuralGeometry: rtcNewGeometry failed");
  rtcSetGeometryUserPrimitiveCount(s.geometry, 1);
  rtcSetGeometryUserData(s.geometry, &s);
  rtcSetGeometryBoundsFunction(s.geometry, bounds_cb, &s);
  rtcSetGeometryIntersectFunction(s.geometry, intersect_cb);
  rtcSetGeometryOccludedFunction(s.geometry, occluded_cb);
  rtcCommitGeometry(s.geometry);
}

NeuralGeometry::~NeuralGeometry() {
  if (state_ && state_->geometry) rtcReleaseGeometry(state_->geometry);
}
NeuralGeometry::NeuralGeometry(NeuralGeometry&&) noexcept = default;
NeuralGeometry& NeuralGeometry::operator=(NeuralGeometry&& other) noexcept {
  if (this != &other) {
    if (state_ && state_->geometry) rtcReleaseGeometry(state_->geometry);
    state_ = std::move(other.state_);
  }
  return *this;
}

unsigned NeuralGeometry::attach(RTCScene scene) {
  state_->geom_id = rtcAttachGeometry(scene, state_->geometry);
  return state_->geom_id;
}
unsigned NeuralGeometry::geom_id() const { return state_->geom_id; }
RTCGeometry NeuralGeometry::handle() const { return state_->geometry; }
Runtime& NeuralGeometry::runtime() const { return *state_->runtime; }
void NeuralGeometry::world_bounds(float lower[3], float upper[3]) const {
  for (int c = 0; c < 3; ++c) {
    lower[c] = state_->lower[c];
    upper[c] = state_->upper[c];
  }
}
std::uint64_t NeuralGeometry::failures() const { return state_->failures.load(std::memory_order_relaxed); }

// ---- BatchIntersector ---------------------------------------------------------------------------------------------

struct BatchIntersector::Impl {
  explicit Impl(unsigned t) : threads(nbvh::resolve_threads(t)), pool(threads) {}
  unsigned threads;
  nbvh::ThreadPool pool;  // pass 1's threads, kept between calls
  std::vector<Collector> collectors;
  std::vector<Record> records;  // pass 1's, every thread's, in ray order per thread
  std::vector<float> o, d, tmin, tmax;
  std::vector<std::int32_t> lod;
  std::vector<std::uint32_t> index;  // the records of one geometry
  std::vector<nbvh_hit> hits;        // per record
  std::vector<std::uint8_t> occ;     // per record
  std::uint64_t failures = 0;

  // Pass 1: every ray through Embree with a collector's context; the neural rays' records into `records`.
  template <class TraceOne>
  void collect_all(std::size_t n, TraceOne trace_one) {
    collectors.resize(threads);
    for (Collector& c : collectors) {
      rtcInitIntersectContext(&c.context);
      c.records.clear();
    }
    pool.parallel_for(
        n,
        [&](std::size_t begin, std::size_t end, unsigned worker) {
          Collector& c = collectors[worker];
          struct Current {  // the callbacks see this thread's collector while it traces
            Collector* previous;
            explicit Current(Collector* c) : previous(t_collector) { t_collector = c; }
            ~Current() { t_collector = previous; }
          } current(&c);
          for (std::size_t i = begin; i < end; ++i) {
            c.ray = std::uint32_t(i);
            trace_one(c.context, i);
          }
        },
        256);
    records.clear();
    for (const Collector& c : collectors) records.insert(records.end(), c.records.begin(), c.records.end());
  }

  // Pass 2: one runtime query per geometry over its records, tmax from `ray_tfar(record.ray)`.
  template <class RayTfar>
  void evaluate(bool any_hit, RayTfar ray_tfar) {
    const std::size_t m = records.size();
    hits.resize(m);
    occ.resize(m);
    std::vector<State*> done;
    for (std::size_t k = 0; k < m; ++k) {
      State* g = records[k].geometry;
      if (std::find(done.begin(), done.end(), g) != done.end()) continue;
      done.push_back(g);
      index.clear();
      o.clear(), d.clear(), tmin.clear(), tmax.clear(), lod.clear();
      for (std::size_t j = k; j < m; ++j) {
        const Record& r = records[j];
        if (r.geometry != g) continue;
        index.push_back(std::uint32_t(j));
        o.insert(o.end(), r.o, r.o + 3);
        d.insert(d.end(), r.d, r.d + 3);
        tmin.push_back(r.tmin);
        tmax.push_back(ray_tfar(r.ray));
        lod.push_back(g->lod);
      }
      const std::size_t count = index.size();
      std::vector<nbvh_hit> out(any_hit ? 0 : count);
      std::vector<std::uint8_t> flags(any_hit ? count : 0);
      const Rays batch{o.data(), d.data(), tmin.data(), tmax.data(), lod.data(), count};
      try {
        if (any_hit) g->runtime->occluded(batch, flags.data());
        else g->runtime->closest_hit(batch, out.data());
      } catch (...) {
        ++failures;
        g->failures.fetch_add(1, std::memory_order_relaxed);
        out.assign(out.size(), nbvh_hit{std::numeric_limits<float>::infinity(), {0, 0, 0}, {0, 0, 0}, 0});
        flags.assign(flags.size(), 0);
      }
      for (std::size_t j = 0; j < count; ++j) {
        if (any_hit) occ[index[j]] = flags[j];
        else hits[index[j]] = out[j];
      }
    }
  }
};

BatchIntersector::BatchIntersector(unsigned threads) : impl_(std::make_unique<Impl>(threads)) {}
BatchIntersector::~BatchIntersector() = default;

void BatchIntersector::intersect(RTCScene scene, RTCRayHit* rays, std::size_t n, HitAttributes* attributes) {
  Impl& b = *impl_;
  b.failures = 0;
  b.collect_all(n, [&](RTCIntersectContext& ctx, std::size_t i) { rtcIntersect1(scene, &ctx, &rays[i]); });
  b.evaluate(false, [&](std::uint32_t ray) { return rays[ray].ray.tfar; });
  for (std::size_t k = 0; k < b.records.size(); ++k) {
    const Record& r = b.records[k];
    const nbvh_hit& h = b.hits[k];
    RTCRayHit& rh = rays[r.ray];
    if (!h.hit || !(h.t >= r.tmin) || !(h.t <= rh.ray.tfar)) continue;
    auto* packet = reinterpret_cast<RTCRayHitN*>(&rh);
    write_hit(*r.geometry, RTCRayHitN_RayN(packet, 1), RTCRayHitN_HitN(packet, 1), 1, 0, h, 0, r.geom_id, r.inst_id);
    if (attributes)
      for (int c = 0; c < 3; ++c) attributes[r.ray].albedo[c] = h.albedo[c];
  }
}

void BatchIntersector::occluded(RTCScene scene, RTCRay* rays, std::size_t n) {
  Impl& b = *impl_;
  b.failures = 0;
  b.collect_all(n, [&](RTCIntersectContext& ctx, std::size_t i) { rtcOccluded1(scene, &ctx, &rays[i]); });
  // Rays that other geometry already occludes (tfar = -inf) need no network: their records get an empty interval.
  b.evaluate(true, [&](std::uint32_t ray) { return rays[ray].tfar; });
  for (std::size_t k = 0; k < b.records.size(); ++k)
    if (b.occ[k]) rays[b.records[k].ray].tfar = -std::numeric_limits<float>::infinity();
}

std::size_t BatchIntersector::neural_queries() const { return impl_->records.size(); }
std::uint64_t BatchIntersector::failures() const { return impl_->failures; }

}  // namespace embree
}  // namespace nbvh
