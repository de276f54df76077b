// nbvh_runtime_bench: the C++ timing rows of bench/runtime.py (docs/runtime.md, "Performance").
//
//   nbvh_runtime_bench BUNDLE --rays NAME=DIR [--rays NAME=DIR ...] [--mesh DIR] [--rows ROW,ROW,...]
//                      [--threads 1,2] [--seconds 0.25] [--repeat 3] [--sample-out FILE] [--out FILE]
//
// A rays folder holds raw little-endian float32 arrays: origins.f32 and directions.f32 (N x 3), optionally
// tmin.f32 and tmax.f32 (N). A mesh folder holds positions.f32 (V x 3) and triangles.u32 (T x 3).
//
// Rows (each for every ray set and thread count; repeats interleave the rows, and the best repeat is kept):
//   native            Runtime::closest_hit on the whole batch, a handle with T threads
//   native@ISA        the same with the kernels capped at ISA (portable, avx2, avx512: $NBVH_RUNTIME_ISA)
//   adapter-callback  the bundle as Embree user geometry; T renderer threads each call rtcIntersect1 per ray (one
//                     user-geometry callback per ray), sharing one runtime handle of 1 thread
//   adapter-stream    the same scene through rtcIntersect1M streams of 256 rays per call
//   adapter-batch     the two-pass API nbvh::embree::BatchIntersector (collect, evaluate in blocks, resolve)
//                     on a runtime handle of T threads
//   triangles         Embree on the mesh's triangles, rtcIntersect1 per ray on T threads
// Adapter and triangle rows need the Embree adapter (NBVH_WITH_EMBREE); without it they are skipped.
//
// --sample-out FILE runs the first row of the first ray set for --seconds x repeat under a SIGPROF sampler and
// writes one sampled program counter per line (hex, relative to the executable's load address) for
// bench/runtime.py to symbolise with nm when perf is not available.
#include <dlfcn.h>
#include <signal.h>
#include <sys/time.h>
#include <ucontext.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <iostream>
#include <limits>
#include <memory>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "common/parallel_for.hpp"
#include "nbvh/runtime.hpp"
#ifdef NBVH_BENCH_EMBREE
#include "nbvh/embree_adapter.hpp"
#endif

namespace {

template <class T>
std::vector<T> read_raw(const std::string& path, bool required = true) {
  std::ifstream f(path, std::ios::binary | std::ios::ate);
  if (!f) {
    if (required) throw std::runtime_error("cannot read " + path);
    return {};
  }
  const std::streamsize bytes = f.tellg();
  if (bytes % std::streamsize(sizeof(T))) throw std::runtime_error(path + ": size is not a multiple of the dtype");
  std::vector<T> v(std::size_t(bytes) / sizeof(T));
  f.seekg(0);
  f.read(reinterpret_cast<char*>(v.data()), bytes);
  return v;
}

struct RaySet {
  std::string name;
  std::vector<float> o, d, tmin, tmax;
  std::size_t n = 0;
  nbvh::Rays rays() const {
    nbvh::Rays r;
    r.origins = o.data();
    r.directions = d.data();
    r.tmin = tmin.empty() ? nullptr : tmin.data();
    r.tmax = tmax.empty() ? nullptr : tmax.data();
    r.count = n;
    return r;
  }
  float lo(std::size_t i) const { return tmin.empty() ? 0.f : tmin[i]; }
  float hi(std::size_t i) const { return tmax.empty() ? std::numeric_limits<float>::infinity() : tmax[i]; }
};

RaySet load_rays(const std::string& spec) {
  const auto eq = spec.find('=');
  if (eq == std::string::npos) throw std::runtime_error("--rays wants NAME=DIR");
  RaySet s;
  s.name = spec.substr(0, eq);
  const std::string dir = spec.substr(eq + 1);
  s.o = read_raw<float>(dir + "/origins.f32");
  s.d = read_raw<float>(dir + "/directions.f32");
  s.tmin = read_raw<float>(dir + "/tmin.f32", false);
  s.tmax = read_raw<float>(dir + "/tmax.f32", false);
  s.n = s.o.size() / 3;
  if (s.o.size() != 3 * s.n || s.d.size() != s.o.size() || (!s.tmin.empty() && s.tmin.size() != s.n) ||
      (!s.tmax.empty() && s.tmax.size() != s.n))
    throw std::runtime_error(dir + ": inconsistent array sizes");
  return s;
}

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// One timed configuration: run() traces the whole ray set once and returns the number of hits.
struct Row {
  std::string rays, row;
  unsigned threads = 1;
  std::string kernels;
  std::function<std::size_t()> run;
  double best = std::numeric_limits<double>::infinity();
  std::size_t hits = 0, calls = 0;
  std::uint64_t segments = 0, blocks = 0;
};

// ---- the SIGPROF sampler (--sample-out) ---------------------------------------------------------------------
constexpr std::size_t kMaxSamples = 1 << 20;
std::vector<std::uintptr_t> g_samples;
std::atomic<std::size_t> g_sample_count{0};

void on_sigprof(int, siginfo_t*, void* context) {
  const auto* uc = static_cast<const ucontext_t*>(context);
#if defined(__x86_64__)
  const std::uintptr_t pc = std::uintptr_t(uc->uc_mcontext.gregs[REG_RIP]);
#else
  const std::uintptr_t pc = 0;
  (void)uc;
#endif
  const std::size_t i = g_sample_count.fetch_add(1, std::memory_order_relaxed);
  if (i < g_samples.size()) g_samples[i] = pc;
}

struct Sampler {
  explicit Sampler(int hz) {
    g_samples.assign(kMaxSamples, 0);
    struct sigaction sa{};
    sa.sa_sigaction = on_sigprof;
    sa.sa_flags = SA_SIGINFO | SA_RESTART;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGPROF, &sa, nullptr);
    itimerval t{};
    t.it_interval.tv_usec = 1000000 / hz;
    t.it_value = t.it_interval;
    setitimer(ITIMER_PROF, &t, nullptr);
  }
  ~Sampler() {
    itimerval t{};
    setitimer(ITIMER_PROF, &t, nullptr);
    signal(SIGPROF, SIG_IGN);
  }
};

