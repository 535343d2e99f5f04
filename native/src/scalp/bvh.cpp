// MeshBVH and SdfGrid (perm/bvh.h).
#include "perm/bvh.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <stdexcept>
#include <utility>

namespace perm {
namespace {

inline void sub(const float* a, const float* b, float* o) { o[0] = a[0] - b[0]; o[1] = a[1] - b[1]; o[2] = a[2] - b[2]; }
inline float dot(const float* a, const float* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
inline void cross(const float* a, const float* b, float* o) {
  o[0] = a[1] * b[2] - a[2] * b[1];
  o[1] = a[2] * b[0] - a[0] * b[2];
  o[2] = a[0] * b[1] - a[1] * b[0];
}
inline void normalize(float* a) {
  const float n = std::sqrt(dot(a, a));
  if (n > 0) { a[0] /= n; a[1] /= n; a[2] /= n; }
}

// Squared distance from p to the box [lo, hi].
inline float box_dist2(const float* p, const float* lo, const float* hi) {
  float d2 = 0;
  for (int k = 0; k < 3; ++k) {
    const float d = std::max({lo[k] - p[k], 0.0f, p[k] - hi[k]});
    d2 += d * d;
  }
  return d2;
}

// Slab test; returns entry t or +inf when the ray misses the box within (t0, t1).
inline float box_hit(const float* o, const float* inv, const float* lo, const float* hi, float t0, float t1) {
  for (int k = 0; k < 3; ++k) {
    float ta = (lo[k] - o[k]) * inv[k], tb = (hi[k] - o[k]) * inv[k];
    if (ta > tb) std::swap(ta, tb);
    t0 = ta > t0 ? ta : t0;
    t1 = tb < t1 ? tb : t1;
    if (!(t0 <= t1)) return INFINITY;
  }
  return t0;
}

// Moller-Trumbore in double for robustness near edges. Returns t or -1.
inline double tri_hit(const float* o, const float* d, const float* a, const float* b, const float* c, double* b1,
                      double* b2) {
  const double e1[3] = {double(b[0]) - a[0], double(b[1]) - a[1], double(b[2]) - a[2]};
  const double e2[3] = {double(c[0]) - a[0], double(c[1]) - a[1], double(c[2]) - a[2]};
  const double p[3] = {d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0]};
  const double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
  if (std::fabs(det) < 1e-30) return -1;
  const double inv = 1.0 / det;
  const double s[3] = {double(o[0]) - a[0], double(o[1]) - a[1], double(o[2]) - a[2]};
  const double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) * inv;
  if (u < 0 || u > 1) return -1;
  const double q[3] = {s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]};
  const double v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) * inv;
  if (v < 0 || u + v > 1) return -1;
  *b1 = u;
  *b2 = v;
  return (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) * inv;
}

// Closest point on triangle abc to p (Ericson, Real-Time Collision Detection 5.1.5). `region` says which
// feature holds it: 0 face, 1..3 vertex a,b,c, 4 edge ab, 5 edge bc, 6 edge ca.
inline void closest_on_triangle(const float* p, const float* a, const float* b, const float* c, float* out,
                                int* region) {
  float ab[3], ac[3], ap[3];
  sub(b, a, ab); sub(c, a, ac); sub(p, a, ap);
  const float d1 = dot(ab, ap), d2 = dot(ac, ap);
  auto set = [&](const float* q) { out[0] = q[0]; out[1] = q[1]; out[2] = q[2]; };
  if (d1 <= 0 && d2 <= 0) { set(a); *region = 1; return; }
  float bp[3]; sub(p, b, bp);
  const float d3 = dot(ab, bp), d4 = dot(ac, bp);
  if (d3 >= 0 && d4 <= d3) { set(b); *region = 2; return; }
  const float vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const float v = d1 / (d1 - d3);
    for (int k = 0; k < 3; ++k) out[k] = a[k] + v * ab[k];
    *region = 4; return;
  }
  float cp[3]; sub(p, c, cp);
  const float d5 = dot(ab, cp), d6 = dot(ac, cp);
  if (d6 >= 0 && d5 <= d6) { set(c); *region = 3; return; }
  const float vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const float w = d2 / (d2 - d6);
    for (int k = 0; k < 3; ++k) out[k] = a[k] + w * ac[k];
    *region = 6; return;
  }
  const float va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const float w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    for (int k = 0; k < 3; ++k) out[k] = b[k] + w * (c[k] - b[k]);
    *region = 5; return;
  }
  const float denom = 1.0f / (va + vb + vc);
  const float v = vb * denom, w = vc * denom;
  for (int k = 0; k < 3; ++k) out[k] = a[k] + ab[k] * v + ac[k] * w;
  *region = 0;
}

}  // namespace

