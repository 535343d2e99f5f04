// UserHead (perm/register.h): the registered user's head, its directory, roots, and strands carried onto it.
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <mutex>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

#include "perm/bvh.h"
#include "perm/register.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "../cpu/target_clones.h"
#include "../scalp/push_out.h"
#include "register_detail.h"

namespace fs = std::filesystem;

namespace perm {

using namespace register_detail;

namespace {
constexpr const char* kFormat = "perm-user-head";
constexpr const char* kRegistrationFile = "registration.safetensors";
constexpr const char* kMeshFile = "mesh.obj";
}  // namespace

struct UserHead::Cache {
  std::shared_ptr<const MeshBVH> user_bvh;      // the user's mesh, user frame
  std::shared_ptr<const MeshBVH> deformed_bvh;  // the deformed template, template frame
  std::shared_ptr<SdfGridOnDemand> sdf;         // the user's mesh
  std::vector<double> scalp_cdf;                // cumulative area over the scalp faces
  std::vector<int32_t> scalp_index;             // the scalp faces
  std::vector<float> vertex_normals;            // #V*3 of the user's mesh (area weighted)
  // The smallest of each SDF grid cell's 8 corner values, (nx-1)(ny-1)(nz-1), built on the first carry: a
  // lower bound of the trilinear distance anywhere in the cell, so one lookup clears most strand points.
  std::once_flag cell_min_once;
  std::vector<float> cell_min;
};

namespace {
// Lower bounds of g.sample(p) from the cell-minimum table (-inf for NaN, where the caller samples exactly), in
// 4-wide vector-extension code like the displacement field's (lane 3 is held inside the box and ignored). A point
// outside the grid is bounded as SdfGrid::sample values it: its clamped cell's minimum plus its distance to the
// grid's box (the hair below the head is mostly there). The grid's numbers are copied into the bound, so the loop
// writing strand points (floats that might alias them) need not reload them.
using register_detail::F4;
using register_detail::I4;

struct SdfBound {
  F4 origin, top, inv, hi;
  I4 last;
  size_t cx, cxy;
  const float* cell_min;
  SdfBound(const SdfGrid& g, const std::vector<float>& table)
      : origin{g.origin[0], g.origin[1], g.origin[2], -INFINITY},
        top{g.origin[0] + g.cell * float(g.nx - 1), g.origin[1] + g.cell * float(g.ny - 1),
            g.origin[2] + g.cell * float(g.nz - 1), INFINITY},  // as SdfGrid::sample clamps
        inv{1.f / g.cell, 1.f / g.cell, 1.f / g.cell, 0.f},  // a point on a cell face may land in either cell
        hi{float(g.nx - 1), float(g.ny - 1), float(g.nz - 1), 0.f},
        last{g.nx - 2, g.ny - 2, g.nz - 2, 0},
        cx(size_t(std::max(g.nx - 1, 0))),
        cxy(size_t(std::max(g.nx - 1, 0)) * size_t(std::max(g.ny - 1, 0))),
        cell_min(table.empty() ? nullptr : table.data()) {}
  // p: a point (lanes 0-2; lane 3 anything).
  float operator()(F4 p) const {
    const I4 nan = p != p;
    if (nan[0] | nan[1] | nan[2]) return -INFINITY;
    const F4 zero{0.f, 0.f, 0.f, 0.f};
    const F4 below = p < origin ? origin - p : zero, above = p > top ? p - top : zero;
    F4 x = p < origin ? origin : p;
    x = x > top ? top : x;
    F4 s = (x - origin) * inv;
    s = s <= hi ? s : hi;  // also lane 3's NaN -> 0
    I4 c = __builtin_convertvector(s, I4);
    c = c <= last ? c : last;
    const float m = cell_min[size_t(c[2]) * cxy + size_t(c[1]) * cx + size_t(c[0])];
    const F4 o = below + above;  // one of the two is 0 per axis
    const float outside2 = o[0] * o[0] + o[1] * o[1] + o[2] * o[2];
    return outside2 > 0 ? m + std::sqrt(outside2) : m;
  }
};

std::vector<float> cell_minima(const SdfGrid& g) {
  if (g.nx < 2 || g.ny < 2 || g.nz < 2) return {};
  const size_t cx = size_t(g.nx - 1), cy = size_t(g.ny - 1), cz = size_t(g.nz - 1);
  std::vector<float> out(cx * cy * cz);
  auto at = [&](size_t x, size_t y, size_t z) { return g.values[(z * size_t(g.ny) + y) * size_t(g.nx) + x]; };
#pragma omp parallel for schedule(static)
  for (long long z = 0; z < (long long)cz; ++z)
    for (size_t y = 0; y < cy; ++y)
      for (size_t x = 0; x < cx; ++x) {
        float m = at(x, y, size_t(z));
        for (int c = 1; c < 8; ++c) m = std::min(m, at(x + (c & 1), y + ((c >> 1) & 1), size_t(z) + (c >> 2)));
        out[(size_t(z) * cy + y) * cx + x] = m;
      }
  return out;
}
}  // namespace

UserHead::UserHead() = default;
UserHead::~UserHead() = default;
UserHead::UserHead(UserHead&&) noexcept = default;
UserHead& UserHead::operator=(UserHead&&) noexcept = default;
UserHead::UserHead(const UserHead&) = default;

void UserHead::finish(const Head& templ) {
  const Mesh& tm = templ.mesh();
  deformed_template_.resize(tm.vertices.size());
  reg_.field.displace(tm.vertices.data(), tm.num_vertices(), deformed_template_.data());
  auto c = std::make_shared<Cache>();
  c->user_bvh = std::make_shared<MeshBVH>(mesh_);
  Mesh dt;
  dt.vertices = deformed_template_;
  dt.faces = tm.faces;
  c->deformed_bvh = std::make_shared<MeshBVH>(dt);
  const float u = float(reg_.to_user.scale);  // template metres -> the mesh's units
  c->sdf = std::make_shared<SdfGridOnDemand>(c->user_bvh, 0.004f * u, 0.02f * u);
  c->vertex_normals.assign(mesh_.vertices.size(), 0.f);
  for (size_t f = 0; f < mesh_.num_faces(); ++f) {
    float n[3];
    triangle_normal(mesh_, f, n);
    const double a = triangle_area(mesh_, f);
    for (int j = 0; j < 3; ++j)
      for (int k = 0; k < 3; ++k) c->vertex_normals[3 * size_t(mesh_.faces[3 * f + size_t(j)]) + size_t(k)] += float(a) * n[k];
  }
  for (size_t v = 0; v < mesh_.num_vertices(); ++v) {
    float* n = &c->vertex_normals[3 * v];
    const float l = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (l > 0) n[0] /= l, n[1] /= l, n[2] /= l;
  }
  templ_mesh_ = std::make_shared<Mesh>(tm);
  cache_ = std::move(c);
  index_scalp();
}

void UserHead::index_scalp() {
  cache_->scalp_index.clear();
  cache_->scalp_cdf.clear();
  double total = 0;
  for (size_t f = 0; f < scalp_.size(); ++f)
    if (scalp_[f]) cache_->scalp_index.push_back(int32_t(f)), cache_->scalp_cdf.push_back(total += triangle_area(mesh_, f));
}

size_t UserHead::num_scalp_faces() const { return size_t(std::count(scalp_.begin(), scalp_.end(), uint8_t(1))); }

double UserHead::scalp_area() const {
  double a = 0;
  for (size_t f = 0; f < scalp_.size(); ++f)
    if (scalp_[f]) a += triangle_area(mesh_, f);
  return a;
}

const MeshBVH& UserHead::bvh() const { return *cache_->user_bvh; }
const SdfGrid& UserHead::sdf_grid() const { return cache_->sdf->grid(); }

RootSet UserHead::sample_roots(size_t count, uint64_t seed) const {
  if (count < 1 || count > 1000000)
    throw std::invalid_argument("sample_roots: count " + std::to_string(count) + ", expected 1..1000000");
  if (cache_->scalp_index.empty()) throw std::runtime_error("sample_roots: the user head has no scalp faces");
  const std::vector<double>& cdf = cache_->scalp_cdf;
  const double total = cdf.back();
  uint64_t st = seed * 0x9E3779B97F4A7C15ull + 1;
  RootSet r;
  r.positions.reserve(3 * count);
  r.normals.reserve(3 * count);
  for (size_t i = 0; i < count; ++i) {
    size_t j = size_t(std::upper_bound(cdf.begin(), cdf.end(), next_uniform(st) * total) - cdf.begin());
    j = std::min(j, cdf.size() - 1);
    const size_t f = size_t(cache_->scalp_index[j]);
    const double s = std::sqrt(next_uniform(st)), t = next_uniform(st);
    const double w[3] = {1 - s, s * (1 - t), s * t};
    float p[3] = {0, 0, 0}, n[3] = {0, 0, 0};
    for (int c = 0; c < 3; ++c) {
      const int32_t v = mesh_.faces[3 * f + size_t(c)];
      for (int k = 0; k < 3; ++k) {
        p[k] += float(w[c]) * mesh_.vertices[3 * size_t(v) + size_t(k)];
        n[k] += float(w[c]) * cache_->vertex_normals[3 * size_t(v) + size_t(k)];
      }
    }
    const float l = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (l > 0) n[0] /= l, n[1] /= l, n[2] /= l;
    r.positions.insert(r.positions.end(), p, p + 3);
    r.normals.insert(r.normals.end(), n, n + 3);
  }
  return r;
}

std::vector<float> UserHead::template_roots(const float* roots, size_t n) const {
  std::vector<float> out(3 * n);
  const Mesh& tm = *templ_mesh_;
#pragma omp parallel for schedule(static) if (n > 4096)
  for (long long ii = 0; ii < (long long)n; ++ii) {
    const size_t i = size_t(ii);
    float q[3];
    reg_.to_user.apply_inverse(roots + 3 * i, 1, q);
    const ClosestPoint c = cache_->deformed_bvh->closest_point(q);
    const size_t f = size_t(std::max(0, c.face));
    // Barycentrics of the closest point on the deformed face, applied to the template's own face.
    const float* a = &deformed_template_[3 * size_t(tm.faces[3 * f])];
    const float* b = &deformed_template_[3 * size_t(tm.faces[3 * f + 1])];
    const float* cc = &deformed_template_[3 * size_t(tm.faces[3 * f + 2])];
    double v0[3], v1[3], v2[3];
    for (int k = 0; k < 3; ++k) v0[k] = double(b[k]) - a[k], v1[k] = double(cc[k]) - a[k], v2[k] = double(c.point[k]) - a[k];
    auto dot = [](const double* x, const double* y) { return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]; };
    const double d00 = dot(v0, v0), d01 = dot(v0, v1), d11 = dot(v1, v1), d20 = dot(v2, v0), d21 = dot(v2, v1);
    const double den = d00 * d11 - d01 * d01;
    double wb = den != 0 ? (d11 * d20 - d01 * d21) / den : 0, wc = den != 0 ? (d00 * d21 - d01 * d20) / den : 0;
    wb = std::clamp(wb, 0.0, 1.0), wc = std::clamp(wc, 0.0, 1.0 - wb);
    const double wa = 1 - wb - wc;
    for (int k = 0; k < 3; ++k)
      out[3 * i + size_t(k)] = float(wa * tm.vertices[3 * size_t(tm.faces[3 * f]) + size_t(k)] +
                                     wb * tm.vertices[3 * size_t(tm.faces[3 * f + 1]) + size_t(k)] +
                                     wc * tm.vertices[3 * size_t(tm.faces[3 * f + 2]) + size_t(k)]);
  }
  return out;
}

