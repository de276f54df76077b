// nbvh-trace: a small path tracer over Embree 3 that mixes .nbvh bundles, OBJ triangle meshes and scene packages
// (their bundles and their kept GLB meshes).
//
//   nbvh-trace scene.json out            -> out.png (8-bit sRGB) and out.exr (linear float RGB, OpenEXR)
//   options: --width W --height H --spp N --bounces B --seed S --threads T --neural-tnear K --batch 0|1
//   (--batch 1, the default: each row's paths bounce by bounce through nbvh::embree::BatchIntersector, one runtime
//   query per bundle per bounce; --batch 0: rtcIntersect1 per ray, a network query inside each callback)
//
// Scene (JSON, paths relative to the scene file; see docs/runtime.md "Embree adapter and nbvh-trace"):
//   {"image": {"width": 320, "height": 240, "spp": 16, "bounces": 3, "seed": 1},
//    "camera": {"position": [x,y,z], "look_at": [x,y,z], "up": [0,1,0], "fov_deg": 40},  // optional: auto-framed
//    "environment": [r,g,b], "ray_epsilon": 1e-4,  // bounce-origin offset, fraction of the scene radius
//    "neural_tnear": 3,  // bounces off a bundle ignore hits closer than K x its held-out depth error
//    "objects": [{"bundle": "a.nbvh", "transform": [16 floats, row-major], "lod": -1},
//                {"scene_package": "pkg/", "transform": [...]},  // nbvh_scene_open; instances as Embree instances
//                {"obj": "m.obj", "transform": [...], "albedo": [r,g,b]}]}
// Diffuse (Lambertian) surfaces only, lit by the constant environment; fixed seed, so renders are reproducible.
#include <OpenEXR/ImfChannelList.h>
#include <OpenEXR/ImfFrameBuffer.h>
#include <OpenEXR/ImfHeader.h>
#include <OpenEXR/ImfOutputFile.h>
#include <embree3/rtcore.h>
#include <tiny_obj_loader.h>
// GLB geometry and factors only: a kept mesh's texture would need a texture lookup this tracer does not do.
#define TINYGLTF_IMPLEMENTATION
#define TINYGLTF_NO_STB_IMAGE
#define TINYGLTF_NO_STB_IMAGE_WRITE
#define TINYGLTF_NO_EXTERNAL_IMAGE
#include <tiny_gltf.h>
#define STB_IMAGE_WRITE_IMPLEMENTATION
#include <stb/stb_image_write.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>
#include <vector>

#include "common/parallel_for.hpp"
#include "nbvh/embree_adapter.hpp"
#include "nbvh/scene.hpp"