MeshBVH::MeshBVH(const Mesh& mesh) {
  mesh.validate("MeshBVH mesh");
  if (mesh.num_faces() == 0) throw std::invalid_argument("MeshBVH: mesh has no faces");
  if (mesh.num_faces() > size_t(1) << 30) throw std::invalid_argument("MeshBVH: too many faces");
  vertices_ = mesh.vertices;
  faces_ = mesh.faces;
  const size_t nf = num_faces(), nv = mesh.num_vertices();
  order_.resize(nf);
  std::vector<float> centroids(nf * 3);
  for (size_t f = 0; f < nf; ++f) {
    order_[f] = int32_t(f);
    for (int k = 0; k < 3; ++k)
      centroids[3 * f + k] = (vertices_[3 * faces_[3 * f] + k] + vertices_[3 * faces_[3 * f + 1] + k] +
                              vertices_[3 * faces_[3 * f + 2] + k]) / 3.0f;
  }
  nodes_.reserve(2 * nf / 2 + 8);
  build(0, int32_t(nf), centroids);

  // Pseudo-normals for the sign of the distance.
  face_normals_.assign(nf * 3, 0.0f);
  vertex_normals_.assign(nv * 3, 0.0f);
  edge_normals_.assign(nf * 9, 0.0f);
  std::map<std::pair<int32_t, int32_t>, std::vector<int32_t>> edge_faces;
  for (size_t f = 0; f < nf; ++f) {
    const int32_t* t = &faces_[3 * f];
    float e1[3], e2[3], n[3];
    sub(&vertices_[3 * t[1]], &vertices_[3 * t[0]], e1);
    sub(&vertices_[3 * t[2]], &vertices_[3 * t[0]], e2);
    cross(e1, e2, n);
    normalize(n);
    for (int k = 0; k < 3; ++k) face_normals_[3 * f + k] = n[k];
    for (int c = 0; c < 3; ++c) {
      const float* p = &vertices_[3 * t[c]];
      float u[3], w[3];
      sub(&vertices_[3 * t[(c + 1) % 3]], p, u);
      sub(&vertices_[3 * t[(c + 2) % 3]], p, w);
      const float nu = std::sqrt(dot(u, u)), nw = std::sqrt(dot(w, w));
      const float cosang = (nu > 0 && nw > 0) ? std::clamp(dot(u, w) / (nu * nw), -1.0f, 1.0f) : 1.0f;
      const float angle = std::acos(cosang);
      for (int k = 0; k < 3; ++k) vertex_normals_[3 * t[c] + k] += angle * n[k];
      const int32_t a = t[c], b = t[(c + 1) % 3];
      edge_faces[{std::min(a, b), std::max(a, b)}].push_back(int32_t(f));
    }
  }
  for (size_t f = 0; f < nf; ++f) {
    const int32_t* t = &faces_[3 * f];
    for (int c = 0; c < 3; ++c) {
      const int32_t a = t[c], b = t[(c + 1) % 3];
      float* en = &edge_normals_[9 * f + 3 * c];
      for (int32_t g : edge_faces[{std::min(a, b), std::max(a, b)}])
        for (int k = 0; k < 3; ++k) en[k] += face_normals_[3 * g + k];
      normalize(en);
    }
  }
  for (size_t v = 0; v < nv; ++v) normalize(&vertex_normals_[3 * v]);
}

