// nbvh.worker.bvh._sah: parallel binned-SAH BVH builder over triangles.
//
// Build outline
//   1. One PrimRef per triangle: its float32 vertex AABB (exact min/max of the three vertices) and index.
//   2. Top-down split of contiguous PrimRef ranges. Per node with more than max_leaf triangles:
//        * all centroids coincide            -> split by index halves (the range's current order);
//        * n <= kSweepMax                    -> exact sweep SAH over every sorted position, all 3 axes;
//        * otherwise                         -> binned SAH (bins over the centroid bounds, all 3 axes);
//          if no binned plane beats the leaf cost (the node must be split anyway) the object median on
//          the longest centroid axis is evaluated too and the cheaper of the two is taken.
//      Nodes with n <= max_leaf become leaves. Every split has both sides non-empty, so leaves never
//      exceed max_leaf.
//   3. Parallelism: the top of the tree is split into "chunks" by a small task pool; each chunk that is
//      small enough (or deep enough) builds its whole subtree into its own node vector, iteratively.
//      The split of a range is a pure function of the range's contents and order, so the tree does not
//      depend on which thread built which part or how it was chunked: the output is bit-identical for
//      every thread count.
//   4. Assembly: chunks are concatenated in depth-first pre-order (root 0, left child = index + 1) into
//      structure-of-arrays outputs, handed to numpy without copying.
//
// The GIL is released for steps 1-4.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <exception>
#include <functional>
#include <limits>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "common/parallel_for.hpp"

namespace py = pybind11;

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr int kSweepMax = 16;              // nodes this small get an exact sweep instead of binning
constexpr int64_t kMinChunk = 4096;        // never hand a task pool chunk smaller than this to a thread
constexpr int kMaxChunkDepth = 40;         // chunk tree depth cap (bounds recursion in the assembly)
constexpr double kTraversalCost = 1.0;     // SAH: cost of visiting an inner node
constexpr double kIntersectionCost = 1.0;  // SAH: cost per triangle in a leaf

struct PrimRef {
  float bmin[3];
  float bmax[3];
  int32_t idx;
};

// Centroid of the triangle's box. Written as a sum of halves so it cannot overflow for finite inputs.
inline float centroid(const PrimRef& p, int a) { return p.bmin[a] * 0.5f + p.bmax[a] * 0.5f; }

struct AABB {
  float mn[3] = {kInf, kInf, kInf};
  float mx[3] = {-kInf, -kInf, -kInf};

  void grow(const float* lo, const float* hi) {
    for (int a = 0; a < 3; ++a) {
      mn[a] = std::min(mn[a], lo[a]);
      mx[a] = std::max(mx[a], hi[a]);
    }
  }
  void grow(const AABB& b) { grow(b.mn, b.mx); }
  void grow_point(float x, int a) {
    mn[a] = std::min(mn[a], x);
    mx[a] = std::max(mx[a], x);
  }
  // Half the surface area, in double so that huge boxes do not overflow. Empty boxes have area 0.
  double half_area() const {
    if (!(mx[0] >= mn[0])) return 0.0;
    const double dx = double(mx[0]) - double(mn[0]);
    const double dy = double(mx[1]) - double(mn[1]);
    const double dz = double(mx[2]) - double(mn[2]);
    return dx * dy + dy * dz + dz * dx;
  }
};

struct Node {
  float bmin[3];
  float bmax[3];
  int32_t left = -1;  // child indices, local to the node vector being built; -1 for leaves
  int32_t right = -1;
  int32_t first = 0;  // start of the node's range in the global PrimRef array
  int32_t count = 0;  // triangles under the node
  int32_t depth = 0;
};

struct Bin {
  AABB box;
  int32_t count = 0;
};

struct Params {
  int max_leaf;
  int bins;
};