namespace {

using json = nlohmann::json;
using Vec = std::array<float, 3>;
using Mat = std::array<float, 16>;

Vec add(Vec a, Vec b) { return {a[0] + b[0], a[1] + b[1], a[2] + b[2]}; }
Vec sub(Vec a, Vec b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
Vec mul(Vec a, float s) { return {a[0] * s, a[1] * s, a[2] * s}; }
Vec mul(Vec a, Vec b) { return {a[0] * b[0], a[1] * b[1], a[2] * b[2]}; }
float dot(Vec a, Vec b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
Vec cross(Vec a, Vec b) { return {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]}; }
Vec normalize(Vec a) {
  const float l = std::sqrt(dot(a, a));
  return l > 0 ? mul(a, 1.f / l) : a;
}

Vec vec3(const json& j, Vec fallback) {
  if (j.is_null()) return fallback;
  if (!j.is_array() || j.size() != 3) throw std::runtime_error("expected a 3-vector: " + j.dump());
  return {j[0].get<float>(), j[1].get<float>(), j[2].get<float>()};
}
Mat mat4(const json& j) {
  Mat m{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  if (j.is_null()) return m;
  if (!j.is_array() || j.size() != 16) throw std::runtime_error("transform must be 16 numbers (row-major 4x4)");
  for (int i = 0; i < 16; ++i) m[i] = j[i].get<float>();
  return m;
}

// PCG32 (O'Neill), one stream per pixel sample: renders do not depend on the thread count.
struct Rng {
  std::uint64_t state;
  Rng(std::uint64_t seed, std::uint64_t pixel, std::uint64_t sample) {
    std::uint64_t z = seed * 0x9E3779B97F4A7C15ull ^ (pixel * 0xBF58476D1CE4E5B9ull) ^ (sample * 0x94D049BB133111EBull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    state = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    next();
  }
  std::uint32_t next() {
    const std::uint64_t old = state;
    state = old * 6364136223846793005ull + 1442695040888963407ull;
    const std::uint32_t x = std::uint32_t(((old >> 18) ^ old) >> 27), r = std::uint32_t(old >> 59);
    return (x >> r) | (x << ((32 - r) & 31));
  }
  float uniform() { return float(next() >> 8) * (1.f / 16777216.f); }
};

struct Camera {
  Vec position, forward, right, up;
  float tan_half;
};

struct Scene {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
  std::vector<std::unique_ptr<nbvh::embree::NeuralGeometry>> neural;
  std::vector<Vec> albedo;      // by geomID (triangle meshes)
  std::vector<bool> is_neural;  // by geomID
  std::vector<float> self_hit;  // by geomID: tnear of rays leaving that surface (world units)
  // Scene packages: each instance is an Embree instance (its geomID in `scene`) of its prototype's scene, which holds
  // the prototype's one NeuralGeometry. Hits on them report the instance in instID[0] and Ng in the prototype's frame.
  std::vector<std::shared_ptr<nbvh::Scene>> packages;
  std::vector<RTCScene> prototype_scenes;
  std::vector<std::array<float, 9>> normal_to_world;  // by instance geomID: the inverse transpose, row-major
  // By instance geomID of a triangle prototype: the albedo of each geometry (glTF primitive) of its scene.
  std::vector<std::vector<Vec>> instance_albedo;
  Vec environment{1, 1, 1};
  ~Scene() {
    neural.clear();
    if (scene) rtcReleaseScene(scene);
    for (RTCScene p : prototype_scenes) rtcReleaseScene(p);
    if (device) rtcReleaseDevice(device);
  }
};

void set_slot(Scene& s, unsigned id, bool neural, Vec albedo, float self_hit = 0.f) {
  if (s.albedo.size() <= id) {
    s.albedo.resize(id + 1);
    s.is_neural.resize(id + 1);
    s.self_hit.resize(id + 1);
  }
  s.albedo[id] = albedo;
  s.is_neural[id] = neural;
  s.self_hit[id] = self_hit;
}

double surface_error(const nbvh::Bundle& b, std::uint32_t lod);
double max_scale(const Mat& m);

// A kept mesh (a GLB the scene job wrote, worker/scene/mesh_file.py) as an Embree scene in its prototype's frame: one
// triangle geometry per primitive of the default scene's nodes, placed by their node transforms; `albedo` gets
// each geometry's baseColorFactor (vertex colours and textures are not used: albedo is constant per surface here).
RTCScene glb_scene(Scene& s, const std::string& path, std::vector<Vec>& albedo) {
  tinygltf::TinyGLTF loader;
  loader.SetImageLoader(
      [](tinygltf::Image*, const int, std::string*, std::string*, int, int, const unsigned char*, int, void*) {
        return true;  // images are not decoded (see above)
      },
      nullptr);
  tinygltf::Model model;
  std::string err, warn;
  if (!loader.LoadBinaryFromFile(&model, &err, &warn, path))
    throw std::runtime_error("cannot load " + path + ": " + err);
  // The elements of an accessor as doubles, whatever its component type and stride.
  auto read = [&](int index, int per_element) {
    const tinygltf::Accessor& a = model.accessors.at(std::size_t(index));
    if (a.sparse.isSparse || a.bufferView < 0) throw std::runtime_error(path + ": sparse or empty accessors");
    const tinygltf::BufferView& view = model.bufferViews.at(std::size_t(a.bufferView));
    const std::vector<unsigned char>& data = model.buffers.at(std::size_t(view.buffer)).data;
    const int size = tinygltf::GetComponentSizeInBytes(std::uint32_t(a.componentType));
    const std::size_t stride = view.byteStride ? view.byteStride : std::size_t(size * per_element);
    const std::size_t start = view.byteOffset + a.byteOffset;
    if (size <= 0 || (a.count && start + stride * (a.count - 1) + std::size_t(size * per_element) > data.size()))
      throw std::runtime_error(path + ": an accessor runs past its buffer");
    std::vector<double> out(a.count * std::size_t(per_element));
    for (std::size_t i = 0; i < a.count; ++i)
      for (int c = 0; c < per_element; ++c) {
        const unsigned char* at = &data[start + i * stride + std::size_t(c * size)];
        double v = 0;
        switch (a.componentType) {
          case TINYGLTF_COMPONENT_TYPE_FLOAT: {
            float f;
            std::memcpy(&f, at, 4);
            v = f;
            break;
          }
          case TINYGLTF_COMPONENT_TYPE_UNSIGNED_INT: {
            std::uint32_t u;
            std::memcpy(&u, at, 4);
            v = u;
            break;
          }
          case TINYGLTF_COMPONENT_TYPE_UNSIGNED_SHORT: {
            std::uint16_t u;
            std::memcpy(&u, at, 2);
            v = u;
            break;
          }
          case TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE: v = *at; break;
          default: throw std::runtime_error(path + ": unsupported accessor component type");
        }
        out[i * std::size_t(per_element) + std::size_t(c)] = v;
      }
    return out;
  };
  RTCScene scene = rtcNewScene(s.device);
  s.prototype_scenes.push_back(scene);
  std::size_t triangles = 0;
  // Node transforms are column-major 4x4 (glTF); `parent` is row-major, column vectors, as Mat is here.
  std::function<void(int, const std::array<double, 16>&)> visit = [&](int node_index,
                                                                      const std::array<double, 16>& parent) {
    const tinygltf::Node& node = model.nodes.at(std::size_t(node_index));
    std::array<double, 16> local{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    if (node.matrix.size() == 16) {
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) local[std::size_t(4 * r + c)] = node.matrix[std::size_t(4 * c + r)];
    } else if (!node.rotation.empty() || !node.scale.empty() || !node.translation.empty()) {
      const double qx = node.rotation.size() == 4 ? node.rotation[0] : 0,
                   qy = node.rotation.size() == 4 ? node.rotation[1] : 0;
      const double qz = node.rotation.size() == 4 ? node.rotation[2] : 0,
                   qw = node.rotation.size() == 4 ? node.rotation[3] : 1;
      const double rot[9] = {1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw),     2 * (qx * qz + qy * qw),
                             2 * (qx * qy + qz * qw),     1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw),
                             2 * (qx * qz - qy * qw),     2 * (qy * qz + qx * qw),     1 - 2 * (qx * qx + qy * qy)};
      for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c)
          local[std::size_t(4 * r + c)] = rot[3 * r + c] * (node.scale.size() == 3 ? node.scale[std::size_t(c)] : 1.0);
        local[std::size_t(4 * r + 3)] = node.translation.size() == 3 ? node.translation[std::size_t(r)] : 0.0;
      }
    }
    std::array<double, 16> world{};
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c)
        for (int j = 0; j < 4; ++j)
          world[std::size_t(4 * r + c)] += parent[std::size_t(4 * r + j)] * local[std::size_t(4 * j + c)];
    if (node.mesh >= 0) {
      for (const tinygltf::Primitive& prim : model.meshes.at(std::size_t(node.mesh)).primitives) {
        const auto position = prim.attributes.find("POSITION");
        if (prim.mode != TINYGLTF_MODE_TRIANGLES || position == prim.attributes.end()) continue;
        const std::vector<double> p = read(position->second, 3);
        const std::size_t nv = p.size() / 3;
        std::vector<double> index;
        if (prim.indices >= 0) {
          index = read(prim.indices, 1);
        } else {
          for (std::size_t i = 0; i < nv; ++i) index.push_back(double(i));
        }
        const std::size_t nt = index.size() / 3;
        RTCGeometry g = rtcNewGeometry(s.device, RTC_GEOMETRY_TYPE_TRIANGLE);
        auto* v = static_cast<float*>(
            rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), nv));
        for (std::size_t i = 0; i < nv; ++i)
          for (int r = 0; r < 3; ++r)
            v[3 * i + std::size_t(r)] =
                float(world[std::size_t(4 * r)] * p[3 * i] + world[std::size_t(4 * r + 1)] * p[3 * i + 1] +
                      world[std::size_t(4 * r + 2)] * p[3 * i + 2] + world[std::size_t(4 * r + 3)]);
        auto* idx = static_cast<unsigned*>(
            rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), nt));
        for (std::size_t k = 0; k < 3 * nt; ++k) {
          if (index[k] >= double(nv)) throw std::runtime_error(path + ": a triangle names a vertex it lacks");
          idx[k] = unsigned(index[k]);
        }
        rtcCommitGeometry(g);
        const unsigned id = rtcAttachGeometry(scene, g);
        rtcReleaseGeometry(g);
        Vec colour{0.8f, 0.8f, 0.8f};
        if (prim.material >= 0) {
          const std::vector<double>& f =
              model.materials.at(std::size_t(prim.material)).pbrMetallicRoughness.baseColorFactor;
          if (f.size() >= 3) colour = {float(f[0]), float(f[1]), float(f[2])};
        }
        if (albedo.size() <= id) albedo.resize(id + 1);
        albedo[id] = colour;
        triangles += nt;
      }
    }
    for (int child : node.children) visit(child, world);
  };
  const std::array<double, 16> identity{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  const int scene_index = model.defaultScene >= 0 ? model.defaultScene : 0;
  if (!model.scenes.empty())
    for (int node : model.scenes.at(std::size_t(scene_index)).nodes) visit(node, identity);
  if (!triangles) throw std::runtime_error(path + ": no triangles");
  rtcCommitScene(scene);
  return scene;
}