int32_t MeshBVH::build(int32_t begin, int32_t end, std::vector<float>& centroids) {
  const int32_t index = int32_t(nodes_.size());
  nodes_.push_back(Node{});
  Node node;
  float clo[3] = {INFINITY, INFINITY, INFINITY}, chi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int k = 0; k < 3; ++k) { node.lo[k] = INFINITY; node.hi[k] = -INFINITY; }
  for (int32_t i = begin; i < end; ++i) {
    const int32_t f = order_[i];
    for (int c = 0; c < 3; ++c)
      for (int k = 0; k < 3; ++k) {
        const float x = vertices_[3 * faces_[3 * f + c] + k];
        node.lo[k] = std::min(node.lo[k], x);
        node.hi[k] = std::max(node.hi[k], x);
      }
    for (int k = 0; k < 3; ++k) {
      clo[k] = std::min(clo[k], centroids[3 * f + k]);
      chi[k] = std::max(chi[k], centroids[3 * f + k]);
    }
  }
  const int32_t count = end - begin;
  if (count <= 4) {
    node.first = begin;
    node.count = count;
    nodes_[index] = node;
    return index;
  }
  int axis = 0;
  for (int k = 1; k < 3; ++k)
    if (chi[k] - clo[k] > chi[axis] - clo[axis]) axis = k;
  const int32_t mid = begin + count / 2;
  // Ties broken by face index, so the tree (and every query result) is deterministic.
  std::nth_element(order_.begin() + begin, order_.begin() + mid, order_.begin() + end, [&](int32_t a, int32_t b) {
    const float ca = centroids[3 * a + axis], cb = centroids[3 * b + axis];
    return ca < cb || (ca == cb && a < b);
  });
  build(begin, mid, centroids);
  node.first = build(mid, end, centroids);
  node.count = 0;
  nodes_[index] = node;
  return index;
}

RayHit MeshBVH::raycast(const float origin[3], const float dir[3], float t_min, float t_max) const {
  RayHit best;
  if (nodes_.empty()) return best;
  const float inv[3] = {1.0f / dir[0], 1.0f / dir[1], 1.0f / dir[2]};
  float best_t = t_max;
  int32_t stack[64];
  int sp = 0;
  if (box_hit(origin, inv, nodes_[0].lo, nodes_[0].hi, t_min, best_t) == INFINITY) return best;
  stack[sp++] = 0;
  while (sp > 0) {
    const Node& n = nodes_[stack[--sp]];
    if (n.count > 0) {
      for (int32_t i = n.first; i < n.first + n.count; ++i) {
        const int32_t f = order_[i];
        double b1 = 0, b2 = 0;
        const double t = tri_hit(origin, dir, &vertices_[3 * faces_[3 * f]], &vertices_[3 * faces_[3 * f + 1]],
                                 &vertices_[3 * faces_[3 * f + 2]], &b1, &b2);
        if (t > t_min && t < best_t) {
          best_t = float(t);
          best.t = float(t);
          best.face = f;
          best.b1 = float(b1);
          best.b2 = float(b2);
        }
      }
      continue;
    }
    const int32_t left = int32_t(&n - nodes_.data()) + 1, right = n.first;
    const float tl = box_hit(origin, inv, nodes_[left].lo, nodes_[left].hi, t_min, best_t);
    const float tr = box_hit(origin, inv, nodes_[right].lo, nodes_[right].hi, t_min, best_t);
    // Push the farther child first so the nearer one is visited first.
    if (tl <= tr) {
      if (tr != INFINITY) stack[sp++] = right;
      if (tl != INFINITY) stack[sp++] = left;
    } else {
      if (tl != INFINITY) stack[sp++] = left;
      if (tr != INFINITY) stack[sp++] = right;
    }
  }
  return best;
}

void MeshBVH::raycast(const float* origins, const float* dirs, size_t n, RayHit* hits) const {
#pragma omp parallel for schedule(dynamic, 256)
  for (long long i = 0; i < (long long)n; ++i) hits[i] = raycast(origins + 3 * i, dirs + 3 * i);
}

