// nbvh_runtime_parity: compares this runtime with answers of the Python reference runtime
// (nbvh.client.query.NeuralBVH) stored as parity vectors (format: docs/runtime.md, "Parity vectors"), written by
// tests/client/runtime/test_parity_vectors.py.
//
//   nbvh_runtime_parity <folder> [--bench] [--report FILE]
//
// Prints a JSON report on stdout (and into FILE with --report); exits 0 when every case passes, 1 when one
// fails, 2 on a usage or input error.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include "nbvh/runtime.hpp"

namespace {

using Value = nlohmann::json;

std::string quote(const std::string& s) { return nlohmann::json(s).dump(); }

struct Tolerances {
  double hit_agreement = 0.999;  // fraction of rays whose hit/miss agrees
  double t_agreement = 0.999;    // fraction of rays hit by both whose t agrees within t_rel
  double t_rel = 1e-3;           // |dt| <= t_rel * (1 + |t|)
  double normal = 2e-2;          // max |dn| per component where t agrees (fp16 weights, normal_scale 10)
  double albedo = 2e-3;          // max |da| where t agrees
  double segment = 1e-3;         // max |d| of visibility, depth, albedo of segment queries
  double segment_normal = 2e-2;  // max |dn| of segment normals whose raw length is not tiny
  double fp32 = 1e-3;            // fp16-in-mmap vs fp32-copy evaluation
};

std::string read_text(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error("cannot read " + path);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

template <class T>
std::vector<T> read_array(const std::string& folder, const Value& spec, const char* dtype, std::size_t count) {
  if (spec.at("dtype").get<std::string>() != dtype)
    throw std::runtime_error("array " + spec.at("file").get<std::string>() + " has dtype " +
                             spec.at("dtype").get<std::string>() + ", expected " + dtype);
  std::size_t elements = 1;
  for (const Value& d : spec.at("shape")) elements *= d.get<std::size_t>();
  if (elements != count)
    throw std::runtime_error("array " + spec.at("file").get<std::string>() + " has " + std::to_string(elements) +
                             " elements, expected " + std::to_string(count));
  const std::string bytes = read_text(folder + "/" + spec.at("file").get<std::string>());
  if (bytes.size() != count * sizeof(T))
    throw std::runtime_error("array " + spec.at("file").get<std::string>() + " has the wrong size");
  std::vector<T> out(count);
  if (count) std::memcpy(out.data(), bytes.data(), bytes.size());
  return out;
}

struct Metrics {
  std::ostringstream json;
  std::vector<std::string> failures;
  bool first = true;
  void add(const std::string& key, double v) {
    json << (first ? "" : ", ") << quote(key) << ": ";
    if (std::isfinite(v)) json << v;
    else json << "null";
    first = false;
  }
  void add_raw(const std::string& key, const std::string& raw) {
    json << (first ? "" : ", ") << quote(key) << ": " << raw;
    first = false;
  }
  void check(bool ok, const std::string& what) {
    if (!ok) failures.push_back(what);
  }
};

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// A "reader" case: damaged files with the status code the reference reader gave each.
std::string run_reader_case(const std::string& folder, const Value& c, bool& pass) {
  Metrics m;
  m.add_raw("name", quote(c.at("name").get<std::string>()));
  m.add_raw("kind", quote("reader"));
  std::size_t agree = 0, total = 0, accepted = 0;
  std::ostringstream mismatches;
  std::size_t listed = 0;
  for (const Value& f : c.at("files")) {
    const std::string path = folder + "/" + f.at("file").get<std::string>();
    const std::string want = f.at("code").get<std::string>();
    std::string got = "ok", message;
    try {
      nbvh::Bundle::open(path);
    } catch (const nbvh::Error& e) {
      got = nbvh::status_name(e.status());
      message = e.what();
    }
    ++total;
    accepted += got == "ok";
    if (got == want) {
      ++agree;
    } else if (listed++ < 20) {
      mismatches << (listed > 1 ? ", " : "") << "{\"file\": " << quote(f.at("file").get<std::string>())
                 << ", \"reference\": " << quote(want) << ", \"runtime\": " << quote(got)
                 << ", \"message\": " << quote(message) << "}";
    }
  }
  m.add("files", double(total));
  m.add("accepted", double(accepted));
  m.add("code_agreement", total ? double(agree) / double(total) : 1.0);
  m.add_raw("mismatches", "[" + mismatches.str() + "]");
  m.check(agree == total, "status codes differ from the reference reader");
  std::ostringstream fails;
  fails << "[";
  for (std::size_t i = 0; i < m.failures.size(); ++i) fails << (i ? ", " : "") << quote(m.failures[i]);
  fails << "]";
  m.add_raw("failures", fails.str());
  m.add_raw("pass", m.failures.empty() ? "true" : "false");
  pass = pass && m.failures.empty();
  return "{" + m.json.str() + "}";
}

std::string run_case(const std::string& folder, const Value& c, const Tolerances& tol, bool bench, bool& pass) {
  if (c.contains("kind") && c.at("kind").get<std::string>() == "reader") return run_reader_case(folder, c, pass);
  Metrics m;
  const std::string name = c.at("name").get<std::string>();
  m.add_raw("name", quote(name));
  const Value& arrays = c.at("arrays");
  const std::size_t n = std::size_t(c.at("rays").get<double>()), ns = std::size_t(c.at("segments").get<double>());
  const auto origins = read_array<float>(folder, arrays.at("origins"), "float32", 3 * n);
  const auto directions = read_array<float>(folder, arrays.at("directions"), "float32", 3 * n);
  const auto tmin = read_array<float>(folder, arrays.at("tmin"), "float32", n);
  const auto tmax = read_array<float>(folder, arrays.at("tmax"), "float32", n);
  const auto lods = read_array<std::int32_t>(folder, arrays.at("lods"), "int32", n);
  const auto hit = read_array<std::uint8_t>(folder, arrays.at("hit"), "uint8", n);
  const auto t = read_array<float>(folder, arrays.at("t"), "float32", n);
  const auto normal = read_array<float>(folder, arrays.at("normal"), "float32", 3 * n);
  const auto albedo = read_array<float>(folder, arrays.at("albedo"), "float32", 3 * n);
  const auto occluded = read_array<std::uint8_t>(folder, arrays.at("occluded"), "uint8", n);
  const auto seg_entry = read_array<float>(folder, arrays.at("seg_entry"), "float32", 3 * ns);
  const auto seg_exit = read_array<float>(folder, arrays.at("seg_exit"), "float32", 3 * ns);
  const auto seg_vis = read_array<float>(folder, arrays.at("seg_visibility"), "float32", ns);
  const auto seg_depth = read_array<float>(folder, arrays.at("seg_depth"), "float32", ns);
  const auto seg_normal = read_array<float>(folder, arrays.at("seg_normal"), "float32", 3 * ns);
  const auto seg_albedo = read_array<float>(folder, arrays.at("seg_albedo"), "float32", 3 * ns);

  const std::string bundle = folder + "/" + c.at("bundle").get<std::string>();
  nbvh::OpenOptions one, two, fp32;
  one.threads = 1;
  two.threads = 2;
  fp32.threads = 2;
  fp32.fp32_weights = true;
  auto rt1 = nbvh::Runtime::open(bundle, one);
  auto rt2 = nbvh::Runtime::open(bundle, two);
  auto rt32 = nbvh::Runtime::open(bundle, fp32);
  m.add_raw("kernels", quote(rt1->kernels()));
  m.add("rays", double(n));
  m.add("segments", double(ns));
  const nbvh::Rays rays{origins.data(), directions.data(), tmin.data(), tmax.data(), lods.data(), n};

  std::vector<nbvh_hit> h1(n), h2(n), h32(n);
  const nbvh::QueryStats stats = rt1->closest_hit(rays, h1.data());
  rt2->closest_hit(rays, h2.data());
  rt32->closest_hit(rays, h32.data());
  m.add("segments_evaluated", double(stats.segments_evaluated));

  // Closest hit against the reference.
  std::size_t agree = 0, hits_ref = 0, hits_rt = 0, both = 0, t_ok = 0;
  double t_err = 0, t_rel_err = 0, n_err = 0, a_err = 0;
  for (std::size_t i = 0; i < n; ++i) {
    hits_ref += hit[i];
    hits_rt += h1[i].hit;
    agree += (hit[i] != 0) == (h1[i].hit != 0);
    if (!hit[i] && !h1[i].hit) {
      if (!std::isinf(h1[i].t)) m.failures.push_back("a miss has a finite t");
      continue;
    }
    if (!(hit[i] && h1[i].hit)) continue;
    ++both;
    const double dt = std::fabs(double(h1[i].t) - double(t[i]));
    t_err = std::max(t_err, dt);
    t_rel_err = std::max(t_rel_err, dt / (1 + std::fabs(double(t[i]))));
    if (dt > tol.t_rel * (1 + std::fabs(double(t[i])))) continue;
    ++t_ok;
    for (int k = 0; k < 3; ++k) {
      n_err = std::max(n_err, double(std::fabs(h1[i].normal[k] - normal[3 * i + k])));
      a_err = std::max(a_err, double(std::fabs(h1[i].albedo[k] - albedo[3 * i + k])));
    }
  }
  const double hit_agreement = n ? double(agree) / double(n) : 1.0;
  const double t_agreement = both ? double(t_ok) / double(both) : 1.0;
  m.add("hits_reference", double(hits_ref));
  m.add("hits_runtime", double(hits_rt));
  m.add("hit_agreement", hit_agreement);
  m.add("t_agreement", t_agreement);
  m.add("t_max_abs_error", t_err);
  m.add("t_max_rel_error", t_rel_err);
  m.add("normal_max_error", n_err);
  m.add("albedo_max_error", a_err);
  m.check(hit_agreement >= tol.hit_agreement, "hit agreement below tolerance");
  m.check(t_agreement >= tol.t_agreement, "t agreement below tolerance");
  m.check(n_err <= tol.normal, "normal error above tolerance");
  m.check(a_err <= tol.albedo, "albedo error above tolerance");
  m.check(hits_ref > n / 20, "the reference hits almost nothing: the vectors test too little");

  // Any hit.
  std::vector<std::uint8_t> occ(n);
  rt2->occluded(rays, occ.data());
  std::size_t occ_agree = 0, occ_self = 0;
  for (std::size_t i = 0; i < n; ++i) {
    occ_agree += (occ[i] != 0) == (occluded[i] != 0);
    occ_self += occ[i] == h1[i].hit;
  }
  m.add("occluded_agreement", n ? double(occ_agree) / double(n) : 1.0);
  m.check(!n || double(occ_agree) / double(n) >= tol.hit_agreement, "occlusion agreement below tolerance");
  m.check(occ_self == n, "occluded() differs from closest_hit().hit");

  // Threads and fp32 weights.
  const bool threads_identical = std::memcmp(h1.data(), h2.data(), n * sizeof(nbvh_hit)) == 0;
  m.add_raw("threads_identical", threads_identical ? "true" : "false");
  m.check(threads_identical, "1 and 2 threads differ");
  std::size_t fp32_hit_diff = 0;
  double fp32_t = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (h1[i].hit != h32[i].hit) ++fp32_hit_diff;
    else if (h1[i].hit) fp32_t = std::max(fp32_t, double(std::fabs(h1[i].t - h32[i].t)));
  }
  m.add("fp32_hit_differences", double(fp32_hit_diff));
  m.add("fp32_t_max_difference", fp32_t);
  m.check(fp32_hit_diff <= n / 1000 && fp32_t <= tol.fp32 * 10, "fp32 weights differ from fp16");

  // Segment queries.
  std::vector<float> sv(ns), sd(ns), sn(3 * ns), sa(3 * ns), sv32(ns);
  rt2->segment_query(seg_entry.data(), seg_exit.data(), ns, {sv.data(), sd.data(), sn.data(), sa.data()});
  rt32->segment_query(seg_entry.data(), seg_exit.data(), ns, {sv32.data(), nullptr, nullptr, nullptr});
  double ev = 0, ed = 0, en = 0, ea = 0, e32 = 0;
  for (std::size_t i = 0; i < ns; ++i) {
    ev = std::max(ev, double(std::fabs(sv[i] - seg_vis[i])));
    ed = std::max(ed, double(std::fabs(sd[i] - seg_depth[i])));
    e32 = std::max(e32, double(std::fabs(sv[i] - sv32[i])));
    for (int k = 0; k < 3; ++k) {
      ea = std::max(ea, double(std::fabs(sa[3 * i + k] - seg_albedo[3 * i + k])));
      en = std::max(en, double(std::fabs(sn[3 * i + k] - seg_normal[3 * i + k])));
    }
  }
  m.add("segment_visibility_max_error", ev);
  m.add("segment_depth_max_error", ed);
  m.add("segment_normal_max_error", en);
  m.add("segment_albedo_max_error", ea);
  m.add("segment_fp32_max_difference", e32);
  m.check(ev <= tol.segment && ed <= tol.segment && ea <= tol.segment, "segment outputs differ");
  m.check(en <= tol.segment_normal, "segment normals differ");
  m.check(e32 <= tol.fp32, "segment fp32 differs");

  if (bench) {
    // Closest-hit throughput; the batch is repeated until about half a second has passed.
    for (auto* rt : {rt1.get(), rt2.get()}) {
      std::vector<nbvh_hit> out(n);
      rt->closest_hit(rays, out.data());  // warm up
      std::size_t traced = 0;
      const auto t0 = std::chrono::steady_clock::now();
      do {
        rt->closest_hit(rays, out.data());
        traced += n;
      } while (seconds_since(t0) < 0.5);
      m.add("rays_per_second_" + std::to_string(rt->threads()) + "_threads", double(traced) / seconds_since(t0));
    }
  }

  std::ostringstream fails;
  fails << "[";
  for (std::size_t i = 0; i < m.failures.size(); ++i) fails << (i ? ", " : "") << quote(m.failures[i]);
  fails << "]";
  m.add_raw("failures", fails.str());
  m.add_raw("pass", m.failures.empty() ? "true" : "false");
  pass = pass && m.failures.empty();
  return "{" + m.json.str() + "}";
}

}  // namespace

