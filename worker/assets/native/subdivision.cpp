// Uniform refinement of USD subdivision surfaces with OpenSubdiv (Far::TopologyRefiner + Far::PrimvarRefiner), for
// nbvh.worker.assets.subdivision. One Refiner holds one mesh's refined topology; its methods refine primvars over it
// and return triangles (the last level's quads split along their 0-2 diagonal, holes dropped), the base face every
// triangle comes from, and per-vertex or per-triangle-corner data as numpy arrays.
//
// The USD attributes arrive as USD spells them (tokens, crease chains); this file maps them onto Sdc::Options and a
// Far::TopologyDescriptor. Errors OpenSubdiv reports through Far::Error (a topology it cannot refine) raise
// ValueError with its message.
#include <opensubdiv/far/primvarRefiner.h>
#include <opensubdiv/far/topologyDescriptor.h>
#include <opensubdiv/far/topologyRefinerFactory.h>
#include <opensubdiv/sdc/options.h>
#include <opensubdiv/sdc/types.h>
#include <opensubdiv/version.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace py = pybind11;
namespace osd = OpenSubdiv::OPENSUBDIV_VERSION;

namespace {

template <typename T>
using Array = py::array_t<T, py::array::c_style | py::array::forcecast>;

// Far reports errors through a process-wide callback; the message is kept per thread and thrown by the caller.
thread_local std::string far_error;

void on_far_error(osd::Far::ErrorType, const char* message) { far_error = message ? message : "unknown error"; }
void on_far_warning(const char*) {}  // e.g. a crease naming an edge the mesh lacks: ignored, as USD's renderers do

// A row of `width` doubles in a flat buffer: the vertex type PrimvarRefiner interpolates (Clear, AddWithWeight).
class Row {
 public:
  Row(double* data, int width) : data_(data), width_(width) {}
  void Clear() {
    for (int k = 0; k < width_; ++k) data_[k] = 0.0;
  }
  void AddWithWeight(const Row& src, float weight) {
    for (int k = 0; k < width_; ++k) data_[k] += double(weight) * src.data_[k];
  }

 private:
  double* data_;
  int width_;
};

// An array of rows PrimvarRefiner indexes (src[i], dst[i]); it reads from and writes to the same buffer kind.
class Rows {
 public:
  Rows(std::size_t count, int width) : values_(count * std::size_t(width)), width_(width) {}
  Row operator[](int i) const { return Row(const_cast<double*>(values_.data()) + std::size_t(i) * width_, width_); }
  double* data() { return values_.data(); }
  const double* data() const { return values_.data(); }
  int width() const { return width_; }

 private:
  std::vector<double> values_;
  int width_;
};

osd::Sdc::SchemeType scheme_of(const std::string& scheme) {
  if (scheme == "catmullClark") return osd::Sdc::SCHEME_CATMARK;
  if (scheme == "loop") return osd::Sdc::SCHEME_LOOP;
  if (scheme == "bilinear") return osd::Sdc::SCHEME_BILINEAR;
  throw std::invalid_argument("unknown subdivision scheme '" + scheme + "' (catmullClark, loop, bilinear)");
}

osd::Sdc::Options sdc_options(const std::string& boundary, const std::string& fvar, const std::string& triangles) {
  using O = osd::Sdc::Options;
  O options;
  if (boundary == "none") options.SetVtxBoundaryInterpolation(O::VTX_BOUNDARY_NONE);
  else if (boundary == "edgeOnly") options.SetVtxBoundaryInterpolation(O::VTX_BOUNDARY_EDGE_ONLY);
  else if (boundary == "edgeAndCorner") options.SetVtxBoundaryInterpolation(O::VTX_BOUNDARY_EDGE_AND_CORNER);
  else throw std::invalid_argument("unknown interpolateBoundary '" + boundary + "'");
  if (fvar == "none") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_NONE);
  else if (fvar == "cornersOnly") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_CORNERS_ONLY);
  else if (fvar == "cornersPlus1") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_CORNERS_PLUS1);
  else if (fvar == "cornersPlus2") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_CORNERS_PLUS2);
  else if (fvar == "boundaries") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_BOUNDARIES);
  else if (fvar == "all") options.SetFVarLinearInterpolation(O::FVAR_LINEAR_ALL);
  else throw std::invalid_argument("unknown faceVaryingLinearInterpolation '" + fvar + "'");
  if (triangles == "catmullClark") options.SetTriangleSubdivision(O::TRI_SUB_CATMARK);
  else if (triangles == "smooth") options.SetTriangleSubdivision(O::TRI_SUB_SMOOTH);
  else throw std::invalid_argument("unknown triangleSubdivisionRule '" + triangles + "'");
  return options;
}