void MeshBVH::closest_search(const float p[3], float& best_d2, int32_t& best_face, float* best_point) const {
  int32_t stack[64];
  int sp = 0;
  if (nodes_.empty()) return;
  stack[sp++] = 0;
  while (sp > 0) {
    const Node& n = nodes_[stack[--sp]];
    if (box_dist2(p, n.lo, n.hi) >= best_d2) continue;
    if (n.count > 0) {
      for (int32_t i = n.first; i < n.first + n.count; ++i) {
        const int32_t f = order_[i];
        float q[3];
        int region;
        closest_on_triangle(p, &vertices_[3 * faces_[3 * f]], &vertices_[3 * faces_[3 * f + 1]],
                            &vertices_[3 * faces_[3 * f + 2]], q, &region);
        float d[3];
        sub(p, q, d);
        const float d2 = dot(d, d);
        if (d2 < best_d2) {
          best_d2 = d2;
          best_face = f;
          if (best_point) { best_point[0] = q[0]; best_point[1] = q[1]; best_point[2] = q[2]; }
        }
      }
      continue;
    }
    const int32_t left = int32_t(&n - nodes_.data()) + 1, right = n.first;
    const float dl = box_dist2(p, nodes_[left].lo, nodes_[left].hi);
    const float dr = box_dist2(p, nodes_[right].lo, nodes_[right].hi);
    if (dl <= dr) { stack[sp++] = right; stack[sp++] = left; }
    else { stack[sp++] = left; stack[sp++] = right; }
  }
}

ClosestPoint MeshBVH::closest_point(const float p[3], float max_distance) const {
  ClosestPoint best;
  const float bound = max_distance < 1e18f ? max_distance * max_distance : INFINITY;
  float best_d2 = bound;
  closest_search(p, best_d2, best.face, best.point);
  if (best.face < 0 && bound != INFINITY) return closest_point(p);
  best.distance = std::sqrt(best_d2);
  return best;
}

float MeshBVH::signed_by_face(const float p[3], int32_t f, float distance) const {
  const int32_t* t = &faces_[3 * size_t(f)];
  float q[3];
  int region;
  closest_on_triangle(p, &vertices_[3 * t[0]], &vertices_[3 * t[1]], &vertices_[3 * t[2]], q, &region);
  const float* n = nullptr;
  switch (region) {
    case 0: n = &face_normals_[3 * size_t(f)]; break;
    case 1: case 2: case 3: n = &vertex_normals_[3 * t[region - 1]]; break;
    default: n = &edge_normals_[9 * size_t(f) + 3 * (region - 4)]; break;
  }
  float d[3];
  sub(p, q, d);
  return dot(d, n) < 0 ? -distance : distance;
}

float MeshBVH::signed_distance(const float p[3], float max_distance) const {
  const ClosestPoint cp = closest_point(p, max_distance);
  if (cp.face < 0) return INFINITY;
  return signed_by_face(p, cp.face, cp.distance);
}

void MeshBVH::signed_distance(const float* points, size_t n, float* out) const {
#pragma omp parallel for schedule(dynamic, 256)
  for (long long i = 0; i < (long long)n; ++i) out[i] = signed_distance(points + 3 * i);
}

