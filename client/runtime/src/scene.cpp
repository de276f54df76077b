// Scene packages: the manifest (scene_manifest.cpp), one Runtime per neural prototype, a top-level BVH over the
// instances' world boxes, and the query of nbvh.h ("Scene packages").
//
// A query works on chunks of rays. For each ray of a chunk the top-level BVH gives every instance whose world box
// the ray crosses within [tmin, tmax], sorted by entry. Then rounds: in each, every ray still going takes its next
// instance unless it enters that instance's box after its best hit so far (then it is done: the rest are farther);
// the rays of one prototype are traced together, one batch per prototype per round (the bundle's wavefront keeps its
// network blocks full), each under its instance's inverse transform and with tmax = its best hit. So a ray traces
// the instances it reaches in order of entry, nearest first, and an instance costs a transform and a box test.
// Chunks run side by side on the scene's thread pool; each bundle has one thread, and concurrent queries on it from
// several chunks run on their callers (nbvh::Runtime's solo slots), so nothing is oversubscribed.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <mutex>
#include <string>
#include <vector>

#include "common/parallel_for.hpp"
#include "nbvh/scene.hpp"
#include "scene_manifest.hpp"

namespace nbvh {
namespace {

namespace fs = std::filesystem;

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr std::uint32_t kNone = std::numeric_limits<std::uint32_t>::max();
// Rays per chunk, at most: bounds the per-query memory (the candidate lists grow with rays x instances crossed) while
// keeping each prototype's batch large enough for its wavefront. Chunks are the unit of the scene's parallelism, so
// a query smaller than threads x kChunk is cut into one chunk per thread (of kMinChunk rays at least).
constexpr std::size_t kChunk = std::size_t(1) << 12;
constexpr std::size_t kMinChunk = 256;
constexpr std::uint32_t kLeafSize = 4;
// Instance boxes are grown by this fraction of their prototype's diagonal, as the Python tracer grows them
// (nbvh.client.query.scene.BOX_MARGIN): more than the bundles' 5e-4 dilation, so no hit a bundle reports is culled.
constexpr double kBoxMargin = 2e-3;
constexpr const char* kManifestName = "scene.nbvh.json";

struct Box {
  double lo[3] = {kInf, kInf, kInf};
  double hi[3] = {-kInf, -kInf, -kInf};
  void grow(const double* p) {
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], p[k]);
      hi[k] = std::max(hi[k], p[k]);
    }
  }
  void grow(const Box& b) {
    grow(b.lo);
    grow(b.hi);
  }
};

// The entry and exit of o + t d (inv = 1 / d, zero components replaced by +-1e-30) through a box.
inline void slab(const double* o, const double* inv, const Box& b, double& t0, double& t1) {
  double lo = -kInf, hi = kInf;
  for (int k = 0; k < 3; ++k) {
    const double a = (b.lo[k] - o[k]) * inv[k];
    const double c = (b.hi[k] - o[k]) * inv[k];
    lo = std::max(lo, std::min(a, c));
    hi = std::min(hi, std::max(a, c));
  }
  t0 = lo;
  t1 = hi;
}

// Inverse of an affine row-major 4x4 (column vectors): the 3x3 part by its adjugate, then the translation.
std::array<double, 16> affine_inverse(const std::array<double, 16>& m) {
  const double a = m[0], b = m[1], c = m[2], d = m[4], e = m[5], f = m[6], g = m[8], h = m[9], i = m[10];
  const double det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  const double r = 1.0 / det;
  std::array<double, 16> inv{};
  inv[0] = (e * i - f * h) * r;
  inv[1] = (c * h - b * i) * r;
  inv[2] = (b * f - c * e) * r;
  inv[4] = (f * g - d * i) * r;
  inv[5] = (a * i - c * g) * r;
  inv[6] = (c * d - a * f) * r;
  inv[8] = (d * h - e * g) * r;
  inv[9] = (b * g - a * h) * r;
  inv[10] = (a * e - b * d) * r;
  for (int row = 0; row < 3; ++row)
    inv[std::size_t(4 * row + 3)] = -(inv[std::size_t(4 * row)] * m[3] + inv[std::size_t(4 * row + 1)] * m[7] +
                                      inv[std::size_t(4 * row + 2)] * m[11]);
  inv[15] = 1.0;
  return inv;
}