void write_samples(const std::string& path) {
  Dl_info info{};
  std::uintptr_t base = 0;
  if (dladdr(reinterpret_cast<void*>(&write_samples), &info) && info.dli_fbase)
    base = reinterpret_cast<std::uintptr_t>(info.dli_fbase);
  std::ofstream out(path);
  out << "# nbvh_runtime_bench samples: pc - load base of " << (info.dli_fname ? info.dli_fname : "?") << "\n";
  const std::size_t n = std::min(g_sample_count.load(), g_samples.size());
  for (std::size_t i = 0; i < n; ++i) {
    std::ostringstream s;
    s << std::hex << (g_samples[i] - base);
    out << s.str() << "\n";
  }
}

#ifdef NBVH_BENCH_EMBREE
struct EmbreeScene {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
  std::unique_ptr<nbvh::embree::NeuralGeometry> neural;
  EmbreeScene() = default;
  EmbreeScene(const EmbreeScene&) = delete;
  EmbreeScene& operator=(const EmbreeScene&) = delete;
  ~EmbreeScene() {
    neural.reset();
    if (scene) rtcReleaseScene(scene);
    if (device) rtcReleaseDevice(device);
  }
};

std::unique_ptr<EmbreeScene> neural_scene(std::shared_ptr<nbvh::Runtime> rt) {
  auto s = std::make_unique<EmbreeScene>();
  s->device = rtcNewDevice("threads=1");
  s->scene = rtcNewScene(s->device);
  s->neural = std::make_unique<nbvh::embree::NeuralGeometry>(s->device, std::move(rt));
  s->neural->attach(s->scene);
  rtcCommitScene(s->scene);
  return s;
}

std::unique_ptr<EmbreeScene> triangle_scene(const std::string& dir) {
  const auto pos = read_raw<float>(dir + "/positions.f32");
  const auto tri = read_raw<std::uint32_t>(dir + "/triangles.u32");
  auto s = std::make_unique<EmbreeScene>();
  s->device = rtcNewDevice("threads=1");
  s->scene = rtcNewScene(s->device);
  RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* v = static_cast<float*>(
      rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), pos.size() / 3));
  std::copy(pos.begin(), pos.end(), v);
  auto* idx = static_cast<std::uint32_t*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                                  3 * sizeof(std::uint32_t), tri.size() / 3));
  std::copy(tri.begin(), tri.end(), idx);
  rtcCommitGeometry(g);
  rtcAttachGeometry(s->scene, g);
  rtcReleaseGeometry(g);
  rtcCommitScene(s->scene);
  return s;
}

RTCRayHit make_ray(const RaySet& r, std::size_t i) {
  RTCRayHit rh{};
  rh.ray.org_x = r.o[3 * i], rh.ray.org_y = r.o[3 * i + 1], rh.ray.org_z = r.o[3 * i + 2];
  rh.ray.dir_x = r.d[3 * i], rh.ray.dir_y = r.d[3 * i + 1], rh.ray.dir_z = r.d[3 * i + 2];
  rh.ray.tnear = r.lo(i);
  rh.ray.tfar = r.hi(i);
  rh.ray.mask = 0xffffffffu;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  return rh;
}