// A scene package (nbvh_scene_open checks it): one Embree scene per (neural prototype, LoD) holding its bundle as
// NeuralGeometry, and one per prototype kept as triangles holding its GLB's meshes, each placed by one Embree
// instance per manifest instance, so an instance costs a transform, not a copy. `m` places the whole package.
void add_scene_package(Scene& s, const std::string& folder, const Mat& m, double neural_tnear) {
  nbvh::SceneOptions options;
  options.bundle.threads = 1;  // the renderer's threads share the handles, each query on its calling thread
  const std::shared_ptr<nbvh::Scene> pkg(nbvh::Scene::open(folder, options));
  s.packages.push_back(pkg);
  std::map<std::pair<std::uint32_t, std::int32_t>, RTCScene> scenes;
  std::map<std::uint32_t, std::vector<Vec>> kept_albedo;  // by triangle prototype: its geometries' albedo
  std::size_t kept = 0;
  for (std::uint32_t k = 0; k < pkg->instance_count(); ++k) {
    const nbvh_scene_instance_info inst = pkg->instance(k);
    nbvh::Runtime* rt = pkg->bundle(inst.prototype);
    RTCScene& proto = scenes[{inst.prototype, inst.lod}];
    if (!proto && rt) {
      proto = rtcNewScene(s.device);
      s.prototype_scenes.push_back(proto);
      nbvh::embree::GeometryOptions go;
      go.lod = inst.lod;
      // The runtime lives as long as the package (an aliasing shared_ptr).
      s.neural.push_back(
          std::make_unique<nbvh::embree::NeuralGeometry>(s.device, std::shared_ptr<nbvh::Runtime>(pkg, rt), go));
      s.neural.back()->attach(proto);
      rtcCommitScene(proto);
    } else if (!proto) {
      proto = glb_scene(s, pkg->prototype(inst.prototype).file, kept_albedo[inst.prototype]);
    }
    Mat w{};  // m x the instance's transform
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) {
        double v = 0;
        for (int j = 0; j < 4; ++j) v += double(m[std::size_t(4 * r + j)]) * inst.transform[4 * j + c];
        w[std::size_t(4 * r + c)] = float(v);
      }
    RTCGeometry g = rtcNewGeometry(s.device, RTC_GEOMETRY_TYPE_INSTANCE);
    rtcSetGeometryInstancedScene(g, proto);
    rtcSetGeometryTransform(g, 0, RTC_FORMAT_FLOAT3X4_ROW_MAJOR, w.data());
    rtcCommitGeometry(g);
    const unsigned id = rtcAttachGeometry(s.scene, g);
    rtcReleaseGeometry(g);
    if (rt) {
      const double error = surface_error(rt->bundle(), std::uint32_t(inst.lod)) * max_scale(w);
      set_slot(s, id, true, {0, 0, 0}, float(neural_tnear * error));
    } else {
      set_slot(s, id, false, {0.8f, 0.8f, 0.8f});
      if (s.instance_albedo.size() <= id) s.instance_albedo.resize(id + 1);
      s.instance_albedo[id] = kept_albedo[inst.prototype];
      ++kept;
    }
    // Inverse transpose of w's linear part: n_world[a] = sum_b inv[b][a] n[b], inv by the adjugate.
    const double a = w[0], b = w[1], c = w[2], d = w[4], e = w[5], f = w[6], g2 = w[8], h = w[9], i = w[10];
    const double det = a * (e * i - f * h) - b * (d * i - f * g2) + c * (d * h - e * g2);
    const double inv[9] = {(e * i - f * h) / det,  (c * h - b * i) / det,  (b * f - c * e) / det,
                           (f * g2 - d * i) / det, (a * i - c * g2) / det, (c * d - a * f) / det,
                           (d * h - e * g2) / det, (b * g2 - a * h) / det, (a * e - b * d) / det};
    if (s.normal_to_world.size() <= id) s.normal_to_world.resize(id + 1);
    for (int r = 0; r < 3; ++r)
      for (int col = 0; col < 3; ++col) s.normal_to_world[id][std::size_t(3 * r + col)] = float(inv[3 * col + r]);
  }
  std::printf(
      "  scene package %s: %u prototypes, %u instances as Embree instances of %zu prototype scenes (%zu instances "
      "of kept meshes)\n",
      folder.c_str(), pkg->prototype_count(), pkg->instance_count(), scenes.size(), kept);
}