// Per-task scratch memory, reused across nodes (no allocation per node).
struct Scratch {
  std::vector<Bin> bins;             // 3 * B
  std::vector<double> right_area;    // B (binned) or n (sweep)
  std::vector<int32_t> right_count;  // B
  std::vector<PrimRef> tmp;          // kSweepMax
  explicit Scratch(int B)
      : bins(3 * size_t(B)), right_area(std::max(B, kSweepMax) + 1), right_count(B + 1), tmp(kSweepMax) {}
};

void compute_bounds(const PrimRef* r, int32_t n, AABB& box, AABB& cbox) {
  AABB b, c;
  for (int32_t i = 0; i < n; ++i) {
    b.grow(r[i].bmin, r[i].bmax);
    for (int a = 0; a < 3; ++a) c.grow_point(centroid(r[i], a), a);
  }
  box = b;
  cbox = c;
}

// Strict total order on (centroid along axis, triangle index): makes sorts and selections unique.
struct AxisLess {
  int a;
  bool operator()(const PrimRef& p, const PrimRef& q) const {
    const float cp = centroid(p, a), cq = centroid(q, a);
    return cp < cq || (cp == cq && p.idx < q.idx);
  }
};

inline int bin_of(float c, float cmin, float k, int B) {
  const float t = (c - cmin) * k;  // >= 0 since c >= cmin
  if (!(t < float(B - 1))) return B - 1;
  return int(t);
}

void insertion_sort(PrimRef* r, int32_t n, int a) {
  AxisLess less{a};
  for (int32_t i = 1; i < n; ++i) {
    PrimRef v = r[i];
    int32_t j = i - 1;
    while (j >= 0 && less(v, r[j])) {
      r[j + 1] = r[j];
      --j;
    }
    r[j + 1] = v;
  }
}

// Exact SAH sweep for small nodes: every split position of the centroid-sorted order on each axis.
int32_t sweep_split(PrimRef* r, int32_t n, const AABB& cbox, Scratch& s) {
  double best = std::numeric_limits<double>::infinity();
  int best_axis = -1;
  int32_t best_pos = -1;
  PrimRef* tmp = s.tmp.data();
  double* right_area = s.right_area.data();
  for (int a = 0; a < 3; ++a) {
    if (!(cbox.mx[a] > cbox.mn[a])) continue;
    std::copy(r, r + n, tmp);
    insertion_sort(tmp, n, a);
    AABB acc;
    for (int32_t i = n - 1; i >= 1; --i) {
      acc.grow(tmp[i].bmin, tmp[i].bmax);
      right_area[i] = acc.half_area();
    }
    AABB left;
    for (int32_t i = 1; i < n; ++i) {
      left.grow(tmp[i - 1].bmin, tmp[i - 1].bmax);
      const double cost = left.half_area() * double(i) + right_area[i] * double(n - i);
      if (cost < best) {
        best = cost;
        best_axis = a;
        best_pos = i;
      }
    }
  }
  if (best_axis < 0) return n / 2;  // unreachable: the caller checked that some centroid extent is > 0
  insertion_sort(r, n, best_axis);
  return best_pos;
}

