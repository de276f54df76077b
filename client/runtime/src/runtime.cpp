// Ray queries: the traversal of docs/bundle-format.md §8, decision for decision the one of the Python reference
// runtime (nbvh.client.query.runtime / traversal): float64 ray arithmetic, near child first, culling against the
// best hit when an entry is popped, one leaf per ray per round, leaves evaluated in batches by the network.
//
// Each task takes a chunk of rays and runs a wavefront on it that keeps the network's blocks full: a queue of leaf
// chords, one per ray at most, evaluated 64 at a time, each ray advanced to its next leaf after its chord's answer.
// Per ray this is exactly the sequence of decisions of the reference, so results do not depend on the chunking,
// the threads or which rays share a block.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <limits>
#include <mutex>
#include <string>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "aligned_buffer.hpp"
#include "common/parallel_for.hpp"
#include "evaluator.hpp"
#include "nbvh/runtime.hpp"

namespace nbvh {
namespace {

using detail::AlignedBuffer;
using detail::kLanes;

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr std::size_t kMaxChunk = 1024;                     // rays per task
constexpr std::size_t kStackBudget = std::size_t(4) << 20;  // bytes of traversal stack per thread, at most
constexpr std::size_t kSegmentsPerTask = 4 * kLanes;
constexpr std::size_t kClaim = 64;     // rays a worker claims at a time
constexpr unsigned kMaxSoloSlots = 8;  // concurrent queries beyond the pool's, side by side (more wait for a slot)

struct ThreadScratch {
  detail::EvalScratch eval;
  AlignedBuffer<double> o, d, inv;         // 3 per ray
  AlignedBuffer<double> tmin, tmax, best;  // 1 per ray
  AlignedBuffer<std::int32_t> lod;
  AlignedBuffer<std::uint8_t> hit;
  AlignedBuffer<std::uint32_t> sp;
  AlignedBuffer<std::uint32_t> stack_node;  // capacity per ray
  AlignedBuffer<double> stack_t;
  AlignedBuffer<std::uint32_t> seg_ray, seg_node;  // the pending chords' slots and leaves
  AlignedBuffer<std::uint32_t> gidx;               // per slot: the ray's index in the batch
  AlignedBuffer<std::uint32_t> free_slots, fresh;  // free slots; claimed rays not yet started
  alignas(64) float entry[3 * kLanes];
  alignas(64) float exit[3 * kLanes];
  double seg_ta[kLanes], seg_tb[kLanes];
  bool seg_inside[kLanes];
  std::uint32_t block_ray[kLanes];
  std::uint64_t segments = 0, blocks = 0;  // of the current query

