// The procedural head (perm/head.h): implicit surface + marching tetrahedra.
#include "perm/head.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <queue>
#include <unordered_map>

namespace perm {
namespace {

struct V3 { float x, y, z; };
inline V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator*(V3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline float dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline float len(V3 a) { return std::sqrt(dot(a, a)); }

// Ellipsoid distance bound (first-order: k0 (k0 - 1) / k1), exact on the surface, metres.
float ellipsoid(V3 p, V3 c, V3 r) {
  const V3 q = p - c;
  const float k0 = len({q.x / r.x, q.y / r.y, q.z / r.z});
  const float k1 = len({q.x / (r.x * r.x), q.y / (r.y * r.y), q.z / (r.z * r.z)});
  if (k1 == 0) return -std::min({r.x, r.y, r.z});
  return k0 * (k0 - 1) / k1;
}

// Capsule from a (radius ra) to b (radius rb), radius interpolated along the axis.
float capsule(V3 p, V3 a, V3 b, float ra, float rb) {
  const V3 pa = p - a, ba = b - a;
  const float h = std::clamp(dot(pa, ba) / dot(ba, ba), 0.0f, 1.0f);
  return len(pa - ba * h) - (ra + (rb - ra) * h);
}

float sphere(V3 p, V3 c, float r) { return len(p - c) - r; }

// Polynomial smooth minimum with blend width k (metres).
float smin(float a, float b, float k) {
  const float h = std::max(k - std::fabs(a - b), 0.0f) / k;
  return std::min(a, b) - h * h * k * 0.25f;
}
float smax(float a, float b, float k) { return -smin(-a, -b, k); }

// One ear in the frame where the ear sits on the +x side (caller mirrors with |x|).
float ear(V3 p) {
  const V3 c{0.0765f, 0.014f, 0.003f};
  const V3 d = p - c;
  // Yaw the ear so its back edge stands off the skull, and tilt it slightly backward.
  const float yaw = 0.38f, tilt = 0.22f;
  const float lx = d.x * std::cos(yaw) + d.y * std::sin(yaw);
  const float ly0 = -d.x * std::sin(yaw) + d.y * std::cos(yaw);
  const float ly = ly0 * std::cos(tilt) - d.z * std::sin(tilt);
  const float lz = ly0 * std::sin(tilt) + d.z * std::cos(tilt);
  const V3 l{lx, ly, lz};
  float e = ellipsoid(l, {0, 0, 0}, {0.0085f, 0.0235f, 0.031f});
  const float lobe = ellipsoid(l, {0.0005f, -0.004f, -0.022f}, {0.0065f, 0.011f, 0.011f});
  e = smin(e, lobe, 0.006f);
  // Bowl of the concha on the outer side.
  const float concha = ellipsoid(l, {0.0095f, -0.002f, -0.002f}, {0.0055f, 0.0115f, 0.0145f});
  return smax(e, -concha, 0.004f);
}


// Moves p onto the zero level set of the implicit (two Newton steps along the numerical gradient).
void project_to_surface(float* p, const HeadParams& params) {
  for (int it = 0; it < 2; ++it) {
    const float e = 1e-4f;
    const float f0 = head_implicit(p, params);
    float g[3];
    for (int k = 0; k < 3; ++k) {
      float q[3] = {p[0], p[1], p[2]};
      q[k] += e;
      const float fp = head_implicit(q, params);
      q[k] -= 2 * e;
      g[k] = (fp - head_implicit(q, params)) / (2 * e);
    }
    const float g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
    if (!(g2 > 1e-8f)) return;
    const float step = std::clamp(f0 / g2, -0.002f, 0.002f);  // never move more than 2 mm per step
    for (int k = 0; k < 3; ++k) p[k] -= step * g[k];
  }
}

// Shortest-edge-first collapse down to `target` triangles. Each collapse keeps the mesh a closed
// 2-manifold (link condition), never flips a neighbouring triangle, and puts the merged vertex back on
// the implicit surface. Deterministic (ties broken by vertex ids).
void decimate(Mesh& m, size_t target, const HeadParams& params) {
  const size_t nv = m.num_vertices();
  size_t nf = m.num_faces();
  std::vector<std::vector<int32_t>> vf(nv);
  for (size_t f = 0; f < nf; ++f)
    for (int c = 0; c < 3; ++c) vf[m.faces[3 * f + c]].push_back(int32_t(f));
  std::vector<uint8_t> face_alive(nf, 1);
  size_t alive = nf;
  auto P = [&](int32_t v) { return &m.vertices[3 * v]; };
  auto len2 = [&](int32_t a, int32_t b) {
    const float* p = P(a); const float* q = P(b);
    return (p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1]) + (p[2] - q[2]) * (p[2] - q[2]);
  };
  struct Item { float l2; int32_t a, b; };
  auto cmp = [](const Item& x, const Item& y) {
    if (x.l2 != y.l2) return x.l2 > y.l2;
    return x.a != y.a ? x.a > y.a : x.b > y.b;
  };
  std::priority_queue<Item, std::vector<Item>, decltype(cmp)> queue(cmp);
  for (size_t f = 0; f < nf; ++f)
    for (int c = 0; c < 3; ++c) {
      const int32_t a = m.faces[3 * f + c], b = m.faces[3 * f + (c + 1) % 3];
      if (a < b) queue.push({len2(a, b), a, b});
    }
  auto neighbours = [&](int32_t v, std::vector<int32_t>& out) {
    out.clear();
    for (int32_t f : vf[v])
      for (int c = 0; c < 3; ++c) {
        const int32_t w = m.faces[3 * f + c];
        if (w != v && std::find(out.begin(), out.end(), w) == out.end()) out.push_back(w);
      }
  };
  auto normal = [&](const float* a, const float* b, const float* c, float* n) {
    const float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]}, e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
    n[0] = e1[1] * e2[2] - e1[2] * e2[1]; n[1] = e1[2] * e2[0] - e1[0] * e2[2]; n[2] = e1[0] * e2[1] - e1[1] * e2[0];
  };
  std::vector<int32_t> na, nb;
  while (alive > target && !queue.empty()) {
    const Item it = queue.top();
    queue.pop();
    const int32_t a = it.a, b = it.b;
    if (vf[a].empty() || vf[b].empty()) continue;
    const float l2 = len2(a, b);
    if (l2 != it.l2) { queue.push({l2, a, b}); continue; }  // stale entry: re-queue with its true length
    // Faces sharing the edge.
    int shared = 0;
    for (int32_t f : vf[a]) {
      const int32_t* t = &m.faces[3 * f];
      if (t[0] == b || t[1] == b || t[2] == b) ++shared;
    }
    if (shared != 2) continue;  // not an edge any more
    neighbours(a, na);
    neighbours(b, nb);
    int common = 0;
    for (int32_t w : na) if (std::find(nb.begin(), nb.end(), w) != nb.end()) ++common;
    if (common != 2 || na.size() <= 3 || nb.size() <= 3) continue;  // link condition
    float p[3] = {0.5f * (P(a)[0] + P(b)[0]), 0.5f * (P(a)[1] + P(b)[1]), 0.5f * (P(a)[2] + P(b)[2])};
    project_to_surface(p, params);
    bool ok = true;
    for (int32_t v : {a, b}) {
      for (int32_t f : vf[v]) {
        const int32_t* t = &m.faces[3 * f];
        const bool has_a = t[0] == a || t[1] == a || t[2] == a, has_b = t[0] == b || t[1] == b || t[2] == b;
        if (has_a && has_b) continue;  // removed
        const float* q[3];
        const float* r[3];
        for (int c = 0; c < 3; ++c) {
          q[c] = P(t[c]);
          r[c] = (t[c] == a || t[c] == b) ? p : P(t[c]);
        }
        float n0[3], n1[3];
        normal(q[0], q[1], q[2], n0);
        normal(r[0], r[1], r[2], n1);
        const float d = n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2];
        const float l0 = std::sqrt(n0[0] * n0[0] + n0[1] * n0[1] + n0[2] * n0[2]);
        const float l1 = std::sqrt(n1[0] * n1[0] + n1[1] * n1[1] + n1[2] * n1[2]);
        if (!(d > 0.5f * l0 * l1)) { ok = false; break; }
      }
      if (!ok) break;
    }
    if (!ok) continue;
    // Collapse b into a.
    std::vector<int32_t> keep;
    for (int32_t f : vf[a]) {
      const int32_t* t = &m.faces[3 * f];
      if (t[0] == b || t[1] == b || t[2] == b) {
        face_alive[f] = 0;
        --alive;
        for (int c = 0; c < 3; ++c) {
          const int32_t w = t[c];
          if (w != a && w != b) vf[w].erase(std::find(vf[w].begin(), vf[w].end(), int32_t(f)));
        }
      } else {
        keep.push_back(f);
      }
    }
    for (int32_t f : vf[b]) {
      if (!face_alive[f]) continue;
      int32_t* t = &m.faces[3 * f];
      for (int c = 0; c < 3; ++c) if (t[c] == b) t[c] = a;
      keep.push_back(f);
    }
    vf[a] = std::move(keep);
    vf[b].clear();
    for (int k = 0; k < 3; ++k) P(a)[k] = p[k];
    neighbours(a, na);
    for (int32_t w : na) queue.push({len2(std::min(a, w), std::max(a, w)), std::min(a, w), std::max(a, w)});
  }
  // Compact.
  std::vector<int32_t> remap(nv, -1);
  Mesh out;
  for (size_t f = 0; f < nf; ++f) {
    if (!face_alive[f]) continue;
    for (int c = 0; c < 3; ++c) {
      const int32_t v = m.faces[3 * f + c];
      if (remap[v] < 0) {
        remap[v] = int32_t(out.vertices.size() / 3);
        out.vertices.insert(out.vertices.end(), P(v), P(v) + 3);
      }
      out.faces.push_back(remap[v]);
    }
  }
  m = std::move(out);
}