// Binned SAH; returns the size of the left part (0 < result < n) after partitioning r in place.
int32_t binned_split(PrimRef* r, int32_t n, const AABB& box, const AABB& cbox, const Params& p, Scratch& s) {
  const int B = p.bins;
  bool valid[3];
  float k[3];
  for (int a = 0; a < 3; ++a) {
    const double extent = double(cbox.mx[a]) - double(cbox.mn[a]);
    valid[a] = extent > 0.0;
    k[a] = valid[a] ? float(std::min(double(B) / extent, double(std::numeric_limits<float>::max()))) : 0.0f;
  }
  Bin* bins = s.bins.data();
  std::fill(s.bins.begin(), s.bins.end(), Bin{});
  for (int32_t i = 0; i < n; ++i) {
    const PrimRef& pr = r[i];
    for (int a = 0; a < 3; ++a) {
      if (!valid[a]) continue;
      Bin& b = bins[a * B + bin_of(centroid(pr, a), cbox.mn[a], k[a], B)];
      b.box.grow(pr.bmin, pr.bmax);
      ++b.count;
    }
  }
  double best = std::numeric_limits<double>::infinity();
  int best_axis = -1, best_plane = -1;
  double* right_area = s.right_area.data();
  int32_t* right_count = s.right_count.data();
  for (int a = 0; a < 3; ++a) {
    if (!valid[a]) continue;
    const Bin* ab = bins + a * B;
    AABB acc;
    int32_t cnt = 0;
    for (int i = B - 1; i >= 1; --i) {  // plane i separates bins [0, i) from [i, B)
      acc.grow(ab[i].box);
      cnt += ab[i].count;
      right_area[i] = acc.half_area();
      right_count[i] = cnt;
    }
    AABB left;
    int32_t lcnt = 0;
    for (int i = 1; i < B; ++i) {
      left.grow(ab[i - 1].box);
      lcnt += ab[i - 1].count;
      if (lcnt == 0 || right_count[i] == 0) continue;
      const double cost = left.half_area() * double(lcnt) + right_area[i] * double(right_count[i]);
      if (cost < best) {
        best = cost;
        best_axis = a;
        best_plane = i;
      }
    }
  }
  const double node_area = box.half_area();
  const double leaf_cost = kIntersectionCost * double(n) * node_area;
  const bool use_binned = best_axis >= 0 && kTraversalCost * node_area + kIntersectionCost * best < leaf_cost;
  if (!use_binned) {
    // Forced split (the node exceeds max_leaf): consider the object median on the longest centroid axis.
    int axis = 0;
    double ext = -1.0;
    for (int a = 0; a < 3; ++a) {
      const double e = double(cbox.mx[a]) - double(cbox.mn[a]);
      if (e > ext) {
        ext = e;
        axis = a;
      }
    }
    const int32_t mid = n / 2;
    std::nth_element(r, r + mid, r + n, AxisLess{axis});
    AABB l, rr;
    for (int32_t i = 0; i < mid; ++i) l.grow(r[i].bmin, r[i].bmax);
    for (int32_t i = mid; i < n; ++i) rr.grow(r[i].bmin, r[i].bmax);
    const double median_cost = l.half_area() * double(mid) + rr.half_area() * double(n - mid);
    if (best_axis < 0 || median_cost < best) return mid;
  }
  const int a = best_axis;
  const float cmin = cbox.mn[a], ka = k[a];
  PrimRef* m =
      std::partition(r, r + n, [&](const PrimRef& pr) { return bin_of(centroid(pr, a), cmin, ka, B) < best_plane; });
  const int32_t nl = int32_t(m - r);
  if (nl <= 0 || nl >= n) return n / 2;  // defensive; bin_of is deterministic so this cannot happen
  return nl;
}

// Split r[0, n) (n > max_leaf >= 1) in place; returns the left size, 0 < result < n.
int32_t split_node(PrimRef* r, int32_t n, const AABB& box, const AABB& cbox, const Params& p, Scratch& s) {
  if (!(cbox.mx[0] > cbox.mn[0]) && !(cbox.mx[1] > cbox.mn[1]) && !(cbox.mx[2] > cbox.mn[2]))
    return n / 2;  // all centroids coincide: index halves
  if (n <= kSweepMax) return sweep_split(r, n, cbox, s);
  return binned_split(r, n, box, cbox, p, s);
}

void set_box(Node& node, const AABB& box) {
  for (int a = 0; a < 3; ++a) {
    node.bmin[a] = box.mn[a];
    node.bmax[a] = box.mx[a];
  }
}