  std::size_t bytes() const {
    return eval.bytes() + o.bytes() + d.bytes() + inv.bytes() + tmin.bytes() + tmax.bytes() + best.bytes() +
           lod.bytes() + hit.bytes() + sp.bytes() + stack_node.bytes() + stack_t.bytes() + seg_ray.bytes() +
           seg_node.bytes() + gidx.bytes() + free_slots.bytes() + fresh.bytes() + sizeof(*this);
  }
};

// A node's box as float64 (bmin xyz, bmax xyz), converted once at open: the leaf chords' slab test.
struct Box {
  double lo[3], hi[3];
};

// What expanding an inner node reads, in one cache line: its children's boxes side by side (float32, as in the
// file; each axis's two values adjacent, so both slab tests run as one 2-lane float64 computation), its first child
// and that child's LoD (is_leaf). Made once at open from the NODE records. A leaf node's entry has child = 0.
struct alignas(64) Expand {
  float lo[3][2];  // [axis][child a, child b]
  float hi[3][2];
  std::uint32_t child = 0;
  std::int32_t child_lod = 0;
};
static_assert(sizeof(Expand) == 64, "one cache line per node");

inline void slab(const double* o, const double* inv, const Box& n, double& t0, double& t1) {
  double lo = -kInf, hi = kInf;
  for (int k = 0; k < 3; ++k) {
    const double a = (n.lo[k] - o[k]) * inv[k];
    const double b = (n.hi[k] - o[k]) * inv[k];
    const double mn = a < b ? a : b, mx = a < b ? b : a;  // np.minimum / np.maximum (no NaN can occur here)
    lo = k == 0 ? mn : (lo < mn ? mn : lo);
    hi = k == 0 ? mx : (hi < mx ? hi : mx);
  }
  t0 = lo;
  t1 = hi;
}

inline double max_d(double a, double b) { return a < b ? b : a; }

// Both children's slab tests at once: the same float64 operations as slab() on each, lane by lane (SSE2's MINPD
// is `a < b ? a : b` and MAXPD `a > b ? a : b`, so the operand order below makes every select that of slab(), signed
// zeros included), hence bit-identical entries and exits.
inline void slab_pair(const double* o, const double* inv, const Expand& e, double& ta0, double& ta1, double& tb0,
                      double& tb1) {
#if defined(__SSE2__)
  __m128d lo = _mm_setzero_pd(), hi = _mm_setzero_pd();
  for (int k = 0; k < 3; ++k) {
    const __m128d ok = _mm_set1_pd(o[k]), ik = _mm_set1_pd(inv[k]);
    const __m128d blo = _mm_cvtps_pd(_mm_castsi128_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(e.lo[k]))));
    const __m128d bhi = _mm_cvtps_pd(_mm_castsi128_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(e.hi[k]))));
    const __m128d a = _mm_mul_pd(_mm_sub_pd(blo, ok), ik);
    const __m128d b = _mm_mul_pd(_mm_sub_pd(bhi, ok), ik);
    const __m128d mn = _mm_min_pd(a, b);    // a < b ? a : b
    const __m128d mx = _mm_max_pd(b, a);    // b > a ? b : a, which is a < b ? b : a
    lo = k == 0 ? mn : _mm_max_pd(mn, lo);  // lo < mn ? mn : lo
    hi = k == 0 ? mx : _mm_min_pd(hi, mx);  // hi < mx ? hi : mx
  }
  ta0 = _mm_cvtsd_f64(lo);
  tb0 = _mm_cvtsd_f64(_mm_unpackhi_pd(lo, lo));
  ta1 = _mm_cvtsd_f64(hi);
  tb1 = _mm_cvtsd_f64(_mm_unpackhi_pd(hi, hi));
#else
  Box a, b;
  for (int k = 0; k < 3; ++k) {
    a.lo[k] = e.lo[k][0];
    b.lo[k] = e.lo[k][1];
    a.hi[k] = e.hi[k][0];
    b.hi[k] = e.hi[k][1];
  }
  slab(o, inv, a, ta0, ta1);
  slab(o, inv, b, tb0, tb1);
#endif
}

}  // namespace

struct Runtime::Impl {
  Bundle bundle;
  detail::Evaluator evaluator;
  ThreadPool pool;
  std::vector<ThreadScratch> scratch;  // the pool's workers', 0 .. threads-1
  std::mutex pool_mutex;               // held by the query that runs on the pool
  // Concurrent queries: when the pool is busy, a query runs on its calling thread alone with one of these (made
  // at open, so queries still allocate nothing); when all are taken it waits for one.
  std::vector<ThreadScratch> solo;
  std::vector<ThreadScratch*> solo_free;
  std::mutex solo_mutex;
  std::condition_variable solo_cv;
  const Node* nodes;
  std::vector<Box> boxes;      // the nodes' boxes in float64
  std::vector<Expand> expand;  // per node: what expanding it reads
  std::uint32_t stack_capacity;
  std::size_t chunk;
  double depth_epsilon, self_hit_guard;
  std::int32_t finest;