void add_obj(Scene& s, const std::string& path, const Mat& m, Vec albedo) {
  tinyobj::attrib_t attrib;
  std::vector<tinyobj::shape_t> shapes;
  std::vector<tinyobj::material_t> materials;
  std::string warn, err;
  if (!tinyobj::LoadObj(&attrib, &shapes, &materials, &warn, &err, path.c_str(), nullptr, true))
    throw std::runtime_error("cannot load " + path + ": " + err);
  const std::size_t nv = attrib.vertices.size() / 3;
  std::size_t nt = 0;
  for (const auto& sh : shapes) nt += sh.mesh.indices.size() / 3;
  RTCGeometry g = rtcNewGeometry(s.device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* v = static_cast<float*>(
      rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), nv));
  for (std::size_t i = 0; i < nv; ++i) {
    const float* p = &attrib.vertices[3 * i];
    for (int r = 0; r < 3; ++r)
      v[3 * i + r] = m[4 * r] * p[0] + m[4 * r + 1] * p[1] + m[4 * r + 2] * p[2] + m[4 * r + 3];
  }
  auto* idx = static_cast<unsigned*>(
      rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), nt));
  std::size_t k = 0;
  for (const auto& sh : shapes)
    for (const auto& ix : sh.mesh.indices) idx[k++] = unsigned(ix.vertex_index);
  rtcCommitGeometry(g);
  set_slot(s, rtcAttachGeometry(s.scene, g), false, albedo);
  rtcReleaseGeometry(g);
  std::printf("  obj    %s: %zu vertices, %zu triangles\n", path.c_str(), nv, nt);
}