std::vector<int> to_vector(const Array<int>& a) { return std::vector<int>(a.data(), a.data() + a.size()); }
std::vector<float> to_vector(const Array<float>& a) { return std::vector<float>(a.data(), a.data() + a.size()); }

void check_indices(const std::vector<int>& indices, int bound, const char* what) {
  for (int i : indices)
    if (i < 0 || i >= bound) throw std::invalid_argument(std::string(what) + " index out of range");
}

class Refiner {
 public:
  Refiner(const std::string& scheme, int num_vertices, const Array<int>& face_counts, const Array<int>& face_indices,
          const Array<int>& crease_indices, const Array<int>& crease_lengths, const Array<float>& crease_sharpnesses,
          const Array<int>& corner_indices, const Array<float>& corner_sharpnesses, const Array<int>& hole_indices,
          const std::string& interpolate_boundary, const std::string& fvar_linear, const std::string& triangle_rule,
          const std::vector<Array<int>>& fvar_indices, int level)
      : num_base_vertices_(num_vertices), level_(level) {
    if (level < 0 || level > 10) throw std::invalid_argument("refinement level must be in 0..10");
    counts_ = to_vector(face_counts);
    indices_ = to_vector(face_indices);
    std::size_t corners = 0;
    for (int c : counts_) {
      if (c < 3) throw std::invalid_argument("every face needs at least 3 vertices");
      corners += std::size_t(c);
    }
    if (corners != indices_.size()) throw std::invalid_argument("face counts and face vertex indices disagree");
    check_indices(indices_, num_vertices, "face vertex");
    holes_ = to_vector(hole_indices);
    check_indices(holes_, int(counts_.size()), "hole");
    corner_vertices_ = to_vector(corner_indices);
    corner_weights_ = to_vector(corner_sharpnesses);
    if (corner_vertices_.size() != corner_weights_.size())
      throw std::invalid_argument("cornerIndices and cornerSharpnesses differ in length");
    check_indices(corner_vertices_, num_vertices, "corner");
    crease_edges(to_vector(crease_indices), to_vector(crease_lengths), to_vector(crease_sharpnesses), num_vertices);

    for (const auto& channel : fvar_indices) {
      fvar_values_.push_back(to_vector(channel));
      if (fvar_values_.back().size() != indices_.size())
        throw std::invalid_argument("a face-varying channel needs one value index per face corner");
      int count = 0;
      for (int v : fvar_values_.back()) {
        if (v < 0) throw std::invalid_argument("negative face-varying value index");
        count = std::max(count, v + 1);
      }
      fvar_counts_.push_back(count);
    }
    std::vector<osd::Far::TopologyDescriptor::FVarChannel> channels(fvar_values_.size());
    for (std::size_t c = 0; c < channels.size(); ++c) {
      channels[c].numValues = fvar_counts_[c];
      channels[c].valueIndices = fvar_values_[c].data();
    }

    osd::Far::TopologyDescriptor desc;
    desc.numVertices = num_vertices;
    desc.numFaces = int(counts_.size());
    desc.numVertsPerFace = counts_.data();
    desc.vertIndicesPerFace = indices_.data();
    desc.numCreases = int(crease_weights_.size());
    desc.creaseVertexIndexPairs = crease_pairs_.data();
    desc.creaseWeights = crease_weights_.data();
    desc.numCorners = int(corner_vertices_.size());
    desc.cornerVertexIndices = corner_vertices_.data();
    desc.cornerWeights = corner_weights_.data();
    desc.numHoles = int(holes_.size());
    desc.holeIndices = holes_.data();
    desc.numFVarChannels = int(channels.size());
    desc.fvarChannels = channels.data();

    using Factory = osd::Far::TopologyRefinerFactory<osd::Far::TopologyDescriptor>;
    const Factory::Options options(scheme_of(scheme), sdc_options(interpolate_boundary, fvar_linear, triangle_rule));
    far_error.clear();
    refiner_.reset(Factory::Create(desc, options));
    if (!refiner_) throw std::invalid_argument("OpenSubdiv cannot refine this mesh: " + far_error);
    if (level > 0) {
      osd::Far::TopologyRefiner::UniformOptions uniform(level);
      uniform.fullTopologyInLastLevel = true;  // the limit masks need the last level's edges
      refiner_->RefineUniform(uniform);
    }
    if (!far_error.empty()) throw std::invalid_argument("OpenSubdiv cannot refine this mesh: " + far_error);
    triangulate();
  }

  int level() const { return level_; }
  int num_vertices() const { return last().GetNumVertices(); }
  int num_triangles() const { return int(tri_faces_.size()); }