  Impl(Bundle b, const OpenOptions& options)
      : bundle(std::move(b)),
        evaluator(bundle, options.fp32_weights, options.portable_kernels),
        pool(options.threads),  // 0: hardware threads
        scratch(pool.size()),
        solo(std::min<unsigned>(hardware_threads(), kMaxSoloSlots)),
        nodes(bundle.nodes()) {
    const ModelHeader& m = bundle.model();
    depth_epsilon = m.depth_epsilon;
    self_hit_guard = m.self_hit_guard;
    finest = std::int32_t(m.lod_count) - 1;
    // Depth of the tree (children come after their parents, so one forward pass). A ray's stack never holds
    // more than depth + 1 entries: each expansion pops one entry and pushes at most two, one level deeper.
    const std::uint32_t n = bundle.node_count();
    boxes.resize(n);
    expand.resize(n);
    for (std::uint32_t i = 0; i < n; ++i) {
      for (int k = 0; k < 3; ++k) {
        boxes[i].lo[k] = nodes[i].bmin[k];
        boxes[i].hi[k] = nodes[i].bmax[k];
      }
      if (const std::uint32_t c = nodes[i].child) {  // validated at open: c + 1 < n
        Expand& e = expand[i];
        e.child = c;
        e.child_lod = std::int32_t(nodes[c].lod);
        for (int k = 0; k < 3; ++k)
          for (int j = 0; j < 2; ++j) {
            e.lo[k][j] = nodes[c + std::uint32_t(j)].bmin[k];
            e.hi[k][j] = nodes[c + std::uint32_t(j)].bmax[k];
          }
      }
    }
    std::vector<std::uint32_t> depth(n, 0);
    std::uint32_t deepest = 0;
    for (std::uint32_t i = 0; i < n; ++i) {
      deepest = std::max(deepest, depth[i]);
      if (const std::uint32_t c = nodes[i].child) {
        depth[c] = std::max(depth[c], depth[i] + 1);
        depth[c + 1] = std::max(depth[c + 1], depth[i] + 1);
      }
    }
    stack_capacity = deepest + 2;
    const std::size_t per_ray = std::size_t(stack_capacity) * (sizeof(std::uint32_t) + sizeof(double));
    chunk = std::clamp<std::size_t>(kStackBudget / per_ray, 16, kMaxChunk);
    for (ThreadScratch& s : solo) solo_free.push_back(&s);
    for (ThreadScratch* sp : all_scratch()) {
      ThreadScratch& s = *sp;
      evaluator.init_scratch(s.eval);
      s.o.resize(3 * chunk);
      s.d.resize(3 * chunk);
      s.inv.resize(3 * chunk);
      s.tmin.resize(chunk);
      s.tmax.resize(chunk);
      s.best.resize(chunk);
      s.lod.resize(chunk);
      s.hit.resize(chunk);
      s.sp.resize(chunk);
      s.stack_node.resize(chunk * stack_capacity);
      s.stack_t.resize(chunk * stack_capacity);
      s.seg_ray.resize(chunk);
      s.seg_node.resize(chunk);
      s.gidx.resize(chunk);
      s.free_slots.resize(chunk);
      s.fresh.resize(chunk);
    }
  }

  std::vector<ThreadScratch*> all_scratch() {
    std::vector<ThreadScratch*> out;
    for (ThreadScratch& s : scratch) out.push_back(&s);
    for (ThreadScratch& s : solo) out.push_back(&s);
    return out;
  }

  // Runs body(n, chunk, fn(begin, end, scratch)) on the pool when it is free, else on the calling thread with a solo
  // scratch: concurrent queries on one handle proceed side by side instead of queueing behind each other.
  template <class Fn>
  QueryStats run_query(std::size_t n, std::size_t chunk, Fn&& fn) {
    std::unique_lock<std::mutex> pool_lock(pool_mutex, std::try_to_lock);
    if (pool_lock.owns_lock()) {
      for (ThreadScratch& s : scratch) s.segments = s.blocks = 0;
      pool.parallel_for(
          n, [&](std::size_t begin, std::size_t end, unsigned worker) { fn(begin, end, scratch[worker]); }, chunk);
      QueryStats stats;
      for (const ThreadScratch& s : scratch) {
        stats.segments_evaluated += s.segments;
        stats.blocks_evaluated += s.blocks;
      }
      return stats;
    }
    ThreadScratch* s;
    {
      std::unique_lock<std::mutex> lock(solo_mutex);
      solo_cv.wait(lock, [&] { return !solo_free.empty(); });
      s = solo_free.back();
      solo_free.pop_back();
    }
    struct Release {  // the slot goes back even when fn throws
      Impl& impl;
      ThreadScratch* s;
      ~Release() {
        {
          std::lock_guard<std::mutex> lock(impl.solo_mutex);
          impl.solo_free.push_back(s);
        }
        impl.solo_cv.notify_one();
      }
    } release{*this, s};
    s->segments = s->blocks = 0;
    for (std::size_t begin = 0; begin < n; begin += chunk) fn(begin, std::min(n, begin + chunk), *s);
    return QueryStats{s->segments, s->blocks};
  }

