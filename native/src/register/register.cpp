// Registration of our template head onto a user's mesh (perm/register.h): orientation candidates, similarity
// ICP, a deformation graph, the displacement grid, the user's scalp.
#include "perm/register.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <string>

#include "perm/bvh.h"
#include "perm/scalp.h"
#include "../cpu/target_clones.h"
#include "register_detail.h"

namespace perm {

using register_detail::Vec3;

// ---- Similarity, DisplacementGrid, HeadRegistration ---------------------------------------------------------

void Similarity::apply(const float* in, size_t n, float* out) const {
  for (size_t i = 0; i < n; ++i) {
    const double x = in[3 * i], y = in[3 * i + 1], z = in[3 * i + 2];
    for (int r = 0; r < 3; ++r) out[3 * i + r] = float(scale * (R[3 * r] * x + R[3 * r + 1] * y + R[3 * r + 2] * z) + t[r]);
  }
}

void Similarity::apply_inverse(const float* in, size_t n, float* out) const {
  for (size_t i = 0; i < n; ++i) {
    const double x = (in[3 * i] - t[0]) / scale, y = (in[3 * i + 1] - t[1]) / scale, z = (in[3 * i + 2] - t[2]) / scale;
    for (int c = 0; c < 3; ++c) out[3 * i + c] = float(R[c] * x + R[3 + c] * y + R[6 + c] * z);  // R^T
  }
}

namespace {
using register_detail::F4;
using register_detail::I4;
using register_detail::load4;
using register_detail::point4;
using register_detail::point4_fast;

// The grid's numbers in locals, so a loop that writes floats need not reload them (the stores might alias them).
struct FieldView {
  F4 origin, hi;  // lane 3 unused
  I4 last;        // the last cell's index per axis
  float inv;
  size_t row, slab;
  const float* d;
  explicit FieldView(const DisplacementGrid& g)
      : origin{g.origin[0], g.origin[1], g.origin[2], 0.f},
        hi{float(g.nx - 1), float(g.ny - 1), float(g.nz - 1), 0.f},
        last{g.nx - 2, g.ny - 2, g.nz - 2, 0},
        inv(1.f / g.cell),  // a point on a cell face may land in either cell: both give its value
        row(size_t(g.nx)),
        slab(size_t(g.nx) * size_t(g.ny)),
        d(g.d.data()) {}
};

// The trilinear displacement at p (template frame, lanes 0-2; lane 3 of p and of the result is junk): the cell
// and the fractions of all three axes at once, then seven lerps, along x on the cell's four rows, then y, then z.
// Points outside the grid take its border's values; a NaN coordinate reads as the grid's first plane. A row's two
// corners are 6 contiguous floats, read as [0, 4) and [2, 6) (the second shifted down one lane), so nothing past
// the grid's last float is read.
inline F4 field_at(const FieldView& g, F4 p) {
  F4 u = (p - g.origin) * g.inv;
  u = u >= 0.f ? u : F4{0.f, 0.f, 0.f, 0.f};  // also NaN -> 0
  u = u <= g.hi ? u : g.hi;
  I4 c = __builtin_convertvector(u, I4);
  c = c <= g.last ? c : g.last;
  const F4 f = u - __builtin_convertvector(c, F4);
  const float* b = g.d + 3 * (size_t(c[2]) * g.slab + size_t(c[1]) * g.row + size_t(c[0]));
  const float fx = f[0];
  auto lerp_x = [&](const float* r) {
    const F4 a = load4(r), e = __builtin_shufflevector(load4(r + 2), load4(r + 2), 1, 2, 3, 3);
    return a + fx * (e - a);
  };
  const F4 x00 = lerp_x(b), x10 = lerp_x(b + 3 * g.row), x01 = lerp_x(b + 3 * g.slab),
           x11 = lerp_x(b + 3 * (g.slab + g.row));
  const F4 y0 = x00 + f[1] * (x10 - x00), y1 = x01 + f[1] * (x11 - x01);
  return y0 + f[2] * (y1 - y0);
}
}  // namespace

void DisplacementGrid::displace_one(const float* in, float* out) const {
  const F4 v = field_at(FieldView(*this), point4(in));
  for (int k = 0; k < 3; ++k) out[k] = in[k] + v[k];
}

void DisplacementGrid::displace(const float* in, size_t n, float* out) const {
  if (nx < 2 || ny < 2 || nz < 2) {
    if (out != in) std::copy(in, in + 3 * n, out);
    return;
  }
  const FieldView view(*this);
  // In chunks, each reading only its own points (the 4-wide load of a point reads the next one's x: the last point
  // of a chunk is read as three floats, so no thread reads what another writes when out == in).
  constexpr size_t chunk = 4096;
  const long long chunks = (long long)((n + chunk - 1) / chunk);
#pragma omp parallel for schedule(static) if (n > 20000)
  for (long long c = 0; c < chunks; ++c) {
    const size_t i0 = size_t(c) * chunk, i1 = std::min(n, i0 + chunk);
    for (size_t i = i0; i < i1; ++i) {
      const float* p = in + 3 * i;
      const F4 v = field_at(view, i + 1 < i1 ? point4_fast(p) : point4(p));
      float* o = out + 3 * i;
      const float x = p[0] + v[0], y = p[1] + v[1], z = p[2] + v[2];
      o[0] = x, o[1] = y, o[2] = z;
    }
  }
}

namespace {
// The field, then the similarity, per point; s·R in float (the points are), by columns. Compiled for AVX2+FMA and
// AVX-512 too (the vector-extension selects and lerps become blends and FMAs: -25 % time at 320k points).
PERM_TARGET_CLONES
void to_user_frame_points(const HeadRegistration& h, const float* in, size_t n, float* out) {
  const DisplacementGrid& field = h.field;
  const bool field_on = field.nx >= 2 && field.ny >= 2 && field.nz >= 2;
  const FieldView view(field);
  F4 col[3], t;
  for (int c = 0; c < 3; ++c)
    for (int r = 0; r < 3; ++r) col[c][r] = float(h.to_user.scale * h.to_user.R[3 * r + c]);
  for (int c = 0; c < 3; ++c) col[c][3] = 0.f;
  for (int r = 0; r < 3; ++r) t[r] = float(h.to_user.t[r]);
  t[3] = 0.f;
  for (size_t i = 0; i < n; ++i) {
    const float* p = in + 3 * i;
    const F4 d = field_on ? field_at(view, i + 1 < n ? point4_fast(p) : point4(p)) : F4{0.f, 0.f, 0.f, 0.f};
    const float q0 = p[0] + d[0], q1 = p[1] + d[1], q2 = p[2] + d[2];
    const F4 o = col[0] * q0 + col[1] * q1 + col[2] * q2 + t;
    float* w = out + 3 * i;
    w[0] = o[0], w[1] = o[1], w[2] = o[2];
  }
}
}  // namespace

void HeadRegistration::to_user_frame_serial(const float* in, size_t n, float* out) const {
  to_user_frame_points(*this, in, n, out);
}

void HeadRegistration::to_user_frame(const float* in, size_t n, float* out) const {
  constexpr size_t chunk = 4096;  // points per task: parallel for many points
  const long long chunks = (long long)((n + chunk - 1) / chunk);
#pragma omp parallel for schedule(static) if (n > 20000)
  for (long long c = 0; c < chunks; ++c) {
    const size_t i = size_t(c) * chunk;
    to_user_frame_serial(in + 3 * i, std::min(chunk, n - i), out + 3 * i);
  }
}

std::string HeadRegistration::describe() const {
  char buf[320];
  std::snprintf(buf, sizeof buf,
                "units %s, up +%s%s, scale %.4g (template metres -> mesh units), residual median %.3g / p95 %.3g "
                "(mesh units, scalp), rigid %.1f mm, normals %.1f deg",
                units.c_str(), up.c_str(), body ? " (a full body: its head was used)" : "", to_user.scale,
                residual_median, residual_p95, 1000 * rigid_residual, normal_deviation);
  return buf;
}

// ---- the fit --------------------------------------------------------------------------------------------------

namespace {

using namespace register_detail;

void report(const HeadFitOptions& o, const char* stage, double done) {
  if (o.progress && !o.progress(stage, done)) throw std::runtime_error("head fit: cancelled");
}

// Umeyama (1991): the similarity dst ~ s R src + t minimising the squared error over the pairs.
Similarity umeyama(const std::vector<Vec3>& src, const std::vector<Vec3>& dst) {
  const size_t n = src.size();
  Eigen::Vector3d ms = Eigen::Vector3d::Zero(), md = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < n; ++i) {
    ms += Eigen::Vector3d(src[i].x, src[i].y, src[i].z);
    md += Eigen::Vector3d(dst[i].x, dst[i].y, dst[i].z);
  }
  ms /= double(n);
  md /= double(n);
  Eigen::Matrix3d S = Eigen::Matrix3d::Zero();
  double var = 0;
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d a = Eigen::Vector3d(src[i].x, src[i].y, src[i].z) - ms;
    const Eigen::Vector3d b = Eigen::Vector3d(dst[i].x, dst[i].y, dst[i].z) - md;
    S += b * a.transpose();
    var += a.squaredNorm();
  }
  S /= double(n);
  var /= double(n);
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(S, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d D = Eigen::Matrix3d::Identity();
  if (svd.matrixU().determinant() * svd.matrixV().determinant() < 0) D(2, 2) = -1;
  const Eigen::Matrix3d R = svd.matrixU() * D * svd.matrixV().transpose();
  const double s = var > 0 ? (svd.singularValues().asDiagonal() * D).trace() / var : 1.0;
  const Eigen::Vector3d t = md - s * R * ms;
  Similarity out;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out.R[3 * r + c] = R(r, c);
  out.scale = s;
  for (int k = 0; k < 3; ++k) out.t[k] = t[k];
  return out;
}

Vec3 apply(const Similarity& T, const Vec3& p) {
  float a[3] = {p.x, p.y, p.z}, b[3];
  T.apply(a, 1, b);
  return {b[0], b[1], b[2]};
}
Vec3 apply_inverse(const Similarity& T, const Vec3& p) {
  float a[3] = {p.x, p.y, p.z}, b[3];
  T.apply_inverse(a, 1, b);
  return {b[0], b[1], b[2]};
}

double median_in_place(std::vector<double>& v) {
  if (v.empty()) return 0;
  std::nth_element(v.begin(), v.begin() + long(v.size() / 2), v.end());
  return v[v.size() / 2];
}

// One similarity ICP step: closest points both ways, pairs farther than 2.5x the median dropped. Returns the
// trimmed mean distance in template units.
double icp_step(Similarity& T, const std::vector<Vec3>& tpl, const MeshBVH& tpl_bvh, const std::vector<Vec3>& usr,
                const MeshBVH& usr_bvh, bool update) {
  std::vector<Vec3> src, dst;
  std::vector<double> dist;
  src.reserve(tpl.size() + usr.size());
  dst.reserve(tpl.size() + usr.size());
  dist.reserve(tpl.size() + usr.size());
  for (const Vec3& p : tpl) {  // template -> user
    const Vec3 q = apply(T, p);
    const float a[3] = {q.x, q.y, q.z};
    const ClosestPoint c = usr_bvh.closest_point(a);
    src.push_back(p);
    dst.push_back({c.point[0], c.point[1], c.point[2]});
    dist.push_back(c.distance / T.scale);
  }
  for (const Vec3& u : usr) {  // user -> template
    const Vec3 q = apply_inverse(T, u);
    const float a[3] = {q.x, q.y, q.z};
    const ClosestPoint c = tpl_bvh.closest_point(a);
    src.push_back({c.point[0], c.point[1], c.point[2]});
    dst.push_back(u);
    dist.push_back(c.distance);
  }
  std::vector<double> sorted = dist;
  const double cut = 2.5 * std::max(median_in_place(sorted), 1e-6);
  std::vector<Vec3> s2, d2;
  for (size_t i = 0; i < dist.size(); ++i)
    if (dist[i] <= cut) s2.push_back(src[i]), d2.push_back(dst[i]);
  if (s2.size() < 16) return std::numeric_limits<double>::infinity();
  if (update) T = umeyama(s2, d2);
  // The score: the mean of the closest 90 % (a fixed share, so that candidates compare fairly).
  std::sort(sorted.begin(), sorted.end());
  const size_t keep = std::max<size_t>(1, sorted.size() * 9 / 10);
  return std::accumulate(sorted.begin(), sorted.begin() + long(keep), 0.0) / double(keep);
}

// One point-to-plane step (linearised: a small rotation and scale about the pairs' centre, a translation): template
// points to their closest points on the user's mesh, distances along the user's face normals. It settles a round
// head's turn about its vertical in a few steps, where point-to-point ICP slides there for a hundred.
void plane_step(Similarity& T, const std::vector<Vec3>& tpl, const MeshBVH& usr_bvh, const Mesh& sub) {
  std::vector<Eigen::Vector3d> xs, qs, ns;
  std::vector<double> dist;
  for (const Vec3& p : tpl) {
    const Vec3 x = apply(T, p);
    const float a[3] = {x.x, x.y, x.z};
    const ClosestPoint c = usr_bvh.closest_point(a);
    if (c.face < 0) continue;
    float n[3];
    triangle_normal(sub, size_t(c.face), n);
    xs.emplace_back(x.x, x.y, x.z);
    qs.emplace_back(c.point[0], c.point[1], c.point[2]);
    ns.emplace_back(n[0], n[1], n[2]);
    dist.push_back(c.distance);
  }
  std::vector<double> sorted = dist;
  const double cut = 2.5 * std::max(median_in_place(sorted), 1e-9);
  Eigen::Vector3d c0 = Eigen::Vector3d::Zero();
  size_t m = 0;
  for (size_t i = 0; i < xs.size(); ++i)
    if (dist[i] <= cut) c0 += xs[i], ++m;
  if (m < 16) return;
  c0 /= double(m);
  Eigen::Matrix<double, 7, 7> A = Eigen::Matrix<double, 7, 7>::Zero();
  Eigen::Matrix<double, 7, 1> b = Eigen::Matrix<double, 7, 1>::Zero();
  for (size_t i = 0; i < xs.size(); ++i) {
    if (dist[i] > cut) continue;
    const Eigen::Vector3d d = xs[i] - c0;
    Eigen::Matrix<double, 7, 1> J;
    J << d.cross(ns[i]), ns[i], d.dot(ns[i]);
    const double r = (xs[i] - qs[i]).dot(ns[i]);
    A += J * J.transpose();
    b -= J * r;
  }
  const Eigen::Matrix<double, 7, 1> delta = (A + 1e-9 * Eigen::Matrix<double, 7, 7>::Identity()).ldlt().solve(b);
  const Eigen::Vector3d w = delta.head<3>(), tau = delta.segment<3>(3);
  const double sigma = delta[6], angle = w.norm();
  const Eigen::Matrix3d Rw =
      angle > 0 ? Eigen::AngleAxisd(angle, w / angle).toRotationMatrix() : Eigen::Matrix3d::Identity();
  Eigen::Matrix3d R;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) R(r, c) = T.R[3 * r + c];
  const Eigen::Vector3d t(T.t[0], T.t[1], T.t[2]);
  // x' = c0 + (1 + sigma) Rw (x - c0) + tau, x = s R p + t.
  const Eigen::Matrix3d R2 = Rw * R;
  const Eigen::Vector3d t2 = c0 + (1 + sigma) * Rw * (t - c0) + tau;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) T.R[3 * r + c] = R2(r, c);
  T.scale *= 1 + sigma;
  for (int k = 0; k < 3; ++k) T.t[k] = t2[k];
}