namespace {

// The grid of spacing `cell` whose points cover [lo, hi] (origin lo), values zero.
SdfGrid empty_grid(const float lo[3], const float hi[3], float cell) {
  if (!(cell > 0) || !std::isfinite(cell)) throw std::invalid_argument("SdfGrid: cell must be positive");
  SdfGrid g;
  g.cell = cell;
  int dims[3];
  for (int k = 0; k < 3; ++k) {
    if (!(hi[k] > lo[k]) || !std::isfinite(lo[k]) || !std::isfinite(hi[k]))
      throw std::invalid_argument("SdfGrid: empty or non-finite bounds");
    const double n = std::ceil((double(hi[k]) - lo[k]) / cell) + 1;
    if (n > 2048) throw std::invalid_argument("SdfGrid: more than 2048 samples along an axis");
    dims[k] = int(n);
    g.origin[k] = lo[k];
  }
  g.nx = dims[0]; g.ny = dims[1]; g.nz = dims[2];
  g.values.resize(size_t(g.nx) * g.ny * g.nz);
  return g;
}

// Grid indices [a, b] of the points with origin + cell * i in [x0, x1], clamped to [0, n-1]; empty when a > b.
inline void index_range(float x0, float x1, float origin, float cell, int n, int& a, int& b) {
  const double lo = std::ceil((double(x0) - origin) / cell), hi = std::floor((double(x1) - origin) / cell);
  a = lo < 0 ? 0 : lo > n ? n : int(lo);
  b = hi < -1 ? -1 : hi > n - 1 ? n - 1 : int(hi);
}

// Squared distance from p to triangle f (the same arithmetic as MeshBVH::closest_search, so equal bits).
inline float triangle_dist2(const float* p, const float* V, const int32_t* F, int32_t f) {
  const int32_t* t = F + 3 * size_t(f);
  float q[3], d[3];
  int region;
  closest_on_triangle(p, V + 3 * size_t(t[0]), V + 3 * size_t(t[1]), V + 3 * size_t(t[2]), q, &region);
  sub(p, q, d);
  return dot(d, d);
}

// One line of the squared Euclidean distance transform (the lower envelope of parabolas, Felzenszwalb &
// Huttenlocher 2012): out[q] = min_p (q - p)^2 + f[p] and out_face[q] = face[p] of that p (the lowest p on
// ties); f may be +inf (no seed on that line yet). v, z: scratch of n and n + 1.
void distance_transform_1d(const float* f, const int32_t* face, int n, int* v, double* z, float* out,
                           int32_t* out_face) {
  int k = -1;
  for (int q = 0; q < n; ++q) {
    if (!(f[q] < INFINITY)) continue;
    double s = -INFINITY;
    while (k >= 0) {
      const int p = v[k];
      s = ((double(f[q]) + double(q) * q) - (double(f[p]) + double(p) * p)) / (2.0 * (q - p));
      if (s > z[k]) break;
      --k;
    }
    ++k;
    v[k] = q;
    z[k] = k == 0 ? -INFINITY : s;
  }
  if (k < 0) {
    for (int q = 0; q < n; ++q) { out[q] = INFINITY; out_face[q] = -1; }
    return;
  }
  z[k + 1] = INFINITY;
  int j = 0;
  for (int q = 0; q < n; ++q) {
    while (z[j + 1] < q) ++j;
    const int p = v[j];
    out[q] = float((q - p) * (q - p)) + f[p];
    out_face[q] = face[p];
  }
}

}  // namespace

SdfGrid SdfGrid::build_exact(const MeshBVH& bvh, const float lo[3], const float hi[3], float cell) {
  SdfGrid g = empty_grid(lo, hi, cell);
#pragma omp parallel for schedule(dynamic, 1)
  for (int k = 0; k < g.nz; ++k)
    for (int j = 0; j < g.ny; ++j) {
      float prev = INFINITY;  // distance is 1-Lipschitz: |d(p_i)| <= |d(p_{i-1})| + cell bounds the search
      for (int i = 0; i < g.nx; ++i) {
        const float p[3] = {g.origin[0] + cell * i, g.origin[1] + cell * j, g.origin[2] + cell * k};
        const float v = bvh.signed_distance(p, std::fabs(prev) + cell * 1.001f + 1e-6f);
        g.values[(size_t(k) * g.ny + j) * g.nx + i] = prev = v;
      }
    }
  return g;
}