  bool is_leaf(std::uint32_t node, std::int32_t lod) const {
    const Expand& e = expand[node];
    return e.child == 0 || e.child_lod > lod;
  }

  // Pops entries of ray r until a leaf not culled by best; returns it, or UINT32_MAX when the stack runs out.
  std::uint32_t advance(ThreadScratch& s, std::uint32_t r) const {
    std::uint32_t sp = s.sp[r];
    std::uint32_t* stack_node = s.stack_node.data() + std::size_t(r) * stack_capacity;
    double* stack_t = s.stack_t.data() + std::size_t(r) * stack_capacity;
    const double* o = s.o.data() + 3 * r;
    const double* inv = s.inv.data() + 3 * r;
    const double tmin = s.tmin[r], tmax = s.tmax[r], best = s.best[r];
    const std::int32_t lod = s.lod[r];
    std::uint32_t found = std::numeric_limits<std::uint32_t>::max();
    while (sp > 0) {
      --sp;
      const std::uint32_t node = stack_node[sp];
      const double t_near = stack_t[sp];
      if (!(t_near <= best)) continue;  // culled
      if (is_leaf(node, lod)) {
        found = node;
        break;
      }
      const Expand& e = expand[node];
      const std::uint32_t c = e.child;
      double ta0, ta1, tb0, tb1;
      slab_pair(o, inv, e, ta0, ta1, tb0, tb1);
      const bool a_first = max_d(ta0, tmin) <= max_d(tb0, tmin);  // a tie goes to the first child
      const std::uint32_t near = a_first ? c : c + 1, far = a_first ? c + 1 : c;
      const double n0 = a_first ? ta0 : tb0, n1 = a_first ? ta1 : tb1;
      const double f0 = a_first ? tb0 : ta0, f1 = a_first ? tb1 : ta1;
      if (f0 <= f1 && f1 >= tmin && f0 <= tmax && sp < stack_capacity) {
        stack_node[sp] = far;
        stack_t[sp] = max_d(f0, tmin);
        ++sp;
      }
      if (n0 <= n1 && n1 >= tmin && n0 <= tmax && sp < stack_capacity) {
        stack_node[sp] = near;
        stack_t[sp] = max_d(n0, tmin);
        ++sp;
      }
    }
    s.sp[r] = sp;
    return found;
  }

  // Ray g of the batch into slot i of the scratch: float64 state, the root on its stack, its output a miss.
  void init_ray(ThreadScratch& s, std::size_t i, std::size_t g, const Rays& rays, nbvh_hit* hits) const {
    s.gidx[i] = std::uint32_t(g);
    double o[3], d[3];
    bool valid = true;
    double abs_sum = 0;
    for (int k = 0; k < 3; ++k) {
      o[k] = rays.origins[3 * g + k];
      d[k] = rays.directions[3 * g + k];
      valid = valid && std::isfinite(o[k]) && std::isfinite(d[k]);
    }
    abs_sum = (std::fabs(d[0]) + std::fabs(d[1])) + std::fabs(d[2]);
    valid = valid && abs_sum > 0;
    const double tmin = rays.tmin ? double(rays.tmin[g]) : 0.0;
    double tmax = rays.tmax ? double(rays.tmax[g]) : kInf;
    if (!valid) {  // invalid rays overlap nothing and simply miss
      for (int k = 0; k < 3; ++k) {
        o[k] = 0;
        d[k] = 1;
      }
      tmax = -kInf;
    }
    for (int k = 0; k < 3; ++k) {
      s.o[3 * i + k] = o[k];
      s.d[3 * i + k] = d[k];
      const double dk = std::fabs(d[k]) < 1e-30 ? std::copysign(1e-30, d[k]) : d[k];
      s.inv[3 * i + k] = 1.0 / dk;
    }
    s.tmin[i] = tmin;
    s.tmax[i] = tmax;
    s.best[i] = tmax;
    s.lod[i] = rays.lods ? rays.lods[g] : finest;
    s.hit[i] = 0;
    s.sp[i] = 0;
    double t0, t1;
    slab(s.o.data() + 3 * i, s.inv.data() + 3 * i, boxes[0], t0, t1);
    if (t0 <= t1 && t1 >= tmin && t0 <= tmax) {
      s.stack_node[i * stack_capacity] = 0;
      s.stack_t[i * stack_capacity] = max_d(t0, tmin);
      s.sp[i] = 1;
    }
    if (hits) {
      nbvh_hit& h = hits[g];
      h.t = std::numeric_limits<float>::infinity();
      h.normal[0] = h.normal[1] = h.normal[2] = 0;
      h.albedo[0] = h.albedo[1] = h.albedo[2] = 0;
      h.hit = 0;
    }
  }

