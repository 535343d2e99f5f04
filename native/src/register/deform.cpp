// Mesh helpers, the deformation graph and the scalp transfer of the head fit (register_detail.h).
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <unordered_map>

#include "perm/bvh.h"
#include "register_detail.h"

namespace perm::register_detail {

namespace {
const float* vtx(const Mesh& m, int32_t v) { return &m.vertices[3 * size_t(v)]; }
}  // namespace

double triangle_area(const Mesh& m, size_t f) {
  const float *a = vtx(m, m.faces[3 * f]), *b = vtx(m, m.faces[3 * f + 1]), *c = vtx(m, m.faces[3 * f + 2]);
  const double u[3] = {double(b[0]) - a[0], double(b[1]) - a[1], double(b[2]) - a[2]};
  const double w[3] = {double(c[0]) - a[0], double(c[1]) - a[1], double(c[2]) - a[2]};
  const double x = u[1] * w[2] - u[2] * w[1], y = u[2] * w[0] - u[0] * w[2], z = u[0] * w[1] - u[1] * w[0];
  return 0.5 * std::sqrt(x * x + y * y + z * z);
}

void triangle_normal(const Mesh& m, size_t f, float n[3]) {
  const float *a = vtx(m, m.faces[3 * f]), *b = vtx(m, m.faces[3 * f + 1]), *c = vtx(m, m.faces[3 * f + 2]);
  const double u[3] = {double(b[0]) - a[0], double(b[1]) - a[1], double(b[2]) - a[2]};
  const double w[3] = {double(c[0]) - a[0], double(c[1]) - a[1], double(c[2]) - a[2]};
  double x = u[1] * w[2] - u[2] * w[1], y = u[2] * w[0] - u[0] * w[2], z = u[0] * w[1] - u[1] * w[0];
  const double l = std::sqrt(x * x + y * y + z * z);
  if (l > 0) x /= l, y /= l, z /= l;
  n[0] = float(x), n[1] = float(y), n[2] = float(z);
}

std::array<float, 3> face_centroid(const Mesh& m, size_t f) {
  std::array<float, 3> c{};
  for (int k = 0; k < 3; ++k)
    c[size_t(k)] = (vtx(m, m.faces[3 * f])[k] + vtx(m, m.faces[3 * f + 1])[k] + vtx(m, m.faces[3 * f + 2])[k]) / 3.f;
  return c;
}

double bbox_diagonal(const std::vector<float>& v) {
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t i = 0; i + 2 < v.size(); i += 3)
    for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], v[i + size_t(k)]), hi[k] = std::max(hi[k], v[i + size_t(k)]);
  double s = 0;
  for (int k = 0; k < 3; ++k) s += double(hi[k] - lo[k]) * (hi[k] - lo[k]);
  return std::sqrt(s);
}

void face_bbox(const Mesh& m, const std::vector<uint8_t>& mask, float lo[3], float hi[3]) {
  for (int k = 0; k < 3; ++k) lo[k] = INFINITY, hi[k] = -INFINITY;
  for (size_t f = 0; f < m.num_faces(); ++f) {
    if (!mask[f]) continue;
    for (int j = 0; j < 3; ++j) {
      const float* p = vtx(m, m.faces[3 * f + size_t(j)]);
      for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], p[k]), hi[k] = std::max(hi[k], p[k]);
    }
  }
}

Mesh submesh(const Mesh& m, const std::vector<uint8_t>& mask) {
  Mesh out;
  std::vector<int32_t> remap(m.num_vertices(), -1);
  for (size_t f = 0; f < m.num_faces(); ++f) {
    if (!mask[f] || !(triangle_area(m, f) > 0)) continue;
    for (int j = 0; j < 3; ++j) {
      const int32_t v = m.faces[3 * f + size_t(j)];
      if (remap[size_t(v)] < 0) {
        remap[size_t(v)] = int32_t(out.num_vertices());
        out.vertices.insert(out.vertices.end(), vtx(m, v), vtx(m, v) + 3);
      }
      out.faces.push_back(remap[size_t(v)]);
    }
  }
  return out;
}