// Laplacian relaxation with re-projection onto the implicit surface: evens out the triangles left by
// the decimation (and removes tiny folds) without changing the shape. Deterministic (Jacobi updates).
void relax(Mesh& m, int iterations, const HeadParams& params) {
  const size_t nv = m.num_vertices();
  std::vector<std::vector<int32_t>> nb(nv);
  for (size_t f = 0; f < m.num_faces(); ++f)
    for (int c = 0; c < 3; ++c) {
      const int32_t a = m.faces[3 * f + c], b = m.faces[3 * f + (c + 1) % 3];
      nb[a].push_back(b);
      nb[b].push_back(a);
    }
  for (auto& l : nb) {
    std::sort(l.begin(), l.end());
    l.erase(std::unique(l.begin(), l.end()), l.end());
  }
  std::vector<float> next(m.vertices.size());
  for (int it = 0; it < iterations; ++it) {
#pragma omp parallel for schedule(static)
    for (long long v = 0; v < (long long)nv; ++v) {
      float p[3] = {0, 0, 0};
      for (int32_t w : nb[v])
        for (int k = 0; k < 3; ++k) p[k] += m.vertices[3 * w + k] / float(nb[v].size());
      for (int k = 0; k < 3; ++k) p[k] = 0.5f * (p[k] + m.vertices[3 * v + k]);
      project_to_surface(p, params);
      for (int k = 0; k < 3; ++k) next[3 * v + k] = p[k];
    }
    m.vertices.swap(next);
  }
}

}  // namespace