  // One worker's share of a query: rays are claimed kClaim at a time from `next` into free slots of the scratch
  // whenever fewer than 64 leaf chords are pending, so the network's blocks stay full across the whole batch (a
  // task's last blocks were partly empty when each task of rays ran its own wavefront).
  void trace_worker(ThreadScratch& s, const Rays& rays, std::atomic<std::size_t>& next, bool any_hit, nbvh_hit* hits,
                    std::uint8_t* occluded) const {
    // The wavefront, kept full: a queue of pending leaf chords (at most one per ray). A block takes the 64 oldest;
    // while fewer than 64 are pending, rays not yet started are advanced to their first leaf. After its block each
    // ray is advanced to its next leaf and queued again. Per ray this is the same sequence of decisions as one leaf
    // per ray per round, so the answers do not change; only the blocks are fuller.
    const double eps = depth_epsilon, guard = self_hit_guard;
    const ModelHeader& model = bundle.model();
    const std::array<float, 3>* constant_albedo = model.has_constant_albedo ? &model.constant_albedo : nullptr;
    std::uint32_t* pend_ray = s.seg_ray.data();
    std::uint32_t* pend_node = s.seg_node.data();
    std::uint32_t* free_slots = s.free_slots.data();
    std::uint32_t* fresh = s.fresh.data();
    std::size_t n_pend = 0, n_fresh = 0, n_free = chunk;
    for (std::size_t i = 0; i < chunk; ++i) free_slots[i] = std::uint32_t(chunk - 1 - i);
    const std::size_t claim = std::min(kClaim, chunk);
    bool exhausted = false;
    constexpr std::uint32_t kNone = std::numeric_limits<std::uint32_t>::max();
    // A ray without further leaves: its answer out, its slot free.
    auto finish = [&](std::uint32_t r) {
      const std::size_t g = s.gidx[r];
      if (hits && s.hit[r]) {
        hits[g].hit = 1;
        hits[g].t = float(s.best[r]);
      }
      if (occluded) occluded[g] = s.hit[r];
      free_slots[n_free++] = r;
    };
    // A ray's next leaf chord into the queue, or its answer out when it has none.
    auto queue_next_leaf = [&](std::uint32_t r) {
      const std::uint32_t leaf = s.sp[r] ? advance(s, r) : kNone;
      if (leaf == kNone) {
        finish(r);
        return;
      }
      pend_ray[n_pend] = r;
      pend_node[n_pend] = leaf;
      ++n_pend;
    };
    for (;;) {
      while (n_pend < std::size_t(kLanes)) {
        if (n_fresh == 0) {
          if (exhausted || n_free < claim) break;
          const std::size_t b = next.fetch_add(claim, std::memory_order_relaxed);
          if (b >= rays.count) {
            exhausted = true;
            break;
          }
          const std::size_t e = std::min(rays.count, b + claim);
          for (std::size_t g = b; g < e; ++g) {
            const std::uint32_t slot = free_slots[--n_free];
            init_ray(s, slot, g, rays, hits);
            fresh[n_fresh++] = slot;
          }
          std::reverse(fresh, fresh + n_fresh);  // started in batch order
        }
        queue_next_leaf(fresh[--n_fresh]);
      }
      if (n_pend == 0) break;
      const int nb = int(std::min<std::size_t>(kLanes, n_pend));
      s.segments += std::uint64_t(nb);
      ++s.blocks;
      for (int j = 0; j < nb; ++j) {
        const std::uint32_t r = pend_ray[j];
        const double* o = s.o.data() + 3 * r;
        const double* d = s.d.data() + 3 * r;
        double ta, tb;
        slab(o, s.inv.data() + 3 * r, boxes[pend_node[j]], ta, tb);
        const bool inside = ta < s.tmin[r];  // the ray starts inside the box: reversed chord
        const double t_from = inside ? tb : ta, t_to = inside ? ta : tb;
        for (int k = 0; k < 3; ++k) {
          s.entry[3 * j + k] = float(o[k] + t_from * d[k]);
          s.exit[3 * j + k] = float(o[k] + t_to * d[k]);
        }
        s.seg_ta[j] = ta;
        s.seg_tb[j] = tb;
        s.seg_inside[j] = inside;
        s.block_ray[j] = r;
      }
      evaluator.evaluate(s.entry, s.exit, nb, s.eval);
      // The block's entries leave the queue; the chords still pending move to its front.
      std::memmove(pend_ray, pend_ray + nb, (n_pend - std::size_t(nb)) * sizeof(std::uint32_t));
      std::memmove(pend_node, pend_node + nb, (n_pend - std::size_t(nb)) * sizeof(std::uint32_t));
      n_pend -= std::size_t(nb);
      const detail::BlockOutput& out = s.eval.out;
      for (int j = 0; j < nb; ++j) {
        const std::uint32_t r = s.block_ray[j];
        const double* d = s.d.data() + 3 * r;
        const double ta = s.seg_ta[j], tb = s.seg_tb[j];
        const bool inside = s.seg_inside[j];
        const double length = tb - ta;
        const double norm = std::sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]);
        // depth_epsilon is a world length; t is in units of the direction's length.
        const double step = double(out.depth[j]) * (length + eps / norm);
        const double t_hit = inside ? tb - step : ta + step;
        const double tmin = s.tmin[r];
        const bool accept = out.visibility[j] > 0.5f && t_hit >= tmin && t_hit <= s.best[r] &&
                            (!inside || t_hit - tmin >= guard * length);
        if (accept) {
          s.best[r] = t_hit;
          s.hit[r] = 1;
          if (hits) {
            nbvh_hit& h = hits[s.gidx[r]];
            for (int k = 0; k < 3; ++k) {
              h.normal[k] = out.normal[k][j];
              h.albedo[k] = constant_albedo ? (*constant_albedo)[k] : out.albedo[k][j];
            }
          }
          if (any_hit) s.sp[r] = 0;
        }
        queue_next_leaf(r);
      }
    }
  }

  QueryStats trace(const Rays& rays, bool any_hit, nbvh_hit* hits, std::uint8_t* occluded) {
    if (rays.count == 0) return {};
    if (!rays.origins || !rays.directions || (!hits && !occluded))
      throw Error(Status::invalid_argument, "origins, directions and the output array must not be null");
    if (rays.lods)
      for (std::size_t i = 0; i < rays.count; ++i)
        if (rays.lods[i] < 0 || rays.lods[i] > finest)
          throw Error(Status::invalid_argument, "lod must be in 0.." + std::to_string(finest) + " (ray " +
                                                    std::to_string(i) + " asks for " + std::to_string(rays.lods[i]) +
                                                    ")");
    // One call per worker; each claims rays until none is left (dynamic balance, kClaim rays at a time).
    std::atomic<std::size_t> next{0};
    return run_query(pool.size(), 1, [&](std::size_t, std::size_t, ThreadScratch& s) {
      trace_worker(s, rays, next, any_hit, hits, occluded);
    });
  }

  void segment_query(const float* entry, const float* exit, std::size_t n, const SegmentOutputs& out) {
    if (n == 0) return;
    if (!entry || !exit) throw Error(Status::invalid_argument, "entry and exit must not be null");
    auto task = [&](std::size_t begin, std::size_t end, ThreadScratch& s) {
      for (std::size_t b0 = begin; b0 < end; b0 += kLanes) {
        const int nb = int(std::min<std::size_t>(kLanes, end - b0));
        evaluator.evaluate(entry + 3 * b0, exit + 3 * b0, nb, s.eval);
        const detail::BlockOutput& o = s.eval.out;
        for (int j = 0; j < nb; ++j) {
          const std::size_t i = b0 + j;
          if (out.visibility) out.visibility[i] = o.visibility[j];
          if (out.depth) out.depth[i] = o.depth[j];
          for (int k = 0; k < 3; ++k) {
            if (out.normal) out.normal[3 * i + k] = o.normal[k][j];
            if (out.albedo) out.albedo[3 * i + k] = o.albedo[k][j];
          }
        }
      }
    };
    run_query(n, kSegmentsPerTask, task);
  }
};