// How far a bundle's surface may lie from the one it was trained on, as an object-space length: the mean |t - t_ref|
// of its held-out rays (MANI `accuracy`, a fraction of the asset diagonal; docs/bundle-format.md §6.1) at `lod`.
// Bundles without that record fall back to 5 depth epsilons (1e-3 of the diagonal each), about the error measured
// on the tiny and fast presets. Why this matters: see the bounce in trace().
double surface_error(const nbvh::Bundle& b, std::uint32_t lod) {
  const double fallback = 5.0 * b.model().depth_epsilon;
  const nbvh::Bundle::Section* mani = nullptr;
  for (const auto& sec : b.sections())
    if (std::strcmp(sec.tag, "MANI") == 0) mani = &sec;
  if (!mani) return fallback;
  const auto* text = reinterpret_cast<const char*>(b.data() + mani->offset);
  const json m = json::parse(text, text + mani->size, nullptr, /*allow_exceptions=*/false);
  // Readers must accept the proto field names and their lowerCamelCase JSON names (§6.1).
  auto field = [](const json& j, const char* snake, const char* camel = nullptr) -> const json& {
    static const json none;
    if (!j.is_object()) return none;
    auto it = j.find(snake);
    if (it == j.end() && camel) it = j.find(camel);
    return it == j.end() ? none : *it;
  };
  auto number = [](const json& j) { return j.is_number() ? j.get<double>() : 0.0; };
  const json& bounds = field(m, "asset_bounds", "assetBounds");
  double diag2 = 0;
  for (const char* axis : {"x", "y", "z"}) {
    const double e = number(field(field(bounds, "max"), axis)) - number(field(field(bounds, "min"), axis));
    diag2 += e * e;
  }
  const json& accuracy = field(m, "accuracy");
  if (!accuracy.is_array() || !(diag2 > 0)) return fallback;
  for (const json& a : accuracy) {
    const double err = number(field(a, "depth_error_rel_diag", "depthErrorRelDiag"));
    if (number(field(a, "lod")) == lod && err > 0) return err * std::sqrt(diag2);  // proto3 JSON leaves lod 0 out
  }
  return fallback;
}

// Largest length factor of the affine transform's linear part (its largest column norm): object -> world lengths.
double max_scale(const Mat& m) {
  double best = 0;
  for (int c = 0; c < 3; ++c)
    best = std::max(best, std::sqrt(double(m[c]) * m[c] + double(m[4 + c]) * m[4 + c] + double(m[8 + c]) * m[8 + c]));
  return best;
}

std::string resolve(const std::string& base, const std::string& p) {
  if (p.empty() || p[0] == '/') return p;
  const auto slash = base.find_last_of('/');
  return slash == std::string::npos ? p : base.substr(0, slash + 1) + p;
}

struct Settings {
  int width = 320, height = 240, spp = 16, bounces = 3, threads = 0;
  bool batch = true;  // a row's paths through the BatchIntersector; false: rtcIntersect1 per ray
  std::uint64_t seed = 1;
  double neural_tnear = 3.0;
};

// One path's state between bounces.
struct Path {
  Vec o, d, radiance{0, 0, 0}, beta{1, 1, 1};
  float tnear = 0.f;
  Rng rng{0, 0, 0};
};

RTCRayHit camera_ray(const Path& p) {
  RTCRayHit rh{};
  rh.ray.org_x = p.o[0], rh.ray.org_y = p.o[1], rh.ray.org_z = p.o[2];
  rh.ray.dir_x = p.d[0], rh.ray.dir_y = p.d[1], rh.ray.dir_z = p.d[2];
  rh.ray.tnear = p.tnear;
  rh.ray.tfar = std::numeric_limits<float>::infinity();
  rh.ray.mask = 0xffffffffu;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  return rh;
}