std::string read_manifest(const fs::path& path, std::uint64_t max_bytes) {
  std::error_code ec;
  const std::uintmax_t size = fs::file_size(path, ec);
  if (ec) throw Error(Status::unreadable, path.string() + ": cannot stat: " + ec.message());
  if (size > max_bytes)
    throw Error(Status::too_large,
                path.string() + ": " + std::to_string(size) + " bytes, over the limit of " + std::to_string(max_bytes));
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error(Status::unreadable, path.string() + ": cannot open");
  std::string text(std::size_t(size), '\0');
  in.read(text.data(), std::streamsize(size));
  if (std::uint64_t(in.gcount()) != size) throw Error(Status::unreadable, path.string() + ": short read");
  return text;
}

struct Candidate {
  double t;  // entry into the instance's box
  std::uint32_t instance;
};

}  // namespace

struct Scene::Impl {
  struct Prototype {
    detail::ManifestPrototype manifest;
    std::string path;
    std::unique_ptr<Runtime> runtime;  // null for triangles
    std::uint32_t instance_count = 0;
  };
  struct Instance {
    std::uint32_t prototype = 0;
    std::int32_t lod = -1;
    std::array<double, 16> transform{}, inverse{};
    Box box;  // world box, grown
  };
  struct Node {
    Box box;
    std::uint32_t first = 0;  // inner: left child (right = first + 1); leaf: first item
    std::uint32_t count = 0;  // items of a leaf; 0 for an inner node
  };

  std::vector<Prototype> prototypes;
  std::vector<Instance> instances;
  std::vector<Node> nodes;
  std::vector<std::uint32_t> items;  // instance indices, leaves' ranges
  std::uint32_t tlas_depth = 0;
  bool triangle_instances = false;
  nbvh_triangle_tracer tracer = nullptr;
  void* tracer_user = nullptr;
  std::unique_ptr<ThreadPool> pool;  // the scene's workers: chunks of rays side by side
  mutable std::mutex pool_mutex;     // held by the query that runs on the pool (others run on their caller)
  mutable std::mutex tracer_mutex;   // one triangle-tracer call at a time

  void build_tlas() {
    const std::size_t n = instances.size();
    items.resize(n);
    for (std::size_t i = 0; i < n; ++i) items[i] = std::uint32_t(i);
    nodes.clear();
    if (n == 0) return;
    nodes.reserve(2 * n);
    nodes.emplace_back();
    struct Task {
      std::uint32_t node, begin, end, depth;
    };
    std::vector<Task> stack{{0, 0, std::uint32_t(n), 1}};
    while (!stack.empty()) {
      const Task task = stack.back();
      stack.pop_back();
      tlas_depth = std::max(tlas_depth, task.depth);
      Box box, centres;
      for (std::uint32_t i = task.begin; i < task.end; ++i) {
        const Box& b = instances[items[i]].box;
        box.grow(b);
        const double c[3] = {0.5 * (b.lo[0] + b.hi[0]), 0.5 * (b.lo[1] + b.hi[1]), 0.5 * (b.lo[2] + b.hi[2])};
        centres.grow(c);
      }
      nodes[task.node].box = box;
      if (task.end - task.begin <= kLeafSize) {
        nodes[task.node].first = task.begin;
        nodes[task.node].count = task.end - task.begin;
        continue;
      }
      int axis = 0;
      for (int k = 1; k < 3; ++k)
        if (centres.hi[k] - centres.lo[k] > centres.hi[axis] - centres.lo[axis]) axis = k;
      const std::uint32_t mid = task.begin + (task.end - task.begin) / 2;
      auto centre = [&](std::uint32_t i) { return instances[i].box.lo[axis] + instances[i].box.hi[axis]; };
      std::nth_element(
          items.begin() + task.begin, items.begin() + mid, items.begin() + task.end,
          [&](std::uint32_t a, std::uint32_t b) { return centre(a) < centre(b) || (centre(a) == centre(b) && a < b); });
      const std::uint32_t left = std::uint32_t(nodes.size());
      nodes.emplace_back();
      nodes.emplace_back();
      nodes[task.node].first = left;
      nodes[task.node].count = 0;
      stack.push_back({left, task.begin, mid, task.depth + 1});
      stack.push_back({left + 1, mid, task.end, task.depth + 1});
    }
  }