// rtcIntersect1 per ray on `threads` renderer threads, in chunks of 64 rays handed out dynamically.
std::size_t trace_each(RTCScene scene, const RaySet& r, unsigned threads, bool albedo) {
  std::atomic<std::size_t> hits{0};
  nbvh::parallel_for(
      r.n, threads,
      [&](std::size_t begin, std::size_t end) {
        std::size_t local = 0;
        for (std::size_t i = begin; i < end; ++i) {
          RTCRayHit rh = make_ray(r, i);
          if (albedo) {
            nbvh::embree::HitAttributes attr;
            nbvh::embree::IntersectContext ctx(&attr);
            rtcIntersect1(scene, ctx.embree(), &rh);
          } else {
            RTCIntersectContext ctx;
            rtcInitIntersectContext(&ctx);
            rtcIntersect1(scene, &ctx, &rh);
          }
          local += rh.hit.geomID != RTC_INVALID_GEOMETRY_ID;
        }
        hits += local;
      },
      64);
  return hits.load();
}

// rtcIntersect1M over streams of 256 rays on `threads` threads.
std::size_t trace_streams(RTCScene scene, const RaySet& r, unsigned threads) {
  constexpr std::size_t kStream = 256;
  std::atomic<std::size_t> hits{0};
  nbvh::parallel_for(
      r.n, threads,
      [&](std::size_t begin, std::size_t end) {
        RTCRayHit rh[kStream];
        const std::size_t n = end - begin;
        for (std::size_t k = 0; k < n; ++k) rh[k] = make_ray(r, begin + k);
        RTCIntersectContext ctx;
        rtcInitIntersectContext(&ctx);
        ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
        rtcIntersect1M(scene, &ctx, rh, unsigned(n), sizeof(RTCRayHit));
        std::size_t local = 0;
        for (std::size_t k = 0; k < n; ++k) local += rh[k].hit.geomID != RTC_INVALID_GEOMETRY_ID;
        hits += local;
      },
      kStream);
  return hits.load();
}
#endif

std::vector<std::string> split(const std::string& s, char sep) {
  std::vector<std::string> out;
  std::stringstream in(s);
  for (std::string item; std::getline(in, item, sep);)
    if (!item.empty()) out.push_back(item);
  return out;
}

std::string quote(const std::string& s) {
  std::string q = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') q += '\\';
    q += c;
  }
  return q + "\"";
}

int run(int argc, char** argv) {
  if (argc < 2) throw std::runtime_error("usage: nbvh_runtime_bench BUNDLE --rays NAME=DIR ... (see the source)");
  const std::string bundle = argv[1];
  std::vector<RaySet> sets;
  std::string mesh, out_path, sample_out;
  std::vector<std::string> rows = {"native"};
  std::vector<unsigned> thread_counts = {1, 2};
  double min_seconds = 0.25;
  int repeat = 3;
  for (int i = 2; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) throw std::runtime_error(a + " needs a value");
      return argv[++i];
    };
    if (a == "--rays") sets.push_back(load_rays(value()));
    else if (a == "--mesh") mesh = value();
    else if (a == "--rows") rows = split(value(), ',');
    else if (a == "--threads") {
      thread_counts.clear();
      for (const auto& t : split(value(), ',')) thread_counts.push_back(unsigned(std::stoul(t)));
    } else if (a == "--seconds") min_seconds = std::stod(value());
    else if (a == "--repeat") repeat = std::stoi(value());
    else if (a == "--out") out_path = value();
    else if (a == "--sample-out") sample_out = value();
    else throw std::runtime_error("unknown option " + a);
  }
  if (sets.empty()) throw std::runtime_error("no --rays given");

  std::vector<Row> table;
  std::vector<std::shared_ptr<nbvh::Runtime>> keep;  // handles outlive the rows
  std::string kernels;
#ifdef NBVH_BENCH_EMBREE
  std::vector<std::unique_ptr<EmbreeScene>> scenes;