// What a path does with its ray's answer at bounce `depth`: false when it ends (its radiance final), else its next
// ray is set up. The same for both ways of tracing, so they render the same image.
bool shade(const Scene& s, Path& p, const RTCRayHit& rh, const nbvh::embree::HitAttributes& attr, int depth,
           int bounces, float eps) {
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) {
    p.radiance = add(p.radiance, mul(p.beta, s.environment));
    return false;
  }
  if (depth == bounces) return false;
  const bool instanced = rh.hit.instID[0] != RTC_INVALID_GEOMETRY_ID;  // a scene package's instance
  const unsigned id = instanced ? rh.hit.instID[0] : rh.hit.geomID;
  const bool kept_mesh = instanced && !s.is_neural[id];  // a scene package's prototype kept as triangles
  const Vec albedo = s.is_neural[id] ? Vec{attr.albedo[0], attr.albedo[1], attr.albedo[2]}
                     : kept_mesh     ? s.instance_albedo[id].at(rh.hit.geomID)
                                     : s.albedo[id];
  Vec n{rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z};
  if (instanced) {  // Embree leaves Ng in the instanced scene's frame
    const auto& t = s.normal_to_world[id];
    n = Vec{t[0] * n[0] + t[1] * n[1] + t[2] * n[2], t[3] * n[0] + t[4] * n[1] + t[5] * n[2],
            t[6] * n[0] + t[7] * n[1] + t[8] * n[2]};
  }
  n = normalize(n);
  if (dot(n, p.d) > 0) n = mul(n, -1.f);
  p.beta = mul(p.beta, albedo);
  if (std::max({p.beta[0], p.beta[1], p.beta[2]}) <= 0.f) return false;
  p.o = add(add(p.o, mul(p.d, rh.ray.tfar)), mul(n, eps));
  // A neural hit point is only as exact as the network's depth: it lies up to a few held-out depth errors in
  // front of or behind the surface the next ray sees, so a bounce can start under that surface. The runtime's
  // self-hit guard covers only the leaf boxes the bounce starts in (reversed chords); a box entered just after
  // the origin is a forward chord, which re-hits the surface at once: a dark speckle. A tnear of a few errors
  // skips that band, and every box entered before tnear becomes a guarded reversed chord too.
  p.tnear = s.self_hit[id];
  // Cosine-weighted direction about n (the Lambertian pdf cancels cos/pi).
  const float r1 = p.rng.uniform(), r2 = p.rng.uniform();
  const float phi = 6.2831853f * r1, sr = std::sqrt(r2);
  const Vec t = normalize(std::fabs(n[0]) > 0.5f ? cross(n, {0, 1, 0}) : cross(n, {1, 0, 0}));
  const Vec b = cross(n, t);
  p.d = normalize(add(add(mul(t, std::cos(phi) * sr), mul(b, std::sin(phi) * sr)), mul(n, std::sqrt(1.f - r2))));
  return true;
}

// A path traced ray by ray: rtcIntersect1, one network query per ray inside Embree's traversal (--batch 0).
void trace(const Scene& s, Path& p, int bounces, float eps, std::uint64_t& rays) {
  for (int depth = 0;; ++depth) {
    nbvh::embree::HitAttributes attr;
    nbvh::embree::IntersectContext ctx(&attr);
    RTCRayHit rh = camera_ray(p);
    rtcIntersect1(s.scene, ctx.embree(), &rh);
    ++rays;
    if (!shade(s, p, rh, attr, depth, bounces, eps)) return;
  }
}

// Many paths as a wavefront (the default): each bounce of all live paths goes through the adapter's
// BatchIntersector, one full runtime query per bundle instead of one per ray.
void trace_batch(const Scene& s, std::vector<Path>& paths, int bounces, float eps,
                 nbvh::embree::BatchIntersector& batch, std::uint64_t& rays, std::uint64_t& failures) {
  std::vector<std::uint32_t> live(paths.size()), next;
  for (std::size_t i = 0; i < paths.size(); ++i) live[i] = std::uint32_t(i);
  std::vector<RTCRayHit> rh;
  std::vector<nbvh::embree::HitAttributes> attr;
  for (int depth = 0; !live.empty(); ++depth) {
    rh.resize(live.size());
    attr.assign(live.size(), nbvh::embree::HitAttributes{});
    for (std::size_t j = 0; j < live.size(); ++j) rh[j] = camera_ray(paths[live[j]]);
    batch.intersect(s.scene, rh.data(), rh.size(), attr.data());
    failures += batch.failures();  // the last call's
    rays += live.size();
    next.clear();
    for (std::size_t j = 0; j < live.size(); ++j)
      if (shade(s, paths[live[j]], rh[j], attr[j], depth, bounces, eps)) next.push_back(live[j]);
    live.swap(next);
  }
}

// Full float channels (not half): the HDR output is meant for measurements, so it keeps what the tracer summed.
void write_exr(const std::string& path, int w, int h, const std::vector<float>& rgb) {
  Imf::Header header(w, h);
  header.compression() = Imf::ZIP_COMPRESSION;
  const char* names[3] = {"R", "G", "B"};
  Imf::FrameBuffer fb;
  for (int c = 0; c < 3; ++c) {
    header.channels().insert(names[c], Imf::Channel(Imf::FLOAT));
    // Slices point into the interleaved buffer; OpenEXR only reads through them.
    char* base = const_cast<char*>(reinterpret_cast<const char*>(rgb.data() + c));
    fb.insert(names[c], Imf::Slice(Imf::FLOAT, base, 3 * sizeof(float), std::size_t(w) * 3 * sizeof(float)));
  }
  Imf::OutputFile file(path.c_str(), header);
  file.setFrameBuffer(fb);
  file.writePixels(h);
}