  // The instances whose boxes ray (o, inv) crosses within [tmin, tmax], appended to `out`.
  void collect(const double* o, const double* inv, double tmin, double tmax, std::vector<std::uint32_t>& stack,
               std::vector<Candidate>& out) const {
    if (nodes.empty()) return;
    stack.clear();
    stack.push_back(0);
    while (!stack.empty()) {
      const Node& node = nodes[stack.back()];
      stack.pop_back();
      double t0, t1;
      slab(o, inv, node.box, t0, t1);
      if (!(t0 <= t1 && t1 >= tmin && t0 <= tmax)) continue;
      if (node.count == 0) {
        stack.push_back(node.first + 1);
        stack.push_back(node.first);
        continue;
      }
      for (std::uint32_t k = node.first; k < node.first + node.count; ++k) {
        const std::uint32_t i = items[k];
        slab(o, inv, instances[i].box, t0, t1);
        if (t0 <= t1 && t1 >= tmin && t0 <= tmax) out.push_back({std::max(t0, tmin), i});
      }
    }
  }

  // One chunk's working state.
  struct Chunk {
    std::vector<double> o, d, inv, tmin, best;
    std::vector<std::uint8_t> has;
    std::vector<std::uint32_t> hit_instance;
    std::vector<std::size_t> cand_begin, cursor;
    std::vector<Candidate> cands;
    std::vector<std::uint32_t> stack;
    // Per prototype, the (ray, instance) pairs of the current round.
    std::vector<std::vector<std::pair<std::uint32_t, std::uint32_t>>> groups;
    // One batch's rays in the prototype's frame and its answers.
    std::vector<float> bo, bd, btmin, btmax;
    std::vector<std::int32_t> blod;
    std::vector<nbvh_hit> bhits;
    std::vector<std::uint8_t> bocc;
  };

  void trace_group(Chunk& c, std::uint32_t p, bool any_hit, std::size_t base, nbvh_scene_hit* hits,
                   std::uint8_t* occluded) const {
    const auto& group = c.groups[p];
    const std::size_t k = group.size();
    const Prototype& proto = prototypes[p];
    c.bo.resize(3 * k);
    c.bd.resize(3 * k);
    c.btmin.resize(k);
    c.btmax.resize(k);
    c.blod.resize(k);
    c.bhits.resize(k);
    for (std::size_t j = 0; j < k; ++j) {
      const auto [r, i] = group[j];
      const double* m = instances[i].inverse.data();
      const double* o = c.o.data() + 3 * r;
      const double* d = c.d.data() + 3 * r;
      for (int row = 0; row < 3; ++row) {
        const double* a = m + 4 * row;
        c.bo[3 * j + std::size_t(row)] = float(((a[0] * o[0] + a[1] * o[1]) + a[2] * o[2]) + a[3]);
        c.bd[3 * j + std::size_t(row)] = float((a[0] * d[0] + a[1] * d[1]) + a[2] * d[2]);
      }
      c.btmin[j] = float(c.tmin[r]);
      c.btmax[j] = float(c.best[r]);
      c.blod[j] = instances[i].lod;
    }
    if (proto.runtime) {
      Rays rays{c.bo.data(), c.bd.data(), c.btmin.data(), c.btmax.data(), c.blod.data(), k};
      if (any_hit) {
        c.bocc.resize(k);
        proto.runtime->occluded(rays, c.bocc.data());
        for (std::size_t j = 0; j < k; ++j) c.bhits[j].hit = c.bocc[j];
      } else {
        proto.runtime->closest_hit(rays, c.bhits.data());
      }
    } else {
      for (nbvh_hit& h : c.bhits) h = nbvh_hit{std::numeric_limits<float>::infinity(), {0, 0, 0}, {0, 0, 0}, 0};
      const nbvh_status s = tracer(tracer_user, p, c.bo.data(), c.bd.data(), c.btmin.data(), c.btmax.data(), k,
                                   any_hit ? 1 : 0, c.bhits.data());
      if (s != NBVH_OK) {
        const bool known = s > NBVH_OK && s <= NBVH_ERROR_INTERNAL;
        throw Error(known ? Status(s) : Status::internal, "triangle tracer failed for prototype " + std::to_string(p) +
                                                              " (" + proto.manifest.name + "): status " +
                                                              std::to_string(int(s)));
      }
    }
    for (std::size_t j = 0; j < k; ++j) {
      const nbvh_hit& h = c.bhits[j];
      if (!h.hit) continue;
      const auto [r, i] = group[j];
      if (any_hit) {
        c.has[r] = 1;
        occluded[base + r] = 1;
        continue;
      }
      const double t = double(h.t);
      if (!(t >= c.tmin[r])) continue;  // a caller's tracer may answer outside [tmin, tmax]
      const bool accept = c.has[r] ? (t < c.best[r] || (t == c.best[r] && i < c.hit_instance[r])) : t <= c.best[r];
      if (!accept) continue;
      c.best[r] = t;
      c.has[r] = 1;
      c.hit_instance[r] = i;
      nbvh_scene_hit& out = hits[base + r];
      out.t = h.t;
      // The normal through the inverse transpose: n_world[a] = sum_b inverse[b][a] n[b].
      const double* m = instances[i].inverse.data();
      double n[3];
      for (int a = 0; a < 3; ++a)
        n[a] = (double(h.normal[0]) * m[a] + double(h.normal[1]) * m[4 + a]) + double(h.normal[2]) * m[8 + a];
      const double len = std::max(std::sqrt((n[0] * n[0] + n[1] * n[1]) + n[2] * n[2]), 1e-30);
      for (int a = 0; a < 3; ++a) {
        out.normal[a] = float(n[a] / len);
        out.albedo[a] = h.albedo[a];
      }
      out.hit = 1;
      out.instance = i;
      out.prototype = p;
    }
  }