std::unique_ptr<Runtime> Runtime::open(const std::string& path, const OpenOptions& options) {
  return std::make_unique<Runtime>(Bundle::open(path, options.max_bytes), options);
}

Runtime::Runtime(Bundle bundle, const OpenOptions& options)
    : impl_(std::make_unique<Impl>(std::move(bundle), options)) {}

Runtime::~Runtime() = default;

const Bundle& Runtime::bundle() const { return impl_->bundle; }
unsigned Runtime::threads() const { return impl_->pool.size(); }
std::uint32_t Runtime::lod_count() const { return impl_->bundle.model().lod_count; }
const char* Runtime::kernels() const { return impl_->evaluator.kernels(); }

nbvh_bundle_info Runtime::info() const {
  const Bundle& b = impl_->bundle;
  const ModelHeader& m = b.model();
  nbvh_bundle_info info{};
  info.format_major = b.format_major();
  info.format_minor = b.format_minor();
  info.node_count = m.node_count;
  info.lod_count = m.lod_count;
  info.levels = m.levels;
  info.features_per_level = m.features_per_level;
  info.log2_table_size = m.log2_table_size;
  info.base_resolution = m.base_resolution;
  info.points_per_segment = m.points_per_segment;
  info.mlp_width = m.mlp_width;
  info.mlp_hidden_layers = m.mlp_hidden_layers;
  info.threads = impl_->pool.size();
  info.fp32_weights = impl_->evaluator.fp32() ? 1 : 0;
  for (int k = 0; k < 3; ++k) {
    info.bounds_min[k] = b.nodes()[0].bmin[k];
    info.bounds_max[k] = b.nodes()[0].bmax[k];
    info.norm_min[k] = m.norm_min[k];
    info.norm_max[k] = m.norm_max[k];
  }
  info.depth_epsilon = m.depth_epsilon;
  info.normal_scale = m.normal_scale;
  info.self_hit_guard = m.self_hit_guard;
  info.file_bytes = b.file_size();
  info.weight_bytes = b.weights_size();
  std::uint64_t owned =
      impl_->evaluator.owned_bytes() + impl_->boxes.size() * sizeof(Box) + impl_->expand.size() * sizeof(Expand);
  for (const ThreadScratch& s : impl_->scratch) owned += s.bytes();
  for (const ThreadScratch& s : impl_->solo) owned += s.bytes();
  info.owned_bytes = owned;
  return info;
}

QueryStats Runtime::closest_hit(const Rays& rays, nbvh_hit* out) { return impl_->trace(rays, false, out, nullptr); }

QueryStats Runtime::occluded(const Rays& rays, std::uint8_t* out) { return impl_->trace(rays, true, nullptr, out); }

void Runtime::segment_query(const float* entry, const float* exit, std::size_t n, const SegmentOutputs& out) {
  impl_->segment_query(entry, exit, n, out);
}

}  // namespace nbvh