SdfGrid SdfGrid::build(const MeshBVH& bvh, const float lo[3], const float hi[3], float cell, float exact_band_cells) {
  if (!(exact_band_cells >= 0) || !std::isfinite(exact_band_cells))
    throw std::invalid_argument("SdfGrid: exact_band_cells must be finite and >= 0");
  SdfGrid g = empty_grid(lo, hi, cell);
  const int nx = g.nx, ny = g.ny, nz = g.nz;
  const size_t N = g.values.size();
  const float* V = bvh.vertices_.data();
  const int32_t* F = bvh.faces_.data();
  const size_t nf = bvh.num_faces();
  const float* o = g.origin;

  // 1. Seeds. A triangle within one cell r of a point lies in its box grown by r (1.001 r against rounding)
  // and within r of its plane; testing every such pair leaves each point within r of the mesh with its
  // exact closest triangle. Triangles are binned by the z slices they reach, so a thread owns its slices;
  // a slice lists its triangles in face order and ties keep the lowest face (deterministic).
  const float r = cell, r2 = r * r, grow = r * 1.001f;
  std::vector<size_t> slice_start(size_t(nz) + 1, 0);
  std::vector<int32_t> slice_faces;
  {
    std::vector<int> k0(nf), k1(nf);
    for (size_t f = 0; f < nf; ++f) {
      float zl = INFINITY, zh = -INFINITY;
      for (int c = 0; c < 3; ++c) {
        const float z = V[3 * size_t(F[3 * f + c]) + 2];
        zl = std::min(zl, z);
        zh = std::max(zh, z);
      }
      index_range(zl - grow, zh + grow, o[2], cell, nz, k0[f], k1[f]);
      for (int k = k0[f]; k <= k1[f]; ++k) ++slice_start[size_t(k) + 1];
    }
    for (int k = 0; k < nz; ++k) slice_start[size_t(k) + 1] += slice_start[size_t(k)];
    slice_faces.resize(slice_start[size_t(nz)]);
    std::vector<size_t> fill(slice_start.begin(), slice_start.end() - 1);
    for (size_t f = 0; f < nf; ++f)
      for (int k = k0[f]; k <= k1[f]; ++k) slice_faces[fill[size_t(k)]++] = int32_t(f);
  }
  std::vector<float> d2(N, INFINITY);
  std::vector<int32_t> face(N, -1);  // closest triangle known, -1 none yet
#pragma omp parallel for schedule(dynamic, 1)
  for (int k = 0; k < nz; ++k) {
    const float z = o[2] + cell * k;
    for (size_t s = slice_start[size_t(k)]; s < slice_start[size_t(k) + 1]; ++s) {
      const int32_t f = slice_faces[s];
      const int32_t* t = F + 3 * size_t(f);
      const float *a = V + 3 * size_t(t[0]), *b = V + 3 * size_t(t[1]), *c = V + 3 * size_t(t[2]);
      const float* n = &bvh.face_normals_[3 * size_t(f)];  // unit, or zero for a degenerate triangle
      int i0, i1, j0, j1;
      index_range(std::min({a[0], b[0], c[0]}) - grow, std::max({a[0], b[0], c[0]}) + grow, o[0], cell, nx, i0, i1);
      index_range(std::min({a[1], b[1], c[1]}) - grow, std::max({a[1], b[1], c[1]}) + grow, o[1], cell, ny, j0, j1);
      for (int j = j0; j <= j1; ++j)
        for (int i = i0; i <= i1; ++i) {
          const float p[3] = {o[0] + cell * i, o[1] + cell * j, z};
          float ap[3];
          sub(p, a, ap);
          if (std::fabs(dot(ap, n)) > grow) continue;
          const float dd = triangle_dist2(p, V, F, f);
          const size_t id = (size_t(k) * ny + j) * nx + i;
          if (dd <= r2 && dd < d2[id]) { d2[id] = dd; face[id] = f; }
        }
    }
  }

  // 2. The nearest seed point of every point: an exact Euclidean distance transform over the grid (three
  // separable passes), carrying the seed's triangle; e2 = squared distance to that seed, in cells
  // (integers, exact in float). A seed's nearest seed is itself, so seeds keep their triangle.
  bool any_seed = false;
  for (size_t id = 0; id < N && !any_seed; ++id) any_seed = face[id] >= 0;
  if (!any_seed) return build_exact(bvh, lo, hi, cell);
  std::vector<float> e2(N);
  for (size_t id = 0; id < N; ++id) e2[id] = face[id] >= 0 ? 0.0f : INFINITY;
  {
    const int dims[3] = {nx, ny, nz};
    const size_t strides[3] = {1, size_t(nx), size_t(nx) * ny};
    for (int axis = 0; axis < 3; ++axis) {
      const int n = dims[axis];
      const size_t stride = strides[axis];
      const int a1 = axis == 0 ? 1 : 0, a2 = axis == 2 ? 1 : 2;  // the other two axes
      const long long lines = (long long)dims[a1] * dims[a2];
#pragma omp parallel
      {
        const size_t len = size_t(n);
        std::vector<float> f(len), out(len);
        std::vector<int32_t> ff(len), out_f(len);
        std::vector<int> v(len);
        std::vector<double> z(len + 1);
#pragma omp for schedule(static)
        for (long long line = 0; line < lines; ++line) {
          const size_t base = size_t(line % dims[a1]) * strides[a1] + size_t(line / dims[a1]) * strides[a2];
          for (int q = 0; q < n; ++q) { f[size_t(q)] = e2[base + q * stride]; ff[size_t(q)] = face[base + q * stride]; }
          distance_transform_1d(f.data(), ff.data(), n, v.data(), z.data(), out.data(), out_f.data());
          for (int q = 0; q < n; ++q) { e2[base + q * stride] = out[size_t(q)]; face[base + q * stride] = out_f[size_t(q)]; }
        }
      }
    }
  }

  // 3. Distances. Every surface point y has a seed within sqrt(3)/2 cells (the grid point nearest to y is
  // closer than a cell to the mesh), so a point whose nearest seed is e cells away lies at least
  // e - sqrt(3)/2 cells from the mesh. Points where that bound is below the band are searched in the BVH
  // for anything closer than their seed's triangle (exact: the same closest triangle and the same float
  // distance as MeshBVH::signed_distance); the others keep the distance to their seed's triangle (a real
  // triangle: never below the exact distance, at most sqrt(3)/2 + 1 cells above it).
  auto grid_point = [&](size_t id, float* p) {
    p[0] = o[0] + cell * int(id % size_t(nx));
    p[1] = o[1] + cell * int((id / size_t(nx)) % size_t(ny));
    p[2] = o[2] + cell * int(id / (size_t(nx) * ny));
  };
  // That holds for the mesh inside the grid's box; where the mesh reaches past a side of the box, points
  // within the band of that side are searched too (the mesh beyond it has no seeds).
  const float search_below = exact_band_cells + 0.8661f;  // in cells, with a margin against rounding
  int side_lo[3], side_hi[3];  // points with index < side_lo[k] or > side_hi[k] along axis k are searched
  {
    const int dims[3] = {nx, ny, nz};
    const int reach = int(std::ceil(exact_band_cells)) + 1;
    for (int k = 0; k < 3; ++k) {
      const float top = o[k] + cell * float(dims[k] - 1);
      side_lo[k] = bvh.bounds_min()[k] < o[k] ? reach : 0;
      side_hi[k] = bvh.bounds_max()[k] > top ? dims[k] - 1 - reach : dims[k];
    }
  }
  std::vector<uint8_t> exact(N, 0);
#pragma omp parallel for schedule(dynamic, 256)
  for (long long id = 0; id < (long long)N; ++id) {
    const size_t c = size_t(id);
    if (d2[c] <= r2) { exact[c] = 1; continue; }  // a seed
    float p[3];
    grid_point(c, p);
    d2[c] = triangle_dist2(p, V, F, face[c]);
    const int ijk[3] = {int(c % size_t(nx)), int((c / size_t(nx)) % size_t(ny)), int(c / (size_t(nx) * ny))};
    bool near_open_side = false;
    for (int k = 0; k < 3; ++k) near_open_side = near_open_side || ijk[k] < side_lo[k] || ijk[k] > side_hi[k];
    if (near_open_side || std::sqrt(e2[c]) < search_below) {
      bvh.closest_search(p, d2[c], face[c], nullptr);
      exact[c] = 1;
    }
  }

  // 4. Beyond the band the seed's triangle may be a neighbour of the closest one. d(x) <= d(n) + |x - n|
  // for any n, so chamfer sweeps (the 26-neighbourhood, forward then backward in raster order, until
  // nothing changes) lower those values toward the exact distance without ever passing below it, and leave
  // them 1-Lipschitz between neighbouring points. A lowered point takes the triangle of the neighbour that
  // lowered it for its sign (on open meshes that agrees with the exact sign more often than the seed's).
  // Sequential (each sweep reads its own updates).
  std::vector<float>& mag = g.values;
  for (size_t id = 0; id < N; ++id) mag[id] = std::sqrt(d2[id]);
  {
    struct Step { int di, dj, dk; float w; };
    Step back[13];  // the neighbours before a point in raster order
    int ns = 0;
    for (int dk = -1; dk <= 0; ++dk)
      for (int dj = -1; dj <= 1; ++dj)
        for (int di = -1; di <= 1; ++di) {
          if (dk == 0 && (dj > 0 || (dj == 0 && di >= 0))) continue;
          back[ns++] = {di, dj, dk, cell * std::sqrt(float(di * di + dj * dj + dk * dk))};
        }
    bool changed = true;
    for (int sweep = 0; changed && sweep < 16; sweep += 2) {
      changed = false;
      for (int dir = 1; dir >= -1; dir -= 2)  // forward, then backward with the steps mirrored
        for (int kk = 0; kk < nz; ++kk) {
          const int k = dir > 0 ? kk : nz - 1 - kk;
          for (int jj = 0; jj < ny; ++jj) {
            const int j = dir > 0 ? jj : ny - 1 - jj;
            for (int ii = 0; ii < nx; ++ii) {
              const int i = dir > 0 ? ii : nx - 1 - ii;
              const size_t id = (size_t(k) * ny + j) * nx + i;
              if (exact[id]) continue;
              float best = mag[id];
              int32_t best_face = face[id];
              for (const Step& s : back) {
                const int a = i + dir * s.di, b = j + dir * s.dj, c = k + dir * s.dk;
                if (a < 0 || a >= nx || b < 0 || b >= ny || c < 0 || c >= nz) continue;
                const size_t nb = (size_t(c) * ny + b) * nx + a;
                if (mag[nb] + s.w < best) { best = mag[nb] + s.w; best_face = face[nb]; }
              }
              if (best < mag[id]) { mag[id] = best; face[id] = best_face; changed = true; }
            }
          }
        }
    }
  }

  // 5. The sign of the closest feature's pseudo-normal, as MeshBVH::signed_distance.
#pragma omp parallel for schedule(static)
  for (long long id = 0; id < (long long)N; ++id) {
    float p[3];
    grid_point(size_t(id), p);
    mag[size_t(id)] = bvh.signed_by_face(p, face[size_t(id)], mag[size_t(id)]);
  }
  return g;
}