  void trace_chunk(Chunk& c, const Rays& rays, std::size_t base, std::size_t m, bool any_hit, nbvh_scene_hit* hits,
                   std::uint8_t* occluded) const {
    c.o.resize(3 * m);
    c.d.resize(3 * m);
    c.inv.resize(3 * m);
    c.tmin.resize(m);
    c.best.resize(m);
    c.has.assign(m, 0);
    c.hit_instance.assign(m, kNone);
    c.cand_begin.resize(m + 1);
    c.cursor.resize(m);
    c.cands.clear();
    for (std::size_t r = 0; r < m; ++r) {
      const std::size_t g = base + r;
      if (hits) {
        nbvh_scene_hit& h = hits[g];
        h.t = std::numeric_limits<float>::infinity();
        h.normal[0] = h.normal[1] = h.normal[2] = 0;
        h.albedo[0] = h.albedo[1] = h.albedo[2] = 0;
        h.hit = 0;
        h.instance = h.prototype = kNone;
      }
      if (occluded) occluded[g] = 0;
      c.cand_begin[r] = c.cands.size();
      bool valid = true;
      for (int k = 0; k < 3; ++k) {
        c.o[3 * r + std::size_t(k)] = rays.origins[3 * g + std::size_t(k)];
        c.d[3 * r + std::size_t(k)] = rays.directions[3 * g + std::size_t(k)];
        valid = valid && std::isfinite(c.o[3 * r + std::size_t(k)]) && std::isfinite(c.d[3 * r + std::size_t(k)]);
      }
      const double* d = c.d.data() + 3 * r;
      valid = valid && (std::fabs(d[0]) + std::fabs(d[1])) + std::fabs(d[2]) > 0;
      c.tmin[r] = rays.tmin ? double(rays.tmin[g]) : 0.0;
      c.best[r] = rays.tmax ? double(rays.tmax[g]) : kInf;
      valid = valid && !std::isnan(c.tmin[r]) && !std::isnan(c.best[r]);
      if (!valid) continue;
      for (int k = 0; k < 3; ++k) {
        const double dk = std::fabs(d[k]) < 1e-30 ? std::copysign(1e-30, d[k]) : d[k];
        c.inv[3 * r + std::size_t(k)] = 1.0 / dk;
      }
      const std::size_t first = c.cands.size();
      collect(c.o.data() + 3 * r, c.inv.data() + 3 * r, c.tmin[r], c.best[r], c.stack, c.cands);
      std::sort(c.cands.begin() + std::ptrdiff_t(first), c.cands.end(), [](const Candidate& a, const Candidate& b) {
        return a.t < b.t || (a.t == b.t && a.instance < b.instance);
      });
    }
    c.cand_begin[m] = c.cands.size();

    std::vector<std::uint32_t> active, next;
    for (std::size_t r = 0; r < m; ++r) {
      c.cursor[r] = c.cand_begin[r];
      if (c.cand_begin[r] < c.cand_begin[r + 1]) active.push_back(std::uint32_t(r));
    }
    c.groups.resize(prototypes.size());
    std::vector<std::uint32_t> touched;
    while (!active.empty()) {
      next.clear();
      touched.clear();
      for (const std::uint32_t r : active) {
        if (any_hit && c.has[r]) continue;
        const std::size_t cur = c.cursor[r];
        if (cur >= c.cand_begin[r + 1] || !(c.cands[cur].t <= c.best[r])) continue;  // the rest are farther
        const std::uint32_t i = c.cands[cur].instance;
        const std::uint32_t p = instances[i].prototype;
        if (c.groups[p].empty()) touched.push_back(p);
        c.groups[p].push_back({r, i});
        c.cursor[r] = cur + 1;
        if (cur + 1 < c.cand_begin[r + 1]) next.push_back(r);
      }
      std::sort(touched.begin(), touched.end());
      for (const std::uint32_t p : touched) {
        trace_group(c, p, any_hit, base, hits, occluded);
        c.groups[p].clear();
      }
      active.swap(next);
    }
  }