#endif
  for (const RaySet& set : sets) {
    for (const std::string& name : rows) {
      for (unsigned t : thread_counts) {
        Row row;
        row.rays = set.name;
        row.row = name;
        row.threads = t;
        const RaySet* r = &set;
        if (name == "native" || name.rfind("native@", 0) == 0) {
          nbvh::OpenOptions opt;
          opt.threads = t;
          // native@ISA: the kernels capped at ISA (portable, avx2, avx512), side by side with the others.
          if (name != "native") setenv("NBVH_RUNTIME_ISA", name.substr(7).c_str(), 1);
          auto rt = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(bundle, opt));
          if (name != "native") unsetenv("NBVH_RUNTIME_ISA");
          row.kernels = rt->kernels();
          if (name == "native") kernels = rt->kernels();
          keep.push_back(rt);
          auto hits = std::make_shared<std::vector<nbvh_hit>>(r->n);
          row.run = [rt, r, hits]() {
            rt->closest_hit(r->rays(), hits->data());
            std::size_t n = 0;
            for (const nbvh_hit& h : *hits) n += h.hit;
            return n;
          };
          const nbvh::QueryStats st = rt->closest_hit(r->rays(), hits->data());
          row.segments = st.segments_evaluated;
          row.blocks = st.blocks_evaluated;
#ifdef NBVH_BENCH_EMBREE
        } else if (name == "adapter-callback" || name == "adapter-stream") {
          nbvh::OpenOptions opt;
          opt.threads = 1;  // the renderer's threads share the handle
          auto rt = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(bundle, opt));
          scenes.push_back(neural_scene(rt));
          RTCScene scene = scenes.back()->scene;
          if (name == "adapter-callback") row.run = [scene, r, t]() { return trace_each(scene, *r, t, true); };
          else row.run = [scene, r, t]() { return trace_streams(scene, *r, t); };
        } else if (name == "adapter-batch") {
          nbvh::OpenOptions opt;
          opt.threads = t;  // pass 2 runs on the runtime's threads, pass 1 on the intersector's
          auto rt = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(bundle, opt));
          scenes.push_back(neural_scene(rt));
          RTCScene scene = scenes.back()->scene;
          auto tracer = std::make_shared<nbvh::embree::BatchIntersector>(t);
          auto rays = std::make_shared<std::vector<RTCRayHit>>(r->n);
          auto attr = std::make_shared<std::vector<nbvh::embree::HitAttributes>>(r->n);
          row.run = [scene, r, tracer, rays, attr]() {
            for (std::size_t i = 0; i < r->n; ++i) (*rays)[i] = make_ray(*r, i);
            tracer->intersect(scene, rays->data(), r->n, attr->data());
            std::size_t n = 0;
            for (const RTCRayHit& h : *rays) n += h.hit.geomID != RTC_INVALID_GEOMETRY_ID;
            return n;
          };
        } else if (name == "triangles") {
          if (mesh.empty()) continue;
          scenes.push_back(triangle_scene(mesh));
          RTCScene scene = scenes.back()->scene;
          row.run = [scene, r, t]() { return trace_each(scene, *r, t, false); };
#endif
        } else {
          std::cerr << "row " << name << " not available in this build: skipped\n";
          continue;
        }
        table.push_back(std::move(row));
      }
    }
  }
  if (!sample_out.empty()) {
    if (table.empty()) throw std::runtime_error("nothing to sample");
    Row& r = table.front();
    r.run();
    {
      Sampler sampler(997);
      const auto t0 = std::chrono::steady_clock::now();
      do r.run();
      while (seconds_since(t0) < min_seconds * repeat);
    }
    write_samples(sample_out);
  }
  for (Row& r : table) r.hits = r.run();  // warm up (and page in the bundle)
  for (int k = 0; k < repeat; ++k) {
    for (Row& r : table) {
      std::size_t calls = 0;
      const auto t0 = std::chrono::steady_clock::now();
      double elapsed;
      do {
        r.hits = r.run();
        ++calls;
        elapsed = seconds_since(t0);
      } while (elapsed < min_seconds);
      r.best = std::min(r.best, elapsed / double(calls));
      r.calls += calls;
    }
  }
  std::ostringstream json;
  json << "{\"bundle\": " << quote(bundle) << ", \"kernels\": " << quote(kernels) << ", \"rows\": [";
  for (std::size_t i = 0; i < table.size(); ++i) {
    const Row& r = table[i];
    std::size_t n = 0;
    for (const RaySet& s : sets)
      if (s.name == r.rays) n = s.n;
    json << (i ? ",\n  " : "\n  ") << "{\"rays\": " << quote(r.rays) << ", \"row\": " << quote(r.row)
         << ", \"kernels\": " << quote(r.kernels) << ", \"threads\": " << r.threads << ", \"count\": " << n
         << ", \"seconds\": " << r.best << ", \"rays_per_s\": " << double(n) / r.best << ", \"hits\": " << r.hits
         << ", \"segments\": " << r.segments << ", \"blocks\": " << r.blocks << "}";
  }
  json << "\n]}\n";
  std::cout << json.str();
  if (!out_path.empty()) std::ofstream(out_path) << json.str();
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const nbvh::Error& e) {
    std::cerr << "nbvh error (" << nbvh::status_name(e.status()) << "): " << e.what() << "\n";
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "error: " << e.what() << "\n";
    return 2;
  }
}