// Builds the whole subtree over refs[begin, end) into out (pre-order, local indices, root = 0), iteratively.
void build_subtree(PrimRef* refs, int32_t begin, int32_t end, int32_t depth, const Params& p, Scratch& s,
                   std::vector<Node>& out) {
  struct Item {
    int32_t begin, end, depth, parent;
    bool is_right;
  };
  std::vector<Item> stack;
  stack.push_back({begin, end, depth, -1, false});
  out.reserve(size_t(std::max<int64_t>(1, 2 * int64_t(end - begin) / std::max(1, p.max_leaf))));
  while (!stack.empty()) {
    const Item it = stack.back();
    stack.pop_back();
    const int32_t idx = int32_t(out.size());
    out.emplace_back();
    if (it.parent >= 0) (it.is_right ? out[it.parent].right : out[it.parent].left) = idx;
    const int32_t n = it.end - it.begin;
    PrimRef* r = refs + it.begin;
    AABB box, cbox;
    compute_bounds(r, n, box, cbox);
    Node& node = out.back();
    set_box(node, box);
    node.first = it.begin;
    node.count = n;
    node.depth = it.depth;
    if (n <= p.max_leaf) continue;
    const int32_t nl = split_node(r, n, box, cbox, p, s);
    stack.push_back({it.begin + nl, it.end, it.depth + 1, idx, true});
    stack.push_back({it.begin, it.begin + nl, it.depth + 1, idx, false});
  }
}

// A piece of the top of the tree: either one inner node with two child chunks, or a whole subtree.
struct Chunk {
  bool inner = false;
  Node node;  // valid when inner
  std::unique_ptr<Chunk> left, right;
  std::vector<Node> sub;  // valid when !inner
  int64_t size = 0;       // nodes in this chunk's subtree
  int64_t offset = 0;     // index of this chunk's root in the final arrays
};

class TaskPool {
 public:
  void push(std::function<void()> task) {
    std::lock_guard<std::mutex> lk(m_);
    q_.push_back(std::move(task));
    ++pending_;
    cv_.notify_one();
  }

  // Runs tasks until every pushed task (including those pushed by tasks) has finished.
  void work() {
    for (;;) {
      std::function<void()> task;
      {
        std::unique_lock<std::mutex> lk(m_);
        cv_.wait(lk, [&] { return !q_.empty() || pending_ == 0; });
        if (q_.empty()) return;
        task = std::move(q_.front());
        q_.pop_front();
      }
      try {
        task();
      } catch (...) {
        std::lock_guard<std::mutex> lk(m_);
        if (!error_) error_ = std::current_exception();
      }
      std::lock_guard<std::mutex> lk(m_);
      if (--pending_ == 0) cv_.notify_all();
    }
  }

  void rethrow() {
    if (error_) std::rethrow_exception(error_);
  }

 private:
  std::mutex m_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> q_;
  int64_t pending_ = 0;
  std::exception_ptr error_;
};

struct Builder {
  PrimRef* refs;
  Params p;
  int64_t grain;  // ranges at least this large may be split across tasks
  TaskPool pool;

  // Builds the chunk for refs[begin, end); big children become tasks, the right child continues inline.
  void run(Chunk* c, int32_t begin, int32_t end, int32_t depth) {
    Scratch s(p.bins);
    for (;;) {
      const int32_t n = end - begin;
      if (n <= p.max_leaf || int64_t(n) < grain || depth >= kMaxChunkDepth) {
        build_subtree(refs, begin, end, depth, p, s, c->sub);
        return;
      }
      PrimRef* r = refs + begin;
      AABB box, cbox;
      compute_bounds(r, n, box, cbox);
      c->inner = true;
      set_box(c->node, box);
      c->node.first = begin;
      c->node.count = n;
      c->node.depth = depth;
      const int32_t nl = split_node(r, n, box, cbox, p, s);
      c->left = std::make_unique<Chunk>();
      c->right = std::make_unique<Chunk>();
      Chunk* lc = c->left.get();
      const int32_t mid = begin + nl;
      if (int64_t(nl) >= grain) {
        pool.push([this, lc, begin, mid, depth] { run(lc, begin, mid, depth + 1); });
      } else {
        build_subtree(refs, begin, mid, depth + 1, p, s, lc->sub);
      }
      c = c->right.get();
      begin = mid;
      ++depth;
    }
  }
};

int64_t compute_sizes(Chunk* c) {
  c->size = c->inner ? 1 + compute_sizes(c->left.get()) + compute_sizes(c->right.get()) : int64_t(c->sub.size());
  return c->size;
}