  void trace(const Rays& rays, bool any_hit, nbvh_scene_hit* hits, std::uint8_t* occluded) const {
    if (rays.count == 0) return;
    if (!rays.origins || !rays.directions || (!hits && !occluded))
      throw Error(Status::invalid_argument, "origins, directions and the output array must not be null");
    if (rays.lods) throw Error(Status::invalid_argument, "a scene query takes no LoDs: each instance has its own");
    if (triangle_instances && !tracer) {
      std::uint32_t kept = 0;
      std::string names;
      for (const Prototype& p : prototypes)
        if (!p.runtime && p.instance_count) names += (kept++ ? ", " : "") + p.manifest.name;
      throw Error(Status::invalid_argument, "the package keeps " + std::to_string(kept) +
                                                " prototype(s) as triangles (" + names +
                                                "): install a triangle tracer (nbvh_scene_set_triangle_tracer)");
    }
    std::unique_lock<std::mutex> pool_lock(pool_mutex, std::try_to_lock);
    const unsigned workers = pool_lock.owns_lock() ? pool->size() : 1;
    const std::size_t per_worker = (rays.count + workers - 1) / workers;
    const std::size_t chunk = std::clamp(per_worker, kMinChunk, kChunk);
    const std::size_t chunks = (rays.count + chunk - 1) / chunk;
    if (workers == 1 || chunks == 1) {
      Chunk c;
      for (std::size_t k = 0; k < chunks; ++k)
        trace_chunk(c, rays, k * chunk, std::min(chunk, rays.count - k * chunk), any_hit, hits, occluded);
      return;
    }
    std::vector<Chunk> scratch(workers);
    pool->parallel_for(
        chunks,
        [&](std::size_t begin, std::size_t end, unsigned worker) {
          for (std::size_t k = begin; k < end; ++k)
            trace_chunk(scratch[worker], rays, k * chunk, std::min(chunk, rays.count - k * chunk), any_hit, hits,
                        occluded);
        },
        1);
  }
};