namespace {
// One strand of carry_strands (p: points x 3, template frame in, user frame out): into the user's frame, onto its
// root, out of the head. Compiled for AVX2+FMA and AVX-512 too, like the field it samples (register.cpp).
PERM_TARGET_CLONES
void carry_one(const HeadRegistration& reg, const SdfGrid& sdf, const SdfBound& lower_bound, float margin, float slack,
               float* p, size_t points, const float* root) {
  const bool bound = lower_bound.cell_min != nullptr;
  reg.to_user_frame_serial(p, points, p);  // per strand, so the pass below finds its points in cache
  float shift[3];
  for (int k = 0; k < 3; ++k) shift[k] = root[k] - p[k];
  for (size_t q = 0; q < points; ++q)
    for (int k = 0; k < 3; ++k) p[3 * q + size_t(k)] += shift[k];
  // Follow the leader: each point out of the head, then back to its segment's length from the previous one. Most
  // points are clear of the skin by the cell's smallest corner value (one lookup); the last point is read as three
  // floats (a 4-wide load would read past the strand).
  scalp_detail::push_strand_out(sdf, p, points, margin, [&](size_t q, const float* cur) {
    if (!bound) return false;
    const F4 cur4 = q + 1 < points ? register_detail::point4_fast(cur) : register_detail::point4(cur);
    return lower_bound(cur4) >= margin + slack;
  });
}
}  // namespace