float SdfGrid::sample(const float p[3], float* grad) const {
  if (values.empty()) throw std::logic_error("SdfGrid::sample on an empty grid");
  const int dims[3] = {nx, ny, nz};
  int i0[3];
  float w[3], outside2 = 0;
  for (int k = 0; k < 3; ++k) {
    const float hi = origin[k] + cell * (dims[k] - 1);
    float x = p[k];
    if (!(x >= origin[k])) { outside2 += (origin[k] - x) * (origin[k] - x); x = origin[k]; }
    if (x > hi) { outside2 += (x - hi) * (x - hi); x = hi; }
    if (std::isnan(p[k])) x = origin[k];
    const float s = (x - origin[k]) / cell;
    int i = int(s);
    if (i >= dims[k] - 1) i = dims[k] - 2;
    if (i < 0) i = 0;
    i0[k] = i;
    w[k] = std::clamp(s - i, 0.0f, 1.0f);
  }
  auto at = [&](int di, int dj, int dk) {
    return values[(size_t(i0[2] + dk) * ny + (i0[1] + dj)) * nx + (i0[0] + di)];
  };
  const float c000 = at(0, 0, 0), c100 = at(1, 0, 0), c010 = at(0, 1, 0), c110 = at(1, 1, 0);
  const float c001 = at(0, 0, 1), c101 = at(1, 0, 1), c011 = at(0, 1, 1), c111 = at(1, 1, 1);
  const float x = w[0], y = w[1], z = w[2];
  const float c00 = c000 + x * (c100 - c000), c10 = c010 + x * (c110 - c010);
  const float c01 = c001 + x * (c101 - c001), c11 = c011 + x * (c111 - c011);
  const float c0 = c00 + y * (c10 - c00), c1 = c01 + y * (c11 - c01);
  if (grad) {
    const float dx0 = (c100 - c000) + y * ((c110 - c010) - (c100 - c000));
    const float dx1 = (c101 - c001) + y * ((c111 - c011) - (c101 - c001));
    grad[0] = (dx0 + z * (dx1 - dx0)) / cell;
    grad[1] = ((c10 - c00) + z * ((c11 - c01) - (c10 - c00))) / cell;
    grad[2] = (c1 - c0) / cell;
  }
  return c0 + z * (c1 - c0) + std::sqrt(outside2);
}

void SdfGrid::sample(const float* points, size_t n, float* out, float* grads) const {
#pragma omp parallel for schedule(static)
  for (long long i = 0; i < (long long)n; ++i) out[i] = sample(points + 3 * i, grads ? grads + 3 * i : nullptr);
}

}  // namespace perm