// The rotation (user -> template axes) of a candidate: the mesh's up axis to +Z, then a turn of `step` x 30
// degrees about +Z (a head is round enough that ICP from a start 45 degrees off can settle in the wrong turn).
constexpr int kTurns = 12;
// A head is upright within this much (degrees) of its up axis: a candidate the ICP tipped further (a round shape
// rolls the template over: Suzanne's ears pulled it 45 degrees) is not kept.
constexpr double kMaxTilt = 35.0;
// With a facing hint (HeadFitOptions::facing): candidates facing within kFacingCone degrees of it are preferred
// while their fit error is within kFacingSlack times the best candidate's.
constexpr double kFacingCone = 30.0;
constexpr double kFacingSlack = 1.5;

// Degrees between our head's up (+Z in the template frame) carried into the user's frame and its up axis.
double tilt_degrees(const Similarity& T, int up_axis) {
  return std::acos(std::clamp(T.R[3 * up_axis + 2], -1.0, 1.0)) * 180.0 / M_PI;
}

// Whether our face (-Y in the template frame: -(column 1 of R) in the user's) looks within kFacingCone of the
// hint; true without a hint (all zero).
bool faces_hint(const Similarity& T, const float* facing) {
  const double n = std::sqrt(double(facing[0]) * facing[0] + double(facing[1]) * facing[1] + double(facing[2]) * facing[2]);
  if (!(n > 0)) return true;
  const double cosine = -(T.R[1] * facing[0] + T.R[4] * facing[1] + T.R[7] * facing[2]) / n;
  return cosine >= std::cos(kFacingCone * M_PI / 180.0);
}
Eigen::Matrix3d candidate_rotation(char up, int step) {
  Eigen::Matrix3d U;
  if (up == 'y')
    U << 1, 0, 0, 0, 0, -1, 0, 1, 0;  // (x, y, z) -> (x, -z, y): +Y up, face +Z -> +Z up, face -Y
  else
    U.setIdentity();
  const double a = 2 * M_PI / kTurns * step;
  Eigen::Matrix3d Z;
  Z << std::cos(a), -std::sin(a), 0, std::sin(a), std::cos(a), 0, 0, 0, 1;
  return Z * U;
}

}  // namespace