struct Output {
  std::vector<float> bmin, bmax;
  std::vector<int32_t> left, right, first, count, depth, parent, tri_order;
};

void write_node(Output& o, int64_t i, const Node& n, int32_t l, int32_t r) {
  for (int a = 0; a < 3; ++a) {
    o.bmin[3 * i + a] = n.bmin[a];
    o.bmax[3 * i + a] = n.bmax[a];
  }
  o.left[i] = l;
  o.right[i] = r;
  o.first[i] = n.first;
  o.count[i] = n.count;
  o.depth[i] = n.depth;
  if (l >= 0) o.parent[l] = int32_t(i);
  if (r >= 0) o.parent[r] = int32_t(i);
}

// Assigns offsets, writes inner chunk nodes and collects the subtree chunks.
void place_chunks(Chunk* c, int64_t offset, Output& o, std::vector<Chunk*>& leaves) {
  c->offset = offset;
  if (!c->inner) {
    leaves.push_back(c);
    return;
  }
  place_chunks(c->left.get(), offset + 1, o, leaves);
  place_chunks(c->right.get(), offset + 1 + c->left->size, o, leaves);
  write_node(o, offset, c->node, int32_t(c->left->offset), int32_t(c->right->offset));
}

void copy_subtree(const Chunk* c, Output& o) {
  const int32_t off = int32_t(c->offset);
  for (size_t j = 0; j < c->sub.size(); ++j) {
    const Node& n = c->sub[j];
    write_node(o, off + int64_t(j), n, n.left >= 0 ? n.left + off : -1, n.right >= 0 ? n.right + off : -1);
  }
}

Output build(const float* pos, int64_t V, const int32_t* tris, int64_t T, int max_leaf, int bins, int threads) {
  if (T <= 0) throw std::invalid_argument("no triangles");
  if (T > (int64_t(1) << 30)) throw std::invalid_argument("too many triangles (at most 2^30)");
  if (max_leaf < 1) throw std::invalid_argument("max_leaf_triangles must be >= 1");
  if (bins < 2 || bins > 1024) throw std::invalid_argument("bins must be in [2, 1024]");
  if (threads <= 0) threads = int(nbvh::hardware_threads());
  threads = std::min(threads, 1024);

  // 1. Primitive references (parallel; index range checked here too).
  std::vector<PrimRef> refs(static_cast<size_t>(T));
  std::atomic<int64_t> bad_tri{-1};
  const int blocks = int(std::min<int64_t>(threads, std::max<int64_t>(1, T / 65536)));
  nbvh::parallel_for(size_t(T), blocks, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      PrimRef& pr = refs[size_t(t)];
      pr.idx = int32_t(t);
      for (int a = 0; a < 3; ++a) {
        pr.bmin[a] = kInf;
        pr.bmax[a] = -kInf;
      }
      for (int v = 0; v < 3; ++v) {
        const int64_t vi = tris[3 * t + v];
        if (vi < 0 || vi >= V) {
          int64_t expected = -1;
          bad_tri.compare_exchange_strong(expected, t);
          break;
        }
        for (int a = 0; a < 3; ++a) {
          const float x = pos[3 * vi + a];
          pr.bmin[a] = std::min(pr.bmin[a], x);
          pr.bmax[a] = std::max(pr.bmax[a], x);
        }
      }
    }
  });
  if (bad_tri.load() >= 0)
    throw std::invalid_argument("triangle " + std::to_string(bad_tri.load()) + " has a vertex index outside [0, " +
                                std::to_string(V) + ")");

  // 2./3. Top-down build through the task pool.
  const int64_t grain = threads <= 1 ? T + 1 : std::max<int64_t>(kMinChunk, T / (int64_t(threads) * 16));
  Builder b{refs.data(), Params{max_leaf, bins}, grain, {}};
  Chunk root;
  b.pool.push([&b, &root, T] { b.run(&root, 0, int32_t(T), 0); });
  // Every thread works the task pool until all tasks (and the tasks they push) are done.
  nbvh::parallel_for(size_t(threads), threads, [&b](size_t, size_t) { b.pool.work(); });
  b.pool.rethrow();

  // 4. Assembly in depth-first pre-order.
  const int64_t N = compute_sizes(&root);
  Output o;
  o.bmin.resize(size_t(3 * N));
  o.bmax.resize(size_t(3 * N));
  o.left.resize(size_t(N));
  o.right.resize(size_t(N));
  o.first.resize(size_t(N));
  o.count.resize(size_t(N));
  o.depth.resize(size_t(N));
  o.parent.resize(size_t(N));
  o.tri_order.resize(size_t(T));
  std::vector<Chunk*> leaves;
  place_chunks(&root, 0, o, leaves);
  o.parent[0] = -1;
  nbvh::parallel_for(leaves.size(), threads, [&](size_t begin, size_t end) {
    for (size_t i = begin; i < end; ++i) copy_subtree(leaves[i], o);
  });
  nbvh::parallel_for(size_t(T), threads, [&](size_t begin, size_t end) {
    for (size_t t = begin; t < end; ++t) o.tri_order[t] = refs[t].idx;
  });
  return o;
}