double next_uniform(uint64_t& state) {
  uint64_t x = (state += 0x9E3779B97F4A7C15ull);
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  x ^= x >> 31;
  return double(x >> 11) * (1.0 / 9007199254740992.0);
}

std::vector<Vec3> sample_surface(const Mesh& m, size_t n, uint64_t seed) {
  std::vector<double> cdf(m.num_faces());
  double total = 0;
  for (size_t f = 0; f < m.num_faces(); ++f) cdf[f] = (total += triangle_area(m, f));
  std::vector<Vec3> out;
  if (!(total > 0)) return out;
  uint64_t st = seed;
  out.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    size_t f = size_t(std::upper_bound(cdf.begin(), cdf.end(), next_uniform(st) * total) - cdf.begin());
    f = std::min(f, m.num_faces() - 1);
    const double r = std::sqrt(next_uniform(st)), t = next_uniform(st);
    const double w0 = 1 - r, w1 = r * (1 - t), w2 = r * t;
    const float *a = vtx(m, m.faces[3 * f]), *b = vtx(m, m.faces[3 * f + 1]), *c = vtx(m, m.faces[3 * f + 2]);
    out.push_back({float(w0 * a[0] + w1 * b[0] + w2 * c[0]), float(w0 * a[1] + w1 * b[1] + w2 * c[1]),
                   float(w0 * a[2] + w1 * b[2] + w2 * c[2])});
  }
  return out;
}

// ---- the deformation graph -------------------------------------------------------------------------------------

namespace {

double d2(const float* a, const float* b) {
  const double x = double(a[0]) - b[0], y = double(a[1]) - b[1], z = double(a[2]) - b[2];
  return x * x + y * y + z * z;
}

// Normalised Gaussian weights of point p over the nodes (#K*3), sigma; the nearest node alone dominates far away.
void node_weights(const float* p, const std::vector<float>& nodes, double sigma, std::vector<double>& w) {
  const size_t K = nodes.size() / 3;
  w.resize(K);
  double dmin = std::numeric_limits<double>::infinity();
  for (size_t k = 0; k < K; ++k) dmin = std::min(dmin, w[k] = d2(p, &nodes[3 * k]));
  double sum = 0;
  for (size_t k = 0; k < K; ++k) sum += (w[k] = std::exp(-(w[k] - dmin) / (2 * sigma * sigma)));
  for (double& x : w) x /= sum;
}

}  // namespace