int main(int argc, char** argv) {
  std::string folder, report;
  bool bench = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--bench") {
      bench = true;
    } else if (a == "--report" && i + 1 < argc) {
      report = argv[++i];
    } else if (a == "-h" || a == "--help") {
      std::cout << "usage: nbvh_runtime_parity <folder> [--bench] [--report FILE]\n";
      return 0;
    } else if (folder.empty()) {
      folder = a;
    } else {
      std::cerr << "unexpected argument " << a << "\n";
      return 2;
    }
  }
  if (folder.empty()) {
    std::cerr << "usage: nbvh_runtime_parity <folder> [--bench] [--report FILE]\n";
    return 2;
  }
  try {
    const Value index = nlohmann::json::parse(read_text(folder + "/index.json"));
    if (index.at("format").get<std::string>() != "nbvh-runtime-parity" || index.at("version").get<double>() != 1)
      throw std::runtime_error("index.json: not an nbvh-runtime-parity version 1 index");
    Tolerances tol;
    bool pass = true;
    std::ostringstream out;
    out << "{\"cases\": [";
    for (std::size_t i = 0; i < index.at("cases").size(); ++i)
      out << (i ? ",\n  " : "\n  ") << run_case(folder, index.at("cases")[i], tol, bench, pass);
    out << "\n], \"pass\": " << (pass ? "true" : "false") << "}\n";
    std::cout << out.str();
    if (!report.empty()) std::ofstream(report) << out.str();
    return pass ? 0 : 1;
  } catch (const nbvh::Error& e) {
    std::cerr << "nbvh error (" << nbvh::status_name(e.status()) << "): " << e.what() << "\n";
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "error: " << e.what() << "\n";
    return 2;
  }
}