  // (T, 3) int64 last-level vertex indices.
  py::array_t<int64_t> triangles() const {
    py::array_t<int64_t> out({py::ssize_t(tri_faces_.size()), py::ssize_t(3)});
    auto* o = out.mutable_data();
    for (std::size_t i = 0; i < tri_corners_.size(); ++i) {
      const auto [face, corner] = tri_corners_[i];
      o[i] = last().GetFaceVertices(face)[corner];
    }
    return out;
  }

  // (T,) int64 base face of every triangle.
  py::array_t<int64_t> base_faces() const {
    py::array_t<int64_t> out(py::ssize_t(tri_faces_.size()));
    std::copy(tri_faces_.begin(), tri_faces_.end(), out.mutable_data());
    return out;
  }

  // (V, k) vertex data refined with the scheme's weights; `limit` projects it onto the limit surface.
  py::array_t<double> vertex(const Array<double>& values, bool limit) const {
    return refine_points(values, limit, /*varying=*/false);
  }

  // (V, k) vertex data refined linearly (USD "varying" interpolation).
  py::array_t<double> varying(const Array<double>& values) const {
    return refine_points(values, false, /*varying=*/true);
  }

  // (T, 3, k) face-varying data of `channel` at every triangle corner; `values` holds one row per value index.
  py::array_t<double> face_varying(int channel, const Array<double>& values, bool limit) const {
    if (channel < 0 || channel >= int(fvar_counts_.size())) throw std::invalid_argument("no such face-varying channel");
    const int width = row_width(values);
    if (values.shape(0) < fvar_counts_[channel])
      throw std::invalid_argument("fewer face-varying values than the channel's indices reference");
    Rows level = rows_from(values, width);
    {
      py::gil_scoped_release release;
      const osd::Far::PrimvarRefiner primvars(*refiner_);
      for (int l = 1; l <= level_; ++l) {
        Rows next(std::size_t(refiner_->GetLevel(l).GetNumFVarValues(channel)), width);
        primvars.InterpolateFaceVarying(l, level, next, channel);
        level = std::move(next);
      }
      if (limit && level_ > 0) {
        Rows at_limit(std::size_t(last().GetNumFVarValues(channel)), width);
        primvars.LimitFaceVarying(level, at_limit, channel);
        level = std::move(at_limit);
      }
    }
    py::array_t<double> out({py::ssize_t(tri_faces_.size()), py::ssize_t(3), py::ssize_t(width)});
    double* o = out.mutable_data();
    for (std::size_t i = 0; i < tri_corners_.size(); ++i) {
      const auto [face, corner] = tri_corners_[i];
      const double* src = level.data() + std::size_t(last().GetFaceFVarValues(face, channel)[corner]) * width;
      std::copy(src, src + width, o + i * width);
    }
    return out;
  }

 private:
  // USD crease chains (creaseLengths vertices each) -> one sharp edge per consecutive pair; creaseSharpnesses holds
  // one value per chain or one per edge.
  void crease_edges(const std::vector<int>& chain, const std::vector<int>& lengths, const std::vector<float>& sharp,
                    int num_vertices) {
    check_indices(chain, num_vertices, "crease");
    std::size_t total = 0, edges = 0;
    for (int n : lengths) {
      if (n < 2) throw std::invalid_argument("a crease needs at least 2 vertices");
      total += std::size_t(n);
      edges += std::size_t(n - 1);
    }
    if (total != chain.size()) throw std::invalid_argument("creaseLengths do not sum to the creaseIndices' length");
    const bool per_edge = sharp.size() == edges && sharp.size() != lengths.size();
    if (!per_edge && sharp.size() != lengths.size())
      throw std::invalid_argument("creaseSharpnesses needs one value per crease or one per crease edge");
    std::size_t start = 0, edge = 0;
    for (std::size_t c = 0; c < lengths.size(); ++c) {
      for (int j = 0; j + 1 < lengths[c]; ++j, ++edge) {
        crease_pairs_.push_back(chain[start + j]);
        crease_pairs_.push_back(chain[start + j + 1]);
        crease_weights_.push_back(per_edge ? sharp[edge] : sharp[c]);
      }
      start += std::size_t(lengths[c]);
    }
  }

  const osd::Far::TopologyLevel& last() const { return refiner_->GetLevel(level_); }

  // Triangle corners as (last-level face, corner in face), fanned from corner 0, and each triangle's base face.
  void triangulate() {
    std::vector<int> base(counts_.size());
    for (std::size_t f = 0; f < base.size(); ++f) base[f] = int(f);
    std::vector<int> parent = base;
    const osd::Far::PrimvarRefiner primvars(*refiner_);
    for (int l = 1; l <= level_; ++l) {
      std::vector<int> child(std::size_t(refiner_->GetLevel(l).GetNumFaces()));
      primvars.InterpolateFaceUniform(l, parent, child);
      parent = std::move(child);
    }
    const auto& top = last();
    for (int f = 0; f < top.GetNumFaces(); ++f) {
      if (top.IsFaceHole(f)) continue;
      const int n = top.GetFaceVertices(f).size();
      for (int j = 1; j + 1 < n; ++j) {
        tri_corners_.insert(tri_corners_.end(), {{f, 0}, {f, j}, {f, j + 1}});
        tri_faces_.push_back(parent[std::size_t(f)]);
      }
    }
  }