std::uint8_t to_srgb8(float v) {
  v = std::min(std::max(v, 0.f), 1.f);
  v = v <= 0.0031308f ? 12.92f * v : 1.055f * std::pow(v, 1.f / 2.4f) - 0.055f;
  return std::uint8_t(std::lround(v * 255.f));
}

int run(int argc, char** argv) {
  if (argc < 3) {
    std::fprintf(stderr,
                 "usage: nbvh-trace scene.json out [--width W] [--height H] [--spp N] [--bounces B] [--seed S]"
                 " [--threads T] [--neural-tnear K] [--batch 0|1]\n  writes out.png (sRGB) and out.exr (linear)\n");
    return 2;
  }
  const std::string scene_path = argv[1], out = argv[2];
  std::ifstream in(scene_path);
  if (!in) throw std::runtime_error("cannot read " + scene_path);
  const json doc = json::parse(in);

  Settings cfg;
  const json img = doc.value("image", json::object());
  cfg.width = img.value("width", cfg.width);
  cfg.height = img.value("height", cfg.height);
  cfg.spp = img.value("spp", cfg.spp);
  cfg.bounces = img.value("bounces", cfg.bounces);
  cfg.seed = img.value("seed", cfg.seed);
  cfg.neural_tnear = doc.value("neural_tnear", cfg.neural_tnear);
  for (int i = 3; i < argc; i += 2) {
    const std::string k = argv[i];
    if (i + 1 >= argc) throw std::runtime_error("option " + k + " needs a value");
    const long v = k == "--neural-tnear" ? 0 : std::stol(argv[i + 1]);
    if (k == "--width") cfg.width = int(v);
    else if (k == "--height") cfg.height = int(v);
    else if (k == "--spp") cfg.spp = int(v);
    else if (k == "--bounces") cfg.bounces = int(v);
    else if (k == "--seed") cfg.seed = std::uint64_t(v);
    else if (k == "--threads") cfg.threads = int(v);
    else if (k == "--batch") cfg.batch = v != 0;
    else if (k == "--neural-tnear") cfg.neural_tnear = std::stod(argv[i + 1]);
    else throw std::runtime_error("unknown option " + k);
  }
  if (cfg.width <= 0 || cfg.height <= 0 || cfg.spp <= 0 || cfg.bounces < 0 || !(cfg.neural_tnear >= 0))
    throw std::runtime_error("bad image settings");
  const unsigned threads = nbvh::resolve_threads(cfg.threads);  // 0 (or less): hardware threads

  Scene s;
  s.device = rtcNewDevice(("threads=" + std::to_string(threads)).c_str());
  if (!s.device) throw std::runtime_error("rtcNewDevice failed");
  s.scene = rtcNewScene(s.device);
  s.environment = vec3(doc.value("environment", json()), s.environment);
  std::printf("scene %s\n", scene_path.c_str());
  for (const json& o : doc.at("objects")) {
    const Mat m = mat4(o.value("transform", json()));
    if (o.contains("bundle")) {
      const std::string p = resolve(scene_path, o["bundle"].get<std::string>());
      nbvh::OpenOptions opt;
      opt.threads = 1;  // the renderer's threads share the handle, each query on its calling thread
      auto rt = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(p, opt));
      nbvh::embree::GeometryOptions go;
      go.transform = m;
      go.lod = o.value("lod", -1);
      s.neural.push_back(std::make_unique<nbvh::embree::NeuralGeometry>(s.device, rt, go));
      const std::uint32_t lod = go.lod < 0 ? rt->lod_count() - 1 : std::uint32_t(go.lod);
      const double error = surface_error(rt->bundle(), lod) * max_scale(m);
      set_slot(s, s.neural.back()->attach(s.scene), true, {0, 0, 0}, float(cfg.neural_tnear * error));
      std::printf("  bundle %s: %u nodes, %u LoDs, kernels %s, held-out depth error %.4g (bounce tnear %.4g)\n",
                  p.c_str(), rt->info().node_count, rt->lod_count(), rt->kernels(), error, cfg.neural_tnear * error);
    } else if (o.contains("scene_package")) {
      add_scene_package(s, resolve(scene_path, o["scene_package"].get<std::string>()), m, cfg.neural_tnear);
    } else if (o.contains("obj")) {
      add_obj(s, resolve(scene_path, o["obj"].get<std::string>()), m,
              vec3(o.value("albedo", json()), {0.7f, 0.7f, 0.7f}));
    } else {
      throw std::runtime_error("object needs \"bundle\", \"scene_package\" or \"obj\": " + o.dump());
    }
  }
  rtcCommitScene(s.scene);
  RTCBounds sb;
  rtcGetSceneBounds(s.scene, &sb);
  const Vec lo{sb.lower_x, sb.lower_y, sb.lower_z}, hi{sb.upper_x, sb.upper_y, sb.upper_z};
  const Vec center = mul(add(lo, hi), 0.5f);
  const float radius = 0.5f * std::sqrt(dot(sub(hi, lo), sub(hi, lo)));
  if (!(radius > 0) || !std::isfinite(radius)) throw std::runtime_error("empty scene");

  const json cj = doc.value("camera", json::object());
  const float fov = cj.value("fov_deg", 40.f);
  const Vec look = vec3(cj.value("look_at", json()), center);
  const Vec pos = vec3(cj.value("position", json()),
                       add(center, {0.f, 0.35f * radius, radius / std::tan(fov * 0.00872665f) * 1.1f}));
  const Vec upv = vec3(cj.value("up", json()), {0, 1, 0});
  Camera cam;
  cam.position = pos;
  cam.forward = normalize(sub(look, pos));
  cam.right = normalize(cross(cam.forward, upv));
  cam.up = cross(cam.right, cam.forward);
  cam.tan_half = std::tan(fov * 0.00872665f);  // degrees -> half-angle radians
  // Offset of bounce origins along the normal, as a fraction of the scene radius.
  const float eps = doc.value("ray_epsilon", 1e-4f) * radius;

  std::vector<float> image(std::size_t(cfg.width) * cfg.height * 3, 0.f);
  std::atomic<std::uint64_t> total_rays{0};
  const auto t0 = std::chrono::steady_clock::now();
  // One row at a time, handed out dynamically; with --batch 1 a row's width x spp paths trace as one wavefront.
  std::vector<std::unique_ptr<nbvh::embree::BatchIntersector>> batches(threads);
  for (auto& b : batches) b = std::make_unique<nbvh::embree::BatchIntersector>(1);  // pass 1 on the row's thread
  std::atomic<std::uint64_t> batch_failures{0};
  auto render_rows = [&](std::size_t row_begin, std::size_t row_end, unsigned worker) {
    std::uint64_t rays = 0, failed = 0;
    std::vector<Path> paths(std::size_t(cfg.width) * cfg.spp);
    for (int y = int(row_begin); y < int(row_end); ++y) {
      for (int x = 0; x < cfg.width; ++x) {
        const std::uint64_t pixel = std::uint64_t(y) * cfg.width + x;
        for (int smp = 0; smp < cfg.spp; ++smp) {
          Path& p = paths[std::size_t(x) * cfg.spp + smp];
          p = Path{cam.position, {0, 0, 0}, {0, 0, 0}, {1, 1, 1}, 0.f, Rng(cfg.seed, pixel, std::uint64_t(smp))};
          const float aspect = float(cfg.width) / float(cfg.height);
          const float px = (2.f * (x + p.rng.uniform()) / cfg.width - 1.f) * cam.tan_half * aspect;
          const float py = (1.f - 2.f * (y + p.rng.uniform()) / cfg.height) * cam.tan_half;
          p.d = normalize(add(cam.forward, add(mul(cam.right, px), mul(cam.up, py))));
        }
      }
      if (cfg.batch) {
        trace_batch(s, paths, cfg.bounces, eps, *batches[worker], rays, failed);
      } else {
        for (Path& p : paths) trace(s, p, cfg.bounces, eps, rays);
      }
      for (int x = 0; x < cfg.width; ++x) {
        const std::uint64_t pixel = std::uint64_t(y) * cfg.width + x;
        Vec sum{0, 0, 0};
        for (int smp = 0; smp < cfg.spp; ++smp) sum = add(sum, paths[std::size_t(x) * cfg.spp + smp].radiance);
        for (int c = 0; c < 3; ++c) image[pixel * 3 + c] = sum[c] / float(cfg.spp);
      }
    }
    total_rays += rays;
    batch_failures += failed;
  };
  nbvh::parallel_for(std::size_t(cfg.height), threads, render_rows, /*chunk=*/1);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  std::vector<std::uint8_t> ldr(image.size());
  for (std::size_t i = 0; i < image.size(); ++i) ldr[i] = to_srgb8(image[i]);
  if (!stbi_write_png((out + ".png").c_str(), cfg.width, cfg.height, 3, ldr.data(), cfg.width * 3))
    throw std::runtime_error("cannot write " + out + ".png");
  write_exr(out + ".exr", cfg.width, cfg.height, image);
  std::uint64_t failures = 0;
  for (const auto& g : s.neural) failures += g->failures();
  failures += batch_failures.load();
  std::printf("rendered %dx%d, %d spp, %d bounces, seed %llu on %u threads: %.2f s, %llu rays (%.0f rays/s)%s\n",
              cfg.width, cfg.height, cfg.spp, cfg.bounces, (unsigned long long)cfg.seed, threads, secs,
              (unsigned long long)total_rays.load(), total_rays.load() / std::max(secs, 1e-9),
              failures ? " (neural query failures!)" : "");
  std::printf("traced %s\n", cfg.batch ? "bounce by bounce through BatchIntersector" : "ray by ray (rtcIntersect1)");
  std::printf("wrote %s.png and %s.exr\n", out.c_str(), out.c_str());
  return failures ? 1 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "nbvh-trace: %s\n", e.what());
    return 1;
  }
}