DisplacementGrid fit_displacement(const Mesh& tm, const std::vector<float>& tn, const Similarity& T, const Mesh& sub,
                                  const MeshBVH& usr_bvh, const HeadFitOptions& o,
                                  const std::function<void(double)>& progress) {
  const size_t V = tm.num_vertices();
  const size_t K = size_t(std::clamp(o.nodes, 16, 2000));
  // Nodes: farthest-point sampling from vertex 0.
  std::vector<float> nodes;
  std::vector<double> far(V, std::numeric_limits<double>::infinity());
  size_t next = 0;
  for (size_t k = 0; k < K; ++k) {
    nodes.insert(nodes.end(), vtx(tm, int32_t(next)), vtx(tm, int32_t(next)) + 3);
    size_t arg = 0;
    double best = -1;
    for (size_t v = 0; v < V; ++v) {
      far[v] = std::min(far[v], d2(vtx(tm, int32_t(v)), &nodes[3 * k]));
      if (far[v] > best) best = far[v], arg = v;
    }
    next = arg;
  }
  double spacing = 0;
  for (size_t k = 0; k < K; ++k) {
    double m = std::numeric_limits<double>::infinity();
    for (size_t l = 0; l < K; ++l)
      if (l != k) m = std::min(m, d2(&nodes[3 * k], &nodes[3 * l]));
    spacing += std::sqrt(m) / double(K);
  }
  const double sigma = 1.5 * spacing;
  // Samples: every k-th template vertex with its weights (truncated below 1e-4 of the row).
  std::vector<size_t> samples;
  for (size_t v = 0; v < V; v += std::max<size_t>(1, V / 4000)) samples.push_back(v);
  const size_t S = samples.size();
  Eigen::MatrixXd W = Eigen::MatrixXd::Zero(Eigen::Index(S), Eigen::Index(K));
  std::vector<double> w;
  for (size_t i = 0; i < S; ++i) {
    node_weights(vtx(tm, int32_t(samples[i])), nodes, sigma, w);
    for (size_t k = 0; k < K; ++k)
      if (w[k] > 1e-4) W(Eigen::Index(i), Eigen::Index(k)) = w[k];
  }
  // The smoothness graph: each node to its 8 nearest.
  Eigen::MatrixXd L = Eigen::MatrixXd::Zero(Eigen::Index(K), Eigen::Index(K));
  for (size_t k = 0; k < K; ++k) {
    std::vector<std::pair<double, size_t>> nb;
    for (size_t l = 0; l < K; ++l)
      if (l != k) nb.push_back({d2(&nodes[3 * k], &nodes[3 * l]), l});
    std::partial_sort(nb.begin(), nb.begin() + long(std::min<size_t>(8, nb.size())), nb.end());
    for (size_t j = 0; j < std::min<size_t>(8, nb.size()); ++j) {
      const Eigen::Index a = Eigen::Index(k), b = Eigen::Index(nb[j].second);
      L(a, a) += 1, L(b, b) += 1, L(a, b) -= 1, L(b, a) -= 1;
    }
  }
  const Eigen::MatrixXd WtW = W.transpose() * W;
  const double data_scale = WtW.trace() / double(K);
  Eigen::MatrixXd offsets = Eigen::MatrixXd::Zero(Eigen::Index(K), 3);
  // Rotation of user normals into the template frame: R^T.
  auto to_template_dir = [&](const float* n, float out[3]) {
    for (int c = 0; c < 3; ++c) out[c] = float(T.R[c] * n[0] + T.R[3 + c] * n[1] + T.R[6 + c] * n[2]);
  };
  const int iters = std::max(1, o.nonrigid_iterations);
  for (int it = 0; it < iters; ++it) {
    progress(double(it) / iters);
    const Eigen::MatrixXd disp = W * offsets;  // S x 3, the current displacement of every sample
    Eigen::MatrixXd target = Eigen::MatrixXd::Zero(Eigen::Index(S), 3);
    std::vector<double> row_w(S, 0.0);
#pragma omp parallel for schedule(dynamic, 64)
    for (long long ii = 0; ii < (long long)S; ++ii) {
      const size_t i = size_t(ii);
      const float* p = vtx(tm, int32_t(samples[i]));
      float q[3] = {float(p[0] + disp(Eigen::Index(i), 0)), float(p[1] + disp(Eigen::Index(i), 1)),
                    float(p[2] + disp(Eigen::Index(i), 2))};
      float qu[3];
      T.apply(q, 1, qu);
      const ClosestPoint c = usr_bvh.closest_point(qu);
      if (c.face < 0) continue;
      float ct[3];
      T.apply_inverse(c.point, 1, ct);
      const double dist = std::sqrt(d2(ct, q));
      float fn[3], fnt[3];
      triangle_normal(sub, size_t(c.face), fn);
      to_template_dir(fn, fnt);
      const float* vn = &tn[3 * samples[i]];
      const double facing = double(fnt[0]) * vn[0] + double(fnt[1]) * vn[1] + double(fnt[2]) * vn[2];
      if (dist > 0.03 || facing < 0.3) continue;  // no reliable counterpart (the neck, a hole, the far side)
      for (int k = 0; k < 3; ++k) target(Eigen::Index(i), k) = double(ct[k]) - p[k];
      row_w[i] = 1.0;
    }
    // Weighted least squares: min sum_i row_w (W_i t - target_i)^2 + lambda |L t|... as normal equations.
    Eigen::MatrixXd A = Eigen::MatrixXd::Zero(Eigen::Index(K), Eigen::Index(K));
    Eigen::MatrixXd b = Eigen::MatrixXd::Zero(Eigen::Index(K), 3);
    for (size_t i = 0; i < S; ++i) {
      if (row_w[i] == 0) continue;
      const Eigen::RowVectorXd wi = W.row(Eigen::Index(i));
      A.noalias() += wi.transpose() * wi;
      b.noalias() += wi.transpose() * target.row(Eigen::Index(i));
    }
    const double lambda = data_scale * 2.0 * std::pow(0.5, it);  // stiff first, then softer
    A += lambda * L + 1e-6 * data_scale * Eigen::MatrixXd::Identity(Eigen::Index(K), Eigen::Index(K));
    offsets = A.ldlt().solve(b);
  }
  progress(1.0);
  // Sample the field on a grid around the template: 1 cm cells, 15 cm beyond its box.
  DisplacementGrid g;
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t v = 0; v < V; ++v)
    for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], vtx(tm, int32_t(v))[k]), hi[k] = std::max(hi[k], vtx(tm, int32_t(v))[k]);
  g.cell = 0.01f;
  for (int k = 0; k < 3; ++k) g.origin[k] = lo[k] - 0.15f;
  g.nx = int(std::ceil((hi[0] - lo[0] + 0.3f) / g.cell)) + 1;
  g.ny = int(std::ceil((hi[1] - lo[1] + 0.3f) / g.cell)) + 1;
  g.nz = int(std::ceil((hi[2] - lo[2] + 0.3f) / g.cell)) + 1;
  g.d.assign(size_t(g.nx) * size_t(g.ny) * size_t(g.nz) * 3, 0.f);