void UserHead::carry_strands(float* pts, size_t strands, size_t points, const float* roots) const {
  if (strands == 0 || points == 0) return;
  const SdfGrid& sdf = sdf_grid();
  Cache& c = *cache_;
  std::call_once(c.cell_min_once, [&] { c.cell_min = cell_minima(sdf); });
  const SdfBound lower_bound(sdf, c.cell_min);
  const float margin = float(0.0005 * reg_.to_user.scale);  // 0.5 mm above the skin
  const float slack = 1e-4f * sdf.cell;  // float rounding of the trilinear sample below its corners' minimum
#pragma omp parallel for schedule(static) if (strands > 512)
  for (long long ii = 0; ii < (long long)strands; ++ii)
    carry_one(reg_, sdf, lower_bound, margin, slack, pts + size_t(ii) * points * 3, points, roots + 3 * size_t(ii));
}

void UserHead::set_scalp_faces(const std::vector<uint8_t>& scalp) {
  if (scalp.size() != mesh_.num_faces())
    throw std::invalid_argument("set_scalp_faces: " + std::to_string(scalp.size()) + " entries for " +
                                std::to_string(mesh_.num_faces()) + " faces");
  size_t n = 0;
  for (uint8_t v : scalp) n += v != 0;
  if (n == 0) throw std::invalid_argument("set_scalp_faces: no face is marked as scalp");
  scalp_.assign(scalp.size(), 0);
  for (size_t f = 0; f < scalp.size(); ++f) scalp_[f] = scalp[f] != 0;
  index_scalp();
}