UserHead UserHead::fit(const Mesh& mesh, const Head& templ, const HeadFitOptions& o) {
  mesh.validate("head mesh");
  const size_t F = mesh.num_faces();
  if (F < 64) throw std::invalid_argument("head mesh: " + std::to_string(F) + " triangles cannot be a head (at least 64)");
  if (F > 5000000)
    throw std::invalid_argument("head mesh: " + std::to_string(F) + " triangles (at most 5,000,000: decimate it first)");
  for (float v : mesh.vertices)
    if (!std::isfinite(v)) throw std::invalid_argument("head mesh: a vertex coordinate is not finite");
  if (!o.skin_faces.empty() && o.skin_faces.size() != F)
    throw std::invalid_argument("head fit: skin_faces has " + std::to_string(o.skin_faces.size()) + " entries, the mesh " +
                                std::to_string(F) + " faces");
  if (o.units != "auto" && o.units != "m" && o.units != "cm" && o.units != "mm")
    throw std::invalid_argument("head fit: units must be auto, m, cm or mm (got '" + o.units + "')");
  if (o.up != "auto" && o.up != "z" && o.up != "y")
    throw std::invalid_argument("head fit: up must be auto, z or y (got '" + o.up + "')");
  report(o, "preparing", 0);

  // Candidate skin faces and their area.
  std::vector<uint8_t> skin(F, 1);
  if (!o.skin_faces.empty()) skin = o.skin_faces;
  double area = 0;
  for (size_t f = 0; f < F; ++f)
    if (skin[f]) area += triangle_area(mesh, f);
  if (!(area > 0)) throw std::invalid_argument("head mesh: the skin faces have no area");

  const Mesh& tm = templ.mesh();
  const double t_diag = bbox_diagonal(tm.vertices);
  // Template samples for the ICP: every k-th vertex.
  std::vector<Vec3> tpl_pts;
  for (size_t v = 0; v < tm.num_vertices(); v += std::max<size_t>(1, tm.num_vertices() / 2500))
    tpl_pts.push_back({tm.vertices[3 * v], tm.vertices[3 * v + 1], tm.vertices[3 * v + 2]});

  // Every upright candidate after its ICP: the best fit wins, or with a facing hint the best of those that face
  // it among the fits within kFacingSlack of the best (a shape alone can mistake a wide head's ears for its face).
  struct Candidate {
    Similarity T;
    double err;
    char up;
    bool body;
    size_t region;
  };
  std::vector<Candidate> candidates;
  std::vector<std::vector<uint8_t>> regions;
  const std::vector<char> ups = o.up == "auto" ? std::vector<char>{'z', 'y'} : std::vector<char>{o.up[0]};
  int tried = 0;
  for (char up : ups) {
    // The mesh's up axis in its own coordinates, and whether it is a full body (much taller than wide).
    const int up_axis = up == 'y' ? 1 : 2;
    float lo[3], hi[3];
    face_bbox(mesh, skin, lo, hi);
    const double height = hi[up_axis] - lo[up_axis];
    double width = 0;
    for (int k = 0; k < 3; ++k)
      if (k != up_axis) width = std::max(width, double(hi[k] - lo[k]));
    std::vector<uint8_t> region = skin;
    const bool body = width > 0 && height > 2.2 * width;
    if (body)  // the head: the top 14 % of the body
      for (size_t f = 0; f < F; ++f)
        if (region[f] && face_centroid(mesh, f)[up_axis] < hi[up_axis] - 0.14 * height) region[f] = 0;
    Mesh sub = submesh(mesh, region);
    if (sub.num_faces() < 32) continue;
    regions.push_back(region);
    const MeshBVH usr_bvh(sub);
    const std::vector<Vec3> usr_pts = sample_surface(sub, 2500, 7);
    float slo[3], shi[3];
    face_bbox(sub, std::vector<uint8_t>(sub.num_faces(), 1), slo, shi);
    const double u_diag = std::sqrt(double(shi[0] - slo[0]) * (shi[0] - slo[0]) + double(shi[1] - slo[1]) * (shi[1] - slo[1]) +
                                    double(shi[2] - slo[2]) * (shi[2] - slo[2]));
    if (!(u_diag > 0)) continue;
    const double s0 = u_diag / t_diag;  // template metres -> mesh units (the ICP refines it)
    for (int quarter = 0; quarter < kTurns; ++quarter) {
      report(o, "orientation", double(tried++) / double(kTurns * ups.size()));
      // user = s R^T (template) + t, with R the candidate's user -> template rotation.
      const Eigen::Matrix3d Rc = candidate_rotation(up, quarter).transpose();
      Similarity T;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) T.R[3 * r + c] = Rc(r, c);
      T.scale = s0;
      float tlo[3], thi[3];
      face_bbox(tm, std::vector<uint8_t>(tm.num_faces(), 1), tlo, thi);
      const Vec3 tc{0.5f * (tlo[0] + thi[0]), 0.5f * (tlo[1] + thi[1]), 0.5f * (tlo[2] + thi[2])};
      const Vec3 mc = apply(T, tc);
      T.t[0] = 0.5 * (slo[0] + shi[0]) - mc.x, T.t[1] = 0.5 * (slo[1] + shi[1]) - mc.y, T.t[2] = 0.5 * (slo[2] + shi[2]) - mc.z;
      double err = 0;
      for (int it = 0; it < 8; ++it) err = icp_step(T, tpl_pts, templ.bvh(), usr_pts, usr_bvh, true);
      err = icp_step(T, tpl_pts, templ.bvh(), usr_pts, usr_bvh, false);
      if (std::isfinite(err) && tilt_degrees(T, up_axis) <= kMaxTilt)
        candidates.push_back({T, err, up, body, regions.size() - 1});
    }
  }
  if (candidates.empty())
    throw std::invalid_argument("head mesh: no upright orientation of our head fits it (is it a head, with +Z or +Y up?)");
  const Candidate* pick = &candidates[0];
  for (const Candidate& c : candidates)
    if (c.err < pick->err) pick = &c;
  if (o.facing[0] != 0 || o.facing[1] != 0 || o.facing[2] != 0) {
    const double best_err = pick->err;
    const Candidate* facing = nullptr;
    for (const Candidate& c : candidates)
      if (faces_hint(c.T, o.facing) && c.err <= kFacingSlack * best_err && (!facing || c.err < facing->err)) facing = &c;
    if (facing) pick = facing;
  }
  const bool keep_facing = faces_hint(pick->T, o.facing);  // (no hint: always true)
  HeadRegistration best_reg;
  best_reg.to_user = pick->T;
  best_reg.up = std::string(1, pick->up);
  best_reg.body = pick->body;
  const std::vector<uint8_t>& best_region = regions[pick->region];

  // Refine the best orientation.
  Mesh sub = submesh(mesh, best_region);
  const MeshBVH usr_bvh(sub);
  const std::vector<Vec3> usr_pts = sample_surface(sub, 4000, 11);
  HeadRegistration reg = best_reg;
  // Point-to-point ICP slides slowly along a round head's turn about its vertical: point-to-plane steps settle it.
  const int best_up_axis = best_reg.up == "y" ? 1 : 2;
  for (int it = 0; it < o.rigid_iterations; ++it) {
    report(o, "rigid", double(it) / std::max(1, o.rigid_iterations));
    const Similarity before = reg.to_user;
    plane_step(reg.to_user, tpl_pts, usr_bvh, sub);
    if (tilt_degrees(reg.to_user, best_up_axis) > kMaxTilt || (keep_facing && !faces_hint(reg.to_user, o.facing))) {
      reg.to_user = before;  // rolling over or turning away from the hint: keep the last pose that did neither
      break;
    }
    double change = std::fabs(reg.to_user.scale / before.scale - 1);
    for (int k = 0; k < 9; ++k) change = std::max(change, std::fabs(reg.to_user.R[k] - before.R[k]));
    if (change < 1e-6) break;
  }
  reg.rigid_residual = icp_step(reg.to_user, tpl_pts, templ.bvh(), usr_pts, usr_bvh, false);
  {
    double sum = 0;
    size_t count = 0;
    const std::vector<float>& tn = templ.vertex_normals();
    for (size_t f = 0; f < templ.num_scalp_faces(); f += 2) {
      const size_t v = size_t(tm.faces[3 * f]);
      float q[3];
      reg.to_user.apply(&tm.vertices[3 * v], 1, q);
      const ClosestPoint c = usr_bvh.closest_point(q);
      if (c.face < 0) continue;
      float un[3];
      triangle_normal(sub, size_t(c.face), un);
      double dot = 0;
      for (int r = 0; r < 3; ++r)
        dot += (reg.to_user.R[3 * r] * tn[3 * v] + reg.to_user.R[3 * r + 1] * tn[3 * v + 1] +
                reg.to_user.R[3 * r + 2] * tn[3 * v + 2]) * un[r];
      sum += std::acos(std::clamp(dot, -1.0, 1.0)) * 180.0 / M_PI;
      ++count;
    }
    reg.normal_deviation = count ? sum / double(count) : 180.0;
  }
  const double s = reg.to_user.scale;
  if (o.units != "auto") {
    reg.units = o.units;
  } else {
    // Our head is an average adult's: a scale near 1, 100 or 1000 names the mesh's unit.
    reg.units = "scaled";
    for (const auto& [u, f] : {std::pair<const char*, double>{"m", 1.0}, {"cm", 100.0}, {"mm", 1000.0}})
      if (s > 0.6 * f && s < 1.6 * f) reg.units = u;
  }

  // The deformation graph (template frame): nodes by farthest-point sampling of the template's vertices.
  report(o, "non-rigid", 0);
  reg.field = fit_displacement(tm, templ.vertex_normals(), reg.to_user, sub, usr_bvh, o, [&](double d) {
    report(o, "non-rigid", d);
  });

  UserHead h;
  h.mesh_ = mesh;
  h.reg_ = reg;
  h.templ_mesh_ = std::make_shared<Mesh>(tm);
  h.finish(templ);
  // The user's scalp: faces whose closest point on the deformed template is on its scalp, near it and facing
  // the same way.
  report(o, "scalp", 0);
  h.scalp_ = transfer_scalp(mesh, best_region, h.reg_.to_user, h.deformed_template_, tm, templ.num_scalp_faces());
  h.index_scalp();
  if (h.num_scalp_faces() == 0) throw std::invalid_argument("head mesh: no part of it lies where our head's scalp does");
  // Residual: the deformed template's scalp vertices to the user's mesh (user units).
  std::vector<double> res;
  for (size_t f = 0; f < templ.num_scalp_faces(); f += 3) {
    const int32_t v = tm.faces[3 * f];
    float p[3];
    h.reg_.to_user_frame(&tm.vertices[3 * size_t(v)], 1, p);
    res.push_back(usr_bvh.closest_point(p).distance);
  }
  std::sort(res.begin(), res.end());
  h.reg_.residual_median = res.empty() ? 0 : res[res.size() / 2];
  h.reg_.residual_p95 = res.empty() ? 0 : res[size_t(0.95 * double(res.size() - 1))];
  // Plausibility: a head matches ours to well within a centimetre over its scalp, and has a scalp of a head's size.
  const double fit_cm = 100 * h.reg_.residual_p95 / s, scalp_ratio = h.scalp_area() / (s * s) / templ.scalp_area();
  if (h.reg_.normal_deviation > 25)
    throw std::invalid_argument("head mesh: it does not look like a head: its surface turns unlike a head's (" +
                                std::to_string(int(h.reg_.normal_deviation)) +
                                " degrees from our scalp's normals on average; a head, even a round cartoon one, "
                                "stays under 25)");
  if (fit_cm > 1.5)
    throw std::invalid_argument("head mesh: it does not look like a head: our head's scalp fits it only to " +
                                std::to_string(fit_cm).substr(0, 4) + " cm (95th percentile; a head fits to < 1.5 cm)");
  if (scalp_ratio < 0.4)
    throw std::invalid_argument("head mesh: only " + std::to_string(int(100 * scalp_ratio)) +
                                " % of a scalp found on it (is it a whole head, and is the skin selection right?)");
  report(o, "done", 1);
  return h;
}

}  // namespace perm