std::unique_ptr<Scene> Scene::open(const std::string& folder, const SceneOptions& options) {
  const fs::path root(folder);
  std::error_code ec;
  if (!fs::is_directory(root, ec))
    throw Error(Status::unreadable, folder + ": not a scene package folder (unpack a .zip package first)");
  const fs::path manifest_path = root / kManifestName;
  if (!fs::is_regular_file(manifest_path, ec)) throw Error(Status::unreadable, folder + ": no " + kManifestName);
  const std::string where = folder + ": " + kManifestName;
  detail::SceneManifestData manifest =
      detail::parse_scene_manifest(read_manifest(manifest_path, options.max_manifest_bytes), where);

  auto impl = std::make_unique<Impl>();
  impl->prototypes.resize(manifest.prototypes.size());
  for (std::size_t k = 0; k < manifest.prototypes.size(); ++k) {
    Impl::Prototype& p = impl->prototypes[k];
    p.manifest = std::move(manifest.prototypes[k]);
    p.path = (root / p.manifest.file).string();
    const std::string at = folder + ": prototype " + std::to_string(k) + " (" + p.manifest.name + ")";
    if (!fs::is_regular_file(p.path, ec)) throw Error(Status::unreadable, at + ": " + p.manifest.file + " is missing");
    if (p.manifest.representation != NBVH_REPRESENTATION_NEURAL) continue;
    try {
      // One thread each: the scene runs its chunks side by side, each chunk's bundle queries on its own thread.
      OpenOptions bundle_options = options.bundle;
      bundle_options.threads = 1;
      p.runtime = Runtime::open(p.path, bundle_options);
    } catch (const Error& e) {
      throw Error(e.status(), at + ": " + e.what());
    }
  }

  // Each prototype's box in its own frame: its bounds grown by the margin, joined with its bundle's root box.
  std::vector<Box> local(impl->prototypes.size());
  for (std::size_t k = 0; k < impl->prototypes.size(); ++k) {
    const Impl::Prototype& p = impl->prototypes[k];
    const auto& lo = p.manifest.bounds_min;
    const auto& hi = p.manifest.bounds_max;
    const double dx = hi[0] - lo[0], dy = hi[1] - lo[1], dz = hi[2] - lo[2];
    const double margin = kBoxMargin * std::sqrt((dx * dx + dy * dy) + dz * dz);
    for (int a = 0; a < 3; ++a) {
      local[k].lo[a] = lo[std::size_t(a)] - margin;
      local[k].hi[a] = hi[std::size_t(a)] + margin;
    }
    if (p.runtime) {
      const nbvh_bundle_info info = p.runtime->info();
      const double blo[3] = {info.bounds_min[0], info.bounds_min[1], info.bounds_min[2]};
      const double bhi[3] = {info.bounds_max[0], info.bounds_max[1], info.bounds_max[2]};
      local[k].grow(blo);
      local[k].grow(bhi);
    }
  }

  impl->instances.resize(manifest.instances.size());
  for (std::size_t k = 0; k < manifest.instances.size(); ++k) {
    const detail::ManifestInstance& mi = manifest.instances[k];
    Impl::Instance& inst = impl->instances[k];
    Impl::Prototype& p = impl->prototypes[mi.prototype];
    inst.prototype = mi.prototype;
    inst.transform = mi.transform;
    inst.inverse = affine_inverse(mi.transform);
    ++p.instance_count;
    if (p.runtime) {
      const std::uint32_t lods = p.runtime->lod_count();
      if (mi.has_lod && mi.lod >= lods)
        throw Error(Status::corrupt, where + ": instance " + std::to_string(k) + ": lod " + std::to_string(mi.lod) +
                                         ", but the bundle of prototype " + std::to_string(mi.prototype) + " has " +
                                         std::to_string(lods) + " levels of detail");
      inst.lod = mi.has_lod ? std::int32_t(mi.lod) : std::int32_t(lods) - 1;
    } else {
      impl->triangle_instances = true;
    }
    const Box& b = local[mi.prototype];
    const double* m = inst.transform.data();
    for (int corner = 0; corner < 8; ++corner) {
      const double p3[3] = {(corner & 1) ? b.hi[0] : b.lo[0], (corner & 2) ? b.hi[1] : b.lo[1],
                            (corner & 4) ? b.hi[2] : b.lo[2]};
      double w[3];
      for (int row = 0; row < 3; ++row)
        w[row] = ((m[4 * row] * p3[0] + m[4 * row + 1] * p3[1]) + m[4 * row + 2] * p3[2]) + m[4 * row + 3];
      inst.box.grow(w);
    }
  }
  impl->build_tlas();
  impl->pool = std::make_unique<ThreadPool>(options.bundle.threads);  // 0: hardware threads
  return std::unique_ptr<Scene>(new Scene(std::move(impl)));
}