  static int row_width(const Array<double>& values) {
    if (values.ndim() != 2) throw std::invalid_argument("primvar values must be a 2-D array");
    return int(values.shape(1));
  }

  static Rows rows_from(const Array<double>& values, int width) {
    Rows rows(std::size_t(values.shape(0)), width);
    std::copy(values.data(), values.data() + values.size(), rows.data());
    return rows;
  }

  py::array_t<double> refine_points(const Array<double>& values, bool limit, bool varying) const {
    const int width = row_width(values);
    if (values.shape(0) != num_base_vertices_) throw std::invalid_argument("need one row per control vertex");
    Rows level = rows_from(values, width);
    {
      py::gil_scoped_release release;
      const osd::Far::PrimvarRefiner primvars(*refiner_);
      for (int l = 1; l <= level_; ++l) {
        Rows next(std::size_t(refiner_->GetLevel(l).GetNumVertices()), width);
        if (varying) primvars.InterpolateVarying(l, level, next);
        else primvars.Interpolate(l, level, next);
        level = std::move(next);
      }
      if (limit) {
        Rows at_limit(std::size_t(last().GetNumVertices()), width);
        primvars.Limit(level, at_limit);
        level = std::move(at_limit);
      }
    }
    py::array_t<double> out({py::ssize_t(last().GetNumVertices()), py::ssize_t(width)});
    std::copy(level.data(), level.data() + std::size_t(last().GetNumVertices()) * width, out.mutable_data());
    return out;
  }

  int num_base_vertices_;
  int level_;
  std::vector<int> counts_, indices_, holes_, corner_vertices_, crease_pairs_;
  std::vector<float> corner_weights_, crease_weights_;
  std::vector<std::vector<int>> fvar_values_;
  std::vector<int> fvar_counts_;
  std::unique_ptr<osd::Far::TopologyRefiner> refiner_;
  std::vector<std::pair<int, int>> tri_corners_;
  std::vector<int64_t> tri_faces_;
};

}  // namespace

PYBIND11_MODULE(_subdivision, m) {
  m.doc() = "Uniform OpenSubdiv refinement of USD subdivision surfaces (nbvh.worker.assets.subdivision).";
  osd::Far::SetErrorCallback(on_far_error);
  osd::Far::SetWarningCallback(on_far_warning);
  m.attr("OPENSUBDIV_VERSION") =
      py::make_tuple(OPENSUBDIV_VERSION_MAJOR, OPENSUBDIV_VERSION_MINOR, OPENSUBDIV_VERSION_PATCH);
  py::class_<Refiner>(m, "Refiner")
      .def(py::init<const std::string&, int, const Array<int>&, const Array<int>&, const Array<int>&, const Array<int>&,
                    const Array<float>&, const Array<int>&, const Array<float>&, const Array<int>&, const std::string&,
                    const std::string&, const std::string&, const std::vector<Array<int>>&, int>(),
           py::arg("scheme"), py::arg("num_vertices"), py::arg("face_counts"), py::arg("face_indices"),
           py::arg("crease_indices"), py::arg("crease_lengths"), py::arg("crease_sharpnesses"),
           py::arg("corner_indices"), py::arg("corner_sharpnesses"), py::arg("hole_indices"),
           py::arg("interpolate_boundary"), py::arg("face_varying_linear_interpolation"),
           py::arg("triangle_subdivision_rule"), py::arg("face_varying_indices"), py::arg("level"))
      .def_property_readonly("level", &Refiner::level)
      .def_property_readonly("num_vertices", &Refiner::num_vertices)
      .def_property_readonly("num_triangles", &Refiner::num_triangles)
      .def("triangles", &Refiner::triangles, "(T, 3) int64 refined vertex indices, counter-clockwise")
      .def("base_faces", &Refiner::base_faces, "(T,) int64: the control face every triangle refines")
      .def("vertex", &Refiner::vertex, py::arg("values"), py::arg("limit"),
           "(V, k) per-control-vertex data refined with the scheme (USD vertex interpolation)")
      .def("varying", &Refiner::varying, py::arg("values"), "(V, k) data refined linearly (USD varying)")
      .def("face_varying", &Refiner::face_varying, py::arg("channel"), py::arg("values"), py::arg("limit"),
           "(T, 3, k) face-varying data at every triangle corner");
}