void UserHead::pull_strands(float* pts, size_t strands, size_t points) const {
  if (strands == 0 || points == 0) return;
  std::vector<float> roots(3 * strands);
  for (size_t i = 0; i < strands; ++i) std::copy(pts + 3 * i * points, pts + 3 * i * points + 3, roots.begin() + long(3 * i));
  const std::vector<float> troots = template_roots(roots.data(), strands);
  const size_t n = strands * points;
  std::vector<float> y(3 * n), x(3 * n), fx(3 * n);
  reg_.to_user.apply_inverse(pts, n, y.data());  // y = x + D(x): solve for x
  x = y;
  for (int it = 0; it < 8; ++it) {
    reg_.field.displace(x.data(), n, fx.data());
    for (size_t i = 0; i < 3 * n; ++i) x[i] -= fx[i] - y[i];
  }
  for (size_t s = 0; s < strands; ++s) {
    float* p = x.data() + 3 * s * points;
    float shift[3];
    for (int k = 0; k < 3; ++k) shift[k] = troots[3 * s + size_t(k)] - p[k];
    for (size_t q = 0; q < points; ++q)
      for (int k = 0; k < 3; ++k) p[3 * q + size_t(k)] += shift[k];
  }
  std::copy(x.begin(), x.end(), pts);
}

// ---- the directory ----------------------------------------------------------------------------------------------

bool UserHead::is_user_head_dir(const std::string& dir) { return fs::is_regular_file(fs::path(dir) / kRegistrationFile); }

void UserHead::save(const std::string& dir) const {
  fs::create_directories(dir);
  write_mesh_obj((fs::path(dir) / kMeshFile).string(), mesh_, "the user's head mesh, as given (perm head fit)");
  TensorFile f;
  const DisplacementGrid& g = reg_.field;
  f.tensors["field"] = Tensor::from<float>(g.d, {g.nz, g.ny, g.nx, 3});
  f.tensors["scalp_faces"] = Tensor::from<uint8_t>(scalp_, {int64_t(scalp_.size())});
  nlohmann::json j;
  j["R"] = std::vector<double>(reg_.to_user.R, reg_.to_user.R + 9);
  j["scale"] = reg_.to_user.scale;
  j["t"] = std::vector<double>(reg_.to_user.t, reg_.to_user.t + 3);
  j["field_origin"] = std::vector<float>(g.origin, g.origin + 3);
  j["field_cell"] = g.cell;
  j["units"] = reg_.units;
  j["up"] = reg_.up;
  j["body"] = reg_.body;
  j["residual_median"] = reg_.residual_median;
  j["residual_p95"] = reg_.residual_p95;
  j["rigid_residual"] = reg_.rigid_residual;
  j["normal_deviation"] = reg_.normal_deviation;
  j["template_vertices"] = templ_mesh_ ? templ_mesh_->num_vertices() : 0;
  f.metadata = {{"format", kFormat}, {"version", "1"}, {"registration", j.dump()}};
  write_safetensors((fs::path(dir) / kRegistrationFile).string(), f);
}