HeadLandmarks head_landmarks() { return HeadLandmarks{}; }

float head_implicit(const float pin[3], const HeadParams& params) {
  const V3 p{std::fabs(pin[0]), pin[1], pin[2]};  // symmetric about x = 0
  // Skull.
  float d = ellipsoid(p, {0, 0.005f, 0.035f}, {0.0755f, 0.092f, 0.096f});
  d = smin(d, ellipsoid(p, {0, 0.038f, 0.018f}, {0.066f, 0.058f, 0.076f}), 0.02f);          // occiput
  d = smin(d, ellipsoid(p, {0, -0.035f, 0.055f}, {0.062f, 0.057f, 0.062f}), 0.02f);         // forehead
  // Face.
  float face = ellipsoid(p, {0, -0.046f, -0.018f}, {0.055f, 0.05f, 0.066f});
  face = smin(face, ellipsoid(p, {0.046f, -0.06f, 0.0f}, {0.022f, 0.022f, 0.017f}), 0.012f);   // cheekbone
  face = smin(face, capsule(p, {0.049f, -0.012f, -0.058f}, {0.021f, -0.074f, -0.088f}, 0.015f, 0.012f),
              0.015f);                                                                      // jaw
  face = smin(face, ellipsoid(p, {0, -0.079f, -0.086f}, {0.024f, 0.017f, 0.017f}), 0.012f);  // chin
  d = smin(d, face, 0.025f);
  d = smin(d, capsule(p, {0.036f, -0.082f, 0.031f}, {0.0f, -0.0865f, 0.028f}, 0.0095f, 0.0085f), 0.012f);  // brow
  // Eyes: sockets carved, then the eyeballs and lids put back.
  d = smax(d, -sphere(p, {0.032f, -0.1f, 0.01f}, 0.0165f), 0.008f);
  d = smin(d, sphere(p, {0.032f, -0.0815f, 0.0095f}, 0.0125f), 0.003f);
  // Nose.
  float nose = capsule(p, {0, -0.094f, 0.02f}, {0, -0.113f, -0.017f}, 0.0065f, 0.0095f);
  nose = smin(nose, sphere(p, {0, -0.1135f, -0.0195f}, 0.0105f), 0.006f);
  nose = smin(nose, ellipsoid(p, {0.0115f, -0.1015f, -0.0235f}, {0.0085f, 0.0095f, 0.0075f}), 0.009f);  // ala, fused (no nostril tunnel)
  d = smin(d, nose, 0.008f);
  // Lips.
  float lips = ellipsoid(p, {0, -0.0945f, -0.0445f}, {0.023f, 0.008f, 0.0065f});
  lips = smin(lips, ellipsoid(p, {0, -0.0925f, -0.0560f}, {0.020f, 0.008f, 0.0065f}), 0.003f);
  d = smin(d, lips, 0.008f);
  // Ears.
  // The ear root bridges the ear and the skull so that no tunnel (handle) opens behind the ear.
  d = smin(d, ellipsoid(p, {0.068f, 0.012f, 0.002f}, {0.012f, 0.017f, 0.024f}), 0.008f);
  d = smin(d, ear(p), 0.009f);
  // Neck: an elliptic column closed by a flat cut, blended into skull and jaw.
  const float neck_r = ellipsoid({p.x, p.y, 0}, {0, 0.02f, 0}, {0.058f, 0.053f, 1.0f});
  const float neck = std::max({neck_r, p.z - 0.0f, params.neck_bottom - p.z});
  d = smin(d, neck, 0.03f);
  return std::max(d, params.neck_bottom - p.z);
}