Scene::Scene(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Scene::~Scene() = default;

std::uint32_t Scene::prototype_count() const { return std::uint32_t(impl_->prototypes.size()); }
std::uint32_t Scene::instance_count() const { return std::uint32_t(impl_->instances.size()); }

nbvh_scene_properties Scene::info() const {
  nbvh_scene_properties info{};
  info.prototype_count = prototype_count();
  info.instance_count = instance_count();
  info.tlas_nodes = std::uint32_t(impl_->nodes.size());
  info.has_triangle_tracer = impl_->tracer ? 1 : 0;
  std::uint64_t owned = impl_->instances.size() * sizeof(Impl::Instance) + impl_->nodes.size() * sizeof(Impl::Node) +
                        impl_->items.size() * sizeof(std::uint32_t);
  for (const Impl::Prototype& p : impl_->prototypes) {
    if (p.runtime) {
      ++info.neural_prototypes;
      const nbvh_bundle_info b = p.runtime->info();
      info.bundle_bytes += b.file_bytes;
      owned += b.owned_bytes;
    } else {
      ++info.triangle_prototypes;
    }
  }
  info.owned_bytes = owned;
  Box all;
  for (const Impl::Instance& i : impl_->instances) all.grow(i.box);
  for (int k = 0; k < 3; ++k) {
    info.bounds_min[k] = impl_->instances.empty() ? 0.0f : float(all.lo[k]);
    info.bounds_max[k] = impl_->instances.empty() ? 0.0f : float(all.hi[k]);
  }
  return info;
}

nbvh_scene_prototype_info Scene::prototype(std::uint32_t index) const {
  if (index >= impl_->prototypes.size())
    throw Error(Status::invalid_argument, "prototype " + std::to_string(index) + " does not exist (" +
                                              std::to_string(impl_->prototypes.size()) + " prototypes)");
  const Impl::Prototype& p = impl_->prototypes[index];
  nbvh_scene_prototype_info info{};
  info.name = p.manifest.name.c_str();
  info.file = p.path.c_str();
  info.representation = p.manifest.representation;
  info.lod_count = p.runtime ? p.runtime->lod_count() : 0;
  info.instance_count = p.instance_count;
  for (int k = 0; k < 3; ++k) {
    info.bounds_min[k] = float(p.manifest.bounds_min[std::size_t(k)]);
    info.bounds_max[k] = float(p.manifest.bounds_max[std::size_t(k)]);
  }
  return info;
}

nbvh_scene_instance_info Scene::instance(std::uint32_t index) const {
  if (index >= impl_->instances.size())
    throw Error(Status::invalid_argument, "instance " + std::to_string(index) + " does not exist (" +
                                              std::to_string(impl_->instances.size()) + " instances)");
  const Impl::Instance& i = impl_->instances[index];
  nbvh_scene_instance_info info{};
  info.prototype = i.prototype;
  info.lod = impl_->prototypes[i.prototype].runtime ? i.lod : -1;
  std::memcpy(info.transform, i.transform.data(), sizeof(info.transform));
  std::memcpy(info.inverse, i.inverse.data(), sizeof(info.inverse));
  return info;
}

Runtime* Scene::bundle(std::uint32_t prototype) const {
  return prototype < impl_->prototypes.size() ? impl_->prototypes[prototype].runtime.get() : nullptr;
}

void Scene::set_triangle_tracer(nbvh_triangle_tracer tracer, void* user) {
  impl_->tracer = tracer;
  impl_->tracer_user = user;
}

void Scene::closest_hit(const Rays& rays, nbvh_scene_hit* out) { impl_->trace(rays, false, out, nullptr); }

void Scene::occluded(const Rays& rays, std::uint8_t* out) { impl_->trace(rays, true, nullptr, out); }

}  // namespace nbvh