#pragma omp parallel for schedule(static)
  for (int z = 0; z < g.nz; ++z) {
    std::vector<double> ww;
    for (int y = 0; y < g.ny; ++y)
      for (int x = 0; x < g.nx; ++x) {
        const float p[3] = {g.origin[0] + g.cell * float(x), g.origin[1] + g.cell * float(y), g.origin[2] + g.cell * float(z)};
        node_weights(p, nodes, sigma, ww);
        const size_t gi = (size_t(z) * size_t(g.ny) + size_t(y)) * size_t(g.nx) + size_t(x);
        for (int k = 0; k < 3; ++k) {
          double acc = 0;
          for (size_t n = 0; n < K; ++n) acc += ww[n] * offsets(Eigen::Index(n), k);
          g.d[3 * gi + size_t(k)] = float(acc);
        }
      }
  }
  return g;
}

std::vector<uint8_t> transfer_scalp(const Mesh& user, const std::vector<uint8_t>& region, const Similarity& T,
                                    const std::vector<float>& deformed, const Mesh& tm, size_t scalp_faces) {
  Mesh dt;
  dt.vertices = deformed;
  dt.faces = tm.faces;
  const MeshBVH bvh(dt);
  std::vector<uint8_t> out(user.num_faces(), 0);
#pragma omp parallel for schedule(dynamic, 256)
  for (long long ff = 0; ff < (long long)user.num_faces(); ++ff) {
    const size_t f = size_t(ff);
    if (!region[f] || !(triangle_area(user, f) > 0)) continue;
    const std::array<float, 3> c = face_centroid(user, f);
    float q[3];
    T.apply_inverse(c.data(), 1, q);
    const ClosestPoint cp = bvh.closest_point(q, 0.01f);
    if (cp.face < 0 || size_t(cp.face) >= scalp_faces || cp.distance > 0.01f) continue;
    float un[3], dn[3];
    triangle_normal(user, f, un);
    triangle_normal(dt, size_t(cp.face), dn);
    double facing = 0;
    for (int k = 0; k < 3; ++k)
      facing += (T.R[k] * un[0] + T.R[3 + k] * un[1] + T.R[6 + k] * un[2]) * dn[k];  // R^T un . dn
    if (facing > 0.3) out[f] = 1;
  }
  return out;
}

}  // namespace perm::register_detail