Mesh make_head(const HeadParams& params) {
  if (!(params.cell >= 0.001f && params.cell <= 0.02f))
    throw std::invalid_argument("make_head: cell " + std::to_string(params.cell) + " m, expected 0.001..0.02");
  if (!(params.neck_bottom >= -0.25f && params.neck_bottom <= -0.1f))
    throw std::invalid_argument("make_head: neck_bottom " + std::to_string(params.neck_bottom) +
                                " m, expected -0.25..-0.1");
  const float h = params.cell;
  // Grid symmetric about x = 0 (x_i = (i - (nx-1)/2) h) so that the mesh is mirror-symmetric.
  const float lo[3] = {-0.12f, -0.14f, params.neck_bottom - 2 * h};
  const float hi[3] = {0.12f, 0.13f, 0.15f};
  const int nx = 2 * int(std::ceil(hi[0] / h)) + 1;
  const int ny = int(std::ceil((hi[1] - lo[1]) / h)) + 1;
  const int nz = int(std::ceil((hi[2] - lo[2]) / h)) + 1;
  auto gx = [&](int i) { return (i - (nx - 1) / 2) * h; };
  auto gy = [&](int j) { return lo[1] + j * h; };
  auto gz = [&](int k) { return lo[2] + k * h; };
  std::vector<float> f(size_t(nx) * ny * nz);
  auto id = [&](int i, int j, int k) { return (size_t(k) * ny + j) * nx + i; };
#pragma omp parallel for schedule(static)
  for (int k = 0; k < nz; ++k)
    for (int j = 0; j < ny; ++j)
      for (int i = 0; i < nx; ++i) {
        const float p[3] = {gx(i), gy(j), gz(k)};
        float v = head_implicit(p, params);
        // No grid value exactly on the surface: every crossing lies strictly inside its edge.
        if (std::fabs(v) < 1e-7f) v = 1e-7f;
        f[id(i, j, k)] = v;
      }

  Mesh mesh;
  std::unordered_map<uint64_t, int32_t> edge_vertex;
  edge_vertex.reserve(1 << 16);
  auto vertex_on_edge = [&](size_t a, size_t b) -> int32_t {
    if (a > b) std::swap(a, b);
    const uint64_t key = uint64_t(a) * uint64_t(f.size()) + b;
    auto it = edge_vertex.find(key);
    if (it != edge_vertex.end()) return it->second;
    auto pos = [&](size_t g, float* out) {
      const int i = int(g % nx), j = int((g / nx) % ny), k = int(g / (size_t(nx) * ny));
      out[0] = gx(i); out[1] = gy(j); out[2] = gz(k);
    };
    float pa[3], pb[3];
    pos(a, pa);
    pos(b, pb);
    const float t = f[a] / (f[a] - f[b]);
    const int32_t v = int32_t(mesh.vertices.size() / 3);
    for (int c = 0; c < 3; ++c) mesh.vertices.push_back(pa[c] + t * (pb[c] - pa[c]));
    edge_vertex.emplace(key, v);
    return v;
  };
  auto emit = [&](int32_t a, int32_t b, int32_t c, const float* inside_c, const float* outside_c) {
    const float* A = &mesh.vertices[3 * a];
    const float* B = &mesh.vertices[3 * b];
    const float* C = &mesh.vertices[3 * c];
    const float e1[3] = {B[0] - A[0], B[1] - A[1], B[2] - A[2]}, e2[3] = {C[0] - A[0], C[1] - A[1], C[2] - A[2]};
    const float n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
    const float g[3] = {outside_c[0] - inside_c[0], outside_c[1] - inside_c[1], outside_c[2] - inside_c[2]};
    if (n[0] * g[0] + n[1] * g[1] + n[2] * g[2] >= 0) mesh.faces.insert(mesh.faces.end(), {a, b, c});
    else mesh.faces.insert(mesh.faces.end(), {a, c, b});
  };
  // Kuhn decomposition: 6 tetrahedra per cube along the (0,0,0)-(1,1,1) diagonal, one per axis order.
  static const int kPerm[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
  for (int k = 0; k + 1 < nz; ++k)
    for (int j = 0; j + 1 < ny; ++j)
      for (int i = 0; i + 1 < nx; ++i) {
        bool any_in = false, any_out = false;
        for (int c = 0; c < 8; ++c) {
          const float v = f[id(i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2))];
          (v < 0 ? any_in : any_out) = true;
        }
        if (!any_in || !any_out) continue;
        for (const auto& perm : kPerm) {
          int o[3] = {0, 0, 0};
          size_t g[4];
          float pos[4][3];
          g[0] = id(i, j, k);
          for (int s = 0; s < 3; ++s) {
            o[perm[s]] += 1;
            g[s + 1] = id(i + o[0], j + o[1], k + o[2]);
          }
          int in[4], out[4], ni = 0, no = 0;
          for (int s = 0; s < 4; ++s) {
            const size_t q = g[s];
            pos[s][0] = gx(int(q % nx)); pos[s][1] = gy(int((q / nx) % ny)); pos[s][2] = gz(int(q / (size_t(nx) * ny)));
            if (f[q] < 0) in[ni++] = s; else out[no++] = s;
          }
          if (ni == 0 || no == 0) continue;
          float ci[3] = {0, 0, 0}, co[3] = {0, 0, 0};
          for (int s = 0; s < ni; ++s) for (int c = 0; c < 3; ++c) ci[c] += pos[in[s]][c] / ni;
          for (int s = 0; s < no; ++s) for (int c = 0; c < 3; ++c) co[c] += pos[out[s]][c] / no;
          if (ni == 1 || no == 1) {
            const int lone = ni == 1 ? in[0] : out[0];
            const int* others = ni == 1 ? out : in;
            const int32_t a = vertex_on_edge(g[lone], g[others[0]]);
            const int32_t b = vertex_on_edge(g[lone], g[others[1]]);
            const int32_t c = vertex_on_edge(g[lone], g[others[2]]);
            emit(a, b, c, ci, co);
          } else {
            const int32_t a = vertex_on_edge(g[in[0]], g[out[0]]);
            const int32_t b = vertex_on_edge(g[in[0]], g[out[1]]);
            const int32_t c = vertex_on_edge(g[in[1]], g[out[1]]);
            const int32_t d = vertex_on_edge(g[in[1]], g[out[0]]);
            emit(a, b, c, ci, co);
            emit(a, c, d, ci, co);
          }
        }
      }
  if (params.target_triangles > 0 && mesh.num_faces() > params.target_triangles)
    decimate(mesh, params.target_triangles, params);
  relax(mesh, 4, params);
  mesh.validate("make_head");
  return mesh;
}

}  // namespace perm