// Hands a vector to numpy without copying; the capsule owns it.
template <class T>
py::array_t<T> to_numpy(std::vector<T>&& v, std::vector<py::ssize_t> shape) {
  auto holder = std::make_unique<std::vector<T>>(std::move(v));
  T* data = holder->data();
  py::capsule owner(holder.get(), [](void* p) { std::unique_ptr<std::vector<T>>(static_cast<std::vector<T>*>(p)); });
  holder.release();  // now owned by the capsule
  return py::array_t<T>(shape, data, owner);
}

py::dict build_py(py::array_t<float, py::array::c_style | py::array::forcecast> positions,
                  py::array_t<int32_t, py::array::c_style | py::array::forcecast> triangles, int max_leaf, int bins,
                  int threads) {
  if (positions.ndim() != 2 || positions.shape(1) != 3) throw std::invalid_argument("positions must have shape (V, 3)");
  if (triangles.ndim() != 2 || triangles.shape(1) != 3) throw std::invalid_argument("triangles must have shape (T, 3)");
  const float* pos = positions.data();
  const int32_t* tris = triangles.data();
  const int64_t V = positions.shape(0), T = triangles.shape(0);
  Output o;
  {
    py::gil_scoped_release release;
    o = build(pos, V, tris, T, max_leaf, bins, threads);
  }
  const py::ssize_t N = py::ssize_t(o.left.size());
  py::dict d;
  d["bounds_min"] = to_numpy(std::move(o.bmin), {N, 3});
  d["bounds_max"] = to_numpy(std::move(o.bmax), {N, 3});
  d["left"] = to_numpy(std::move(o.left), {N});
  d["right"] = to_numpy(std::move(o.right), {N});
  d["first"] = to_numpy(std::move(o.first), {N});
  d["count"] = to_numpy(std::move(o.count), {N});
  d["depth"] = to_numpy(std::move(o.depth), {N});
  d["parent"] = to_numpy(std::move(o.parent), {N});
  d["tri_order"] = to_numpy(std::move(o.tri_order), {py::ssize_t(T)});
  return d;
}

}  // namespace

PYBIND11_MODULE(_sah, m) {
  m.doc() = "Parallel binned-SAH BVH builder over triangles (see nbvh.worker.bvh.build_bvh).";
  m.def("build", &build_py, py::arg("positions"), py::arg("triangles"), py::arg("max_leaf_triangles") = 2,
        py::arg("bins") = 32, py::arg("threads") = 0,
        "Build a binary SAH BVH. Returns a dict of numpy arrays (depth-first pre-order, root 0). "
        "Releases the GIL while building.");
  m.def(
      "hardware_threads", [] { return int(nbvh::hardware_threads()); },
      "std::thread::hardware_concurrency(), at least 1.");
}