UserHead UserHead::load(const std::string& dir, const Head& templ) {
  const std::string path = (fs::path(dir) / kRegistrationFile).string();
  const TensorFile f = read_safetensors(path);
  auto meta = [&](const char* k) -> const std::string& {
    auto it = f.metadata.find(k);
    if (it == f.metadata.end()) throw std::invalid_argument(path + ": not a Perm user head (metadata has no '" + k + "')");
    return it->second;
  };
  if (meta("format") != kFormat) throw std::invalid_argument(path + ": metadata format is '" + meta("format") + "'");
  if (meta("version") != "1") throw std::invalid_argument(path + ": user-head version '" + meta("version") + "' not supported");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(meta("registration"));
  } catch (const std::exception& e) {
    throw std::invalid_argument(path + ": registration metadata is not JSON (" + e.what() + ")");
  }
  UserHead h;
  h.mesh_ = read_mesh_obj((fs::path(dir) / kMeshFile).string());
  try {
    const auto R = j.at("R").get<std::vector<double>>();
    const auto t = j.at("t").get<std::vector<double>>();
    const auto o = j.at("field_origin").get<std::vector<float>>();
    if (R.size() != 9 || t.size() != 3 || o.size() != 3) throw std::invalid_argument("R, t or field_origin has the wrong size");
    std::copy(R.begin(), R.end(), h.reg_.to_user.R);
    std::copy(t.begin(), t.end(), h.reg_.to_user.t);
    h.reg_.to_user.scale = j.at("scale").get<double>();
    std::copy(o.begin(), o.end(), h.reg_.field.origin);
    h.reg_.field.cell = j.at("field_cell").get<float>();
    h.reg_.units = j.at("units").get<std::string>();
    h.reg_.up = j.at("up").get<std::string>();
    h.reg_.body = j.value("body", false);
    h.reg_.residual_median = j.value("residual_median", 0.0);
    h.reg_.residual_p95 = j.value("residual_p95", 0.0);
    h.reg_.rigid_residual = j.value("rigid_residual", 0.0);
    h.reg_.normal_deviation = j.value("normal_deviation", 0.0);
    if (j.value("template_vertices", size_t(0)) != templ.mesh().num_vertices())
      throw std::invalid_argument("registered to another template head (" +
                                  std::to_string(j.value("template_vertices", size_t(0))) + " vertices, ours has " +
                                  std::to_string(templ.mesh().num_vertices()) + "): fit it again");
  } catch (const nlohmann::json::exception& e) {
    throw std::invalid_argument(path + ": registration metadata: " + e.what());
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
  if (!(h.reg_.to_user.scale > 0) || !std::isfinite(h.reg_.to_user.scale) || !(h.reg_.field.cell > 0))
    throw std::invalid_argument(path + ": the registration's scale or field cell is not positive");
  const Tensor& field = f.at("field");
  if (field.dtype != DType::F32 || field.shape.size() != 4 || field.shape[3] != 3 || field.shape[0] < 2 ||
      field.shape[1] < 2 || field.shape[2] < 2 || field.shape[0] > 512 || field.shape[1] > 512 || field.shape[2] > 512)
    throw std::invalid_argument(path + ": tensor 'field' must be F32 [nz, ny, nx, 3] with 2..512 cells per axis");
  h.reg_.field.nz = int(field.shape[0]), h.reg_.field.ny = int(field.shape[1]), h.reg_.field.nx = int(field.shape[2]);
  h.reg_.field.d = field.as<float>("field");
  f.expect("scalp_faces", DType::U8, {int64_t(h.mesh_.num_faces())});
  h.scalp_ = f.at("scalp_faces").as<uint8_t>("scalp_faces");
  for (uint8_t v : h.scalp_)
    if (v > 1) throw std::invalid_argument(path + ": tensor 'scalp_faces' must hold only 0 and 1");
  h.finish(templ);
  if (h.num_scalp_faces() == 0) throw std::invalid_argument(path + ": the user head has no scalp faces");
  return h;
}

}  // namespace perm
