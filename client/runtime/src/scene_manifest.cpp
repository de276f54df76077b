// The scene manifest reader. Two steps, as in the Python reader: the proto3 JSON mapping is checked field by field
// against a table of the messages' fields (unknown fields, duplicate keys, a field given under both its names, wrong
// JSON types and integers out of range are refused, as json_format.Parse refuses them; it is stricter only where
// json_format lets nonsense through: a message that is not a JSON object, a bool for a double), then the manifest's
// meaning is checked as check_manifest does. Only what a scene tracer needs is kept.
#include "scene_manifest.hpp"

#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <string>
#include <vector>

#include "nbvh/runtime.hpp"

namespace nbvh {
namespace detail {
namespace {

using json = nlohmann::json;

enum class Kind { string, uint32, uint64, float64, representation, message };

struct Schema;

struct Field {
  const char* name;       // the proto field name
  const char* json_name;  // its lowerCamelCase JSON name (proto3 JSON readers accept both)
  Kind kind;
  bool repeated;
  const Schema* message;  // for Kind::message
};

struct Schema {
  const char* type;
  std::vector<Field> fields;
};

// The messages of proto/nbvh/v1/scene.proto and what they use of manifest.proto (kept in step with them: the
// Python test tests/client/runtime/test_scene_native.py reads every field of a written manifest through here).
const Schema kVec3{"nbvh.v1.Vec3",
                   {{"x", "x", Kind::float64, false, nullptr},
                    {"y", "y", Kind::float64, false, nullptr},
                    {"z", "z", Kind::float64, false, nullptr}}};
const Schema kBounds{"nbvh.v1.Bounds",
                     {{"min", "min", Kind::message, false, &kVec3}, {"max", "max", Kind::message, false, &kVec3}}};
const Schema kSourceAsset{"nbvh.v1.SourceAsset",
                          {{"name", "name", Kind::string, false, nullptr},
                           {"sha256", "sha256", Kind::string, false, nullptr},
                           {"format", "format", Kind::string, false, nullptr},
                           {"triangles", "triangles", Kind::uint64, false, nullptr},
                           {"vertices", "vertices", Kind::uint64, false, nullptr},
                           {"full_bvh_nodes", "fullBvhNodes", Kind::uint64, false, nullptr},
                           {"in_memory_bytes", "inMemoryBytes", Kind::uint64, false, nullptr},
                           {"meters_per_unit", "metersPerUnit", Kind::float64, false, nullptr},
                           {"up_axis", "upAxis", Kind::string, false, nullptr},
                           {"import_warnings", "importWarnings", Kind::string, true, nullptr},
                           {"variants", "variants", Kind::string, true, nullptr},
                           {"subdivision", "subdivision", Kind::string, false, nullptr},
                           {"subdivision_tolerance", "subdivisionTolerance", Kind::float64, false, nullptr}}};
const Schema kQuality{"nbvh.v1.Quality",
                      {{"flip", "flip", Kind::float64, false, nullptr},
                       {"hit_mismatch", "hitMismatch", Kind::float64, false, nullptr},
                       {"depth_error_rel_diag", "depthErrorRelDiag", Kind::float64, false, nullptr},
                       {"normal_error_deg", "normalErrorDeg", Kind::float64, false, nullptr},
                       {"albedo_psnr_db", "albedoPsnrDb", Kind::float64, false, nullptr},
                       {"views", "views", Kind::uint32, false, nullptr},
                       {"width", "width", Kind::uint32, false, nullptr},
                       {"height", "height", Kind::uint32, false, nullptr},
                       {"stopped_by", "stoppedBy", Kind::string, false, nullptr},
                       {"target_flip", "targetFlip", Kind::float64, false, nullptr},
                       {"max_bytes", "maxBytes", Kind::uint64, false, nullptr},
                       {"budget", "budget", Kind::string, false, nullptr}}};
const Schema kPrototype{"nbvh.v1.ScenePrototype",
                        {{"name", "name", Kind::string, false, nullptr},
                         {"representation", "representation", Kind::representation, false, nullptr},
                         {"file", "file", Kind::string, false, nullptr},
                         {"file_bytes", "fileBytes", Kind::uint64, false, nullptr},
                         {"file_sha256", "fileSha256", Kind::string, false, nullptr},
                         {"triangles", "triangles", Kind::uint64, false, nullptr},
                         {"bounds", "bounds", Kind::message, false, &kBounds},
                         {"lod_count", "lodCount", Kind::uint32, false, nullptr},
                         {"mesh_bytes", "meshBytes", Kind::uint64, false, nullptr},
                         {"memory_bytes", "memoryBytes", Kind::uint64, false, nullptr},
                         {"budget_bytes", "budgetBytes", Kind::uint64, false, nullptr},
                         {"budget_weight", "budgetWeight", Kind::float64, false, nullptr},
                         {"instance_count", "instanceCount", Kind::uint64, false, nullptr},
                         {"found_by", "foundBy", Kind::string, true, nullptr},
                         {"decision", "decision", Kind::string, false, nullptr},
                         {"train_seconds", "trainSeconds", Kind::float64, false, nullptr},
                         {"quality", "quality", Kind::message, false, &kQuality}}};
const Schema kInstance{"nbvh.v1.SceneInstance",
                       {{"prototype", "prototype", Kind::uint32, false, nullptr},
                        {"transform", "transform", Kind::float64, true, nullptr},
                        {"lod", "lod", Kind::uint32, false, nullptr},
                        {"path", "path", Kind::string, false, nullptr}}};
const Schema kBudget{"nbvh.v1.SceneBudget",
                     {{"max_bytes", "maxBytes", Kind::uint64, false, nullptr},
                      {"rule", "rule", Kind::string, false, nullptr},
                      {"neural_bytes", "neuralBytes", Kind::uint64, false, nullptr},
                      {"triangle_bytes", "triangleBytes", Kind::uint64, false, nullptr},
                      {"total_bytes", "totalBytes", Kind::uint64, false, nullptr},
                      {"all_triangles_bytes", "allTrianglesBytes", Kind::uint64, false, nullptr},
                      {"flattened_triangle_bytes", "flattenedTriangleBytes", Kind::uint64, false, nullptr}}};
const Schema kManifest{"nbvh.v1.SceneManifest",
                       {{"schema", "schema", Kind::string, false, nullptr},
                        {"package_version", "packageVersion", Kind::string, false, nullptr},
                        {"producer", "producer", Kind::string, false, nullptr},
                        {"created_utc", "createdUtc", Kind::string, false, nullptr},
                        {"source", "source", Kind::message, false, &kSourceAsset},
                        {"scene_mode", "sceneMode", Kind::string, false, nullptr},
                        {"prototypes", "prototypes", Kind::message, true, &kPrototype},
                        {"instances", "instances", Kind::message, true, &kInstance},
                        {"budget", "budget", Kind::message, false, &kBudget},
                        {"bounds", "bounds", Kind::message, false, &kBounds},
                        {"usd_layer", "usdLayer", Kind::string, false, nullptr}}};

[[noreturn]] void fail(const std::string& message) { throw Error(Status::corrupt, message); }

// An integer field's value: a JSON integer, an integral number or a decimal string (as json_format reads them).
std::uint64_t read_integer(const json& v, std::uint64_t max, const std::string& at) {
  if (v.is_boolean()) fail(at + ": a bool is not an integer");
  if (v.is_number_unsigned()) {
    const std::uint64_t u = v.get<std::uint64_t>();
    if (u > max) fail(at + ": value out of range: " + std::to_string(u));
    return u;
  }
  if (v.is_number_integer()) fail(at + ": value out of range: " + std::to_string(v.get<std::int64_t>()));
  if (v.is_number_float()) {
    const double d = v.get<double>();
    if (!(d == std::floor(d))) fail(at + ": not an integer: " + v.dump());
    if (!(d >= 0 && d <= double(max))) fail(at + ": value out of range: " + v.dump());
    return std::uint64_t(d);
  }
  if (v.is_string()) {
    const std::string& s = v.get_ref<const std::string&>();
    std::size_t i = (!s.empty() && s[0] == '+') ? 1 : 0;
    if (i == s.size()) fail(at + ": cannot parse integer \"" + s + "\"");
    std::uint64_t u = 0;
    for (; i < s.size(); ++i) {
      if (s[i] < '0' || s[i] > '9') fail(at + ": cannot parse integer \"" + s + "\"");
      const std::uint64_t digit = std::uint64_t(s[i] - '0');
      if (u > (max - digit) / 10) fail(at + ": value out of range: " + s);
      u = u * 10 + digit;
    }
    return u;
  }
  fail(at + ": expected an integer, got " + v.type_name());
}

double read_double(const json& v, const std::string& at) {
  if (v.is_number()) return v.get<double>();
  if (v.is_string()) {
    const std::string& s = v.get_ref<const std::string&>();
    if (s == "NaN") return std::numeric_limits<double>::quiet_NaN();
    if (s == "Infinity") return std::numeric_limits<double>::infinity();
    if (s == "-Infinity") return -std::numeric_limits<double>::infinity();
    if (!s.empty() && !std::isspace(static_cast<unsigned char>(s[0]))) {
      char* end = nullptr;
      errno = 0;
      const double d = std::strtod(s.c_str(), &end);
      if (end == s.c_str() + s.size()) return d;
    }
    fail(at + ": cannot parse number \"" + s + "\"");
  }
  fail(at + ": expected a number, got " + v.type_name());
}

// Checks one value of a field; returns it in a normal form (integers as uint64, doubles as double, the enum as
// its number, messages as objects keyed by proto field names).
json check_value(const json& v, const Field& f, const std::string& at);

json check_message(const json& v, const Schema& schema, const std::string& at) {
  if (!v.is_object()) fail(at + ": expected a JSON object for " + schema.type + ", got " + v.type_name());
  json out = json::object();
  for (auto it = v.begin(); it != v.end(); ++it) {
    const Field* field = nullptr;
    for (const Field& f : schema.fields)
      if (it.key() == f.name || it.key() == f.json_name) field = &f;
    if (!field) fail(at + ": message type " + schema.type + " has no field named \"" + it.key() + "\"");
    if (out.contains(field->name))
      fail(at + ": message type " + schema.type + " should not have multiple \"" + field->name + "\" fields");
    if (it.value().is_null()) {
      out[field->name] = nullptr;  // proto3 JSON: null is the default (and marks the field as given once)
      continue;
    }
    const std::string where = at + "." + field->name;
    if (field->repeated) {
      if (!it.value().is_array()) fail(where + ": a repeated field must be a JSON array");
      json list = json::array();
      std::size_t k = 0;
      for (const json& e : it.value()) {
        const std::string item = where + "[" + std::to_string(k++) + "]";
        if (e.is_null()) fail(item + ": null is not allowed as an element of a repeated field");
        list.push_back(check_value(e, *field, item));
      }
      out[field->name] = std::move(list);
    } else {
      out[field->name] = check_value(it.value(), *field, where);
    }
  }
  return out;
}

json check_value(const json& v, const Field& f, const std::string& at) {
  switch (f.kind) {
    case Kind::string:
      if (!v.is_string()) fail(at + ": expected a string, got " + v.type_name());
      return v;
    case Kind::uint32: return read_integer(v, std::numeric_limits<std::uint32_t>::max(), at);
    case Kind::uint64: return read_integer(v, std::numeric_limits<std::uint64_t>::max(), at);
    case Kind::float64: {
      if (v.is_boolean()) fail(at + ": a bool is not a number");
      return read_double(v, at);
    }
    case Kind::representation: {
      if (v.is_string()) {
        const std::string& s = v.get_ref<const std::string&>();
        if (s == "PROTOTYPE_REPRESENTATION_UNSPECIFIED") return 0;
        if (s == "PROTOTYPE_REPRESENTATION_NEURAL") return 1;
        if (s == "PROTOTYPE_REPRESENTATION_TRIANGLES") return 2;
        fail(at + ": invalid enum value " + s + " for enum type nbvh.v1.PrototypeRepresentation");
      }
      // An open enum: any 32-bit number parses; the meaning check below refuses the unknown ones.
      return read_integer(v, std::numeric_limits<std::int32_t>::max(), at);
    }
    case Kind::message: return check_message(v, *f.message, at);
  }
  fail(at + ": unknown field kind");
}

const json& get(const json& message, const char* name) {
  static const json kNull;
  const auto it = message.find(name);
  return it == message.end() ? kNull : *it;
}

std::string get_string(const json& message, const char* name) {
  const json& v = get(message, name);
  return v.is_string() ? v.get<std::string>() : std::string();
}

std::uint64_t get_uint(const json& message, const char* name) {
  const json& v = get(message, name);
  return v.is_number() ? v.get<std::uint64_t>() : 0;
}

std::array<double, 3> get_vec3(const json& bounds, const char* name) {
  const json& v = get(bounds, name);
  std::array<double, 3> out{};
  if (!v.is_object()) return out;
  const char* axes[3] = {"x", "y", "z"};
  for (int k = 0; k < 3; ++k) {
    const json& c = get(v, axes[k]);
    out[std::size_t(k)] = c.is_number() ? c.get<double>() : 0.0;
  }
  return out;
}

// check_transform of proto/scene.py: 16 finite numbers, an affine last row, an invertible linear part (the same
// determinant expression, so a borderline matrix gets the same verdict).
void check_transform(const std::vector<double>& m, const std::string& at) {
  bool finite = m.size() == 16;
  for (double v : m) finite = finite && std::isfinite(v);
  if (!finite) fail(at + ": transform must be 16 finite numbers (row-major 4x4), got " + std::to_string(m.size()));
  if (!(m[12] == 0.0 && m[13] == 0.0 && m[14] == 0.0 && m[15] == 1.0))
    fail(at + ": transform's last row must be 0 0 0 1 (affine)");
  const double a = m[0], b = m[1], c = m[2], d = m[4], e = m[5], f = m[6], g = m[8], h = m[9], i = m[10];
  const double det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  if (!(std::fabs(det) > 1e-300)) fail(at + ": transform is not invertible");
}

// _check_file of proto/scene.py: a relative POSIX path with no ".." part and no backslash.
void check_file(const std::string& name, const std::string& at) {
  bool ok =
      !name.empty() && name[0] != '/' && name.find('\\') == std::string::npos && name.find('\0') == std::string::npos;
  std::size_t start = 0;
  while (ok && start <= name.size()) {
    std::size_t end = name.find('/', start);
    if (end == std::string::npos) end = name.size();
    if (name.compare(start, end - start, "..") == 0 && end - start == 2) ok = false;
    start = end + 1;
  }
  if (!ok) fail(at + ": file \"" + name + "\" must be a relative path inside the package");
}

// JSON text to a tree, refusing duplicate keys in an object (json_format does, through its object_pairs_hook).
json parse_json(const std::string& text, const std::string& where) {
  std::vector<std::set<std::string>> keys;  // one set per open object
  std::string duplicate;
  auto callback = [&](int, json::parse_event_t event, json& parsed) {
    switch (event) {
      case json::parse_event_t::object_start: keys.emplace_back(); break;
      case json::parse_event_t::object_end:
        if (!keys.empty()) keys.pop_back();
        break;
      case json::parse_event_t::key:
        if (!keys.empty() && !keys.back().insert(parsed.get<std::string>()).second && duplicate.empty())
          duplicate = parsed.get<std::string>();
        break;
      default: break;
    }
    return true;
  };
  json tree;
  try {
    tree = json::parse(text, callback, /*allow_exceptions=*/true, /*ignore_comments=*/false);
  } catch (const json::exception& e) {
    fail(where + ": not a scene manifest: " + e.what());
  }
  if (!duplicate.empty()) fail(where + ": not a scene manifest: duplicate key \"" + duplicate + "\"");
  return tree;
}

}  // namespace

SceneManifestData parse_scene_manifest(const std::string& text, const std::string& where) {
  const json manifest = check_message(parse_json(text, where), kManifest, where);

  const std::string schema = get_string(manifest, "schema");
  if (schema != "nbvh.v1.SceneManifest")
    fail(where + ": schema is \"" + schema + "\", expected \"nbvh.v1.SceneManifest\"");
  const std::string version = get_string(manifest, "package_version");
  if (version.substr(0, version.find('.')) != "1")
    fail(where + ": package version \"" + version + "\"; this reader reads 1.0");

  SceneManifestData out;
  const json& prototypes = get(manifest, "prototypes");
  if (!prototypes.is_array() || prototypes.empty()) fail(where + ": no prototypes");
  for (std::size_t k = 0; k < prototypes.size(); ++k) {
    const json& p = prototypes[k];
    ManifestPrototype proto;
    proto.name = get_string(p, "name");
    const std::string at = where + ": prototype " + std::to_string(k) + " (" + proto.name + ")";
    proto.representation = std::uint32_t(get_uint(p, "representation"));
    if (proto.representation != 1 && proto.representation != 2) fail(at + ": representation is not set");
    proto.file = get_string(p, "file");
    check_file(proto.file, at);
    proto.lod_count = std::uint32_t(get_uint(p, "lod_count"));
    const json& bounds = get(p, "bounds");
    if (bounds.is_object()) {
      proto.bounds_min = get_vec3(bounds, "min");
      proto.bounds_max = get_vec3(bounds, "max");
    }
    out.prototypes.push_back(std::move(proto));
  }

  const json& instances = get(manifest, "instances");
  if (instances.is_array()) {
    out.instances.reserve(instances.size());
    for (std::size_t k = 0; k < instances.size(); ++k) {
      const json& i = instances[k];
      const std::string at = where + ": instance " + std::to_string(k);
      ManifestInstance inst;
      inst.prototype = std::uint32_t(get_uint(i, "prototype"));
      if (inst.prototype >= out.prototypes.size())
        fail(at + ": prototype " + std::to_string(inst.prototype) + " does not exist (" +
             std::to_string(out.prototypes.size()) + " prototypes)");
      std::vector<double> m;
      const json& t = get(i, "transform");
      if (t.is_array())
        for (const json& v : t) m.push_back(v.get<double>());
      check_transform(m, at);
      for (int e = 0; e < 16; ++e) inst.transform[std::size_t(e)] = m[std::size_t(e)];
      const json& lod = get(i, "lod");
      if (lod.is_number()) {
        inst.has_lod = true;
        inst.lod = std::uint32_t(lod.get<std::uint64_t>());
        const ManifestPrototype& proto = out.prototypes[inst.prototype];
        if (proto.representation != 1 || inst.lod >= proto.lod_count)
          fail(at + ": lod " + std::to_string(inst.lod) + ", but prototype " + std::to_string(inst.prototype) +
               " has " + std::to_string(proto.lod_count) + " levels of detail");
      }
      out.instances.push_back(inst);
    }
  }
  return out;
}

}  // namespace detail
}  // namespace nbvh
