// Head, spherical scalp map, scalp region, roots and mask (perm/scalp.h).
#include "perm/scalp.h"
#include "perm/io.h"
#include "perm/file.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <mutex>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>
#include <unordered_map>

namespace perm {

constexpr double kPi = 3.14159265358979323846;
constexpr int kGeneratorVersion = 1;

// ---------------------------------------------------------------------------------------------------
// Spherical map (§5.2, §5.3) in our frame.

void cartesian_to_spherical(const float* xyz, size_t n, const float c[3], float* uvw) {
#pragma omp parallel for schedule(static) if (n > 4096)
  for (long long i = 0; i < (long long)n; ++i) {
    const double qx = double(xyz[3 * i]) - c[0], qy = double(xyz[3 * i + 1]) - c[1], qz = double(xyz[3 * i + 2]) - c[2];
    // Official axes: x_o = X, y_o = Z (up), z_o = -Y (face).
    const double ox = qx, oy = qz, oz = -qy;
    const double w = std::sqrt(ox * ox + oy * oy + oz * oz);
    const double px = ox / (w + 1e-7), py = oy / (w + 1e-7), pz = oz / (w + 1e-7);
    uvw[3 * i] = float(std::acos(std::clamp(px / std::sqrt(px * px + (py + 1) * (py + 1)), -1.0, 1.0)) / kPi);
    uvw[3 * i + 1] = float(std::acos(std::clamp(pz / std::sqrt(pz * pz + (py + 1) * (py + 1)), -1.0, 1.0)) / kPi);
    uvw[3 * i + 2] = float(w);
  }
}

static void direction_d(double u, double v, double d[3]) {
  const double a = 1.0 / std::tan(kPi * u), b = 1.0 / std::tan(kPi * v);
  const double h = 2.0 / (a * a + b * b + 1.0);
  const double ox = h * a, oy = h - 1.0, oz = h * b;
  d[0] = ox;   // X = x_o
  d[1] = -oz;  // Y = -z_o
  d[2] = oy;   // Z = y_o
}

void spherical_direction(float u, float v, float dir[3]) {
  double d[3];
  direction_d(u, v, d);
  for (int k = 0; k < 3; ++k) dir[k] = float(d[k]);
}

void spherical_to_cartesian(const float* uvw, size_t n, const float c[3], float* xyz) {
#pragma omp parallel for schedule(static) if (n > 4096)
  for (long long i = 0; i < (long long)n; ++i) {
    double d[3];
    direction_d(uvw[3 * i], uvw[3 * i + 1], d);
    for (int k = 0; k < 3; ++k) xyz[3 * i + k] = float(c[k] + double(uvw[3 * i + 2]) * d[k]);
  }
}

void rescale_uv(const float* uv, size_t n, const ScalpBounds& b, float* out) {
  for (size_t i = 0; i < n; ++i) {
    out[2 * i] = std::clamp((uv[2 * i] - b.u_min) / (b.u_max - b.u_min), 0.0f, 1.0f);
    out[2 * i + 1] = std::clamp((uv[2 * i + 1] - b.v_min) / (b.v_max - b.v_min), 0.0f, 1.0f);
  }
}

void unrescale_uv(const float* uv_hat, size_t n, const ScalpBounds& b, float* out) {
  for (size_t i = 0; i < n; ++i) {
    out[2 * i] = std::clamp(uv_hat[2 * i] * (b.u_max - b.u_min) + b.u_min, 0.0f, 1.0f);
    out[2 * i + 1] = std::clamp(uv_hat[2 * i + 1] * (b.v_max - b.v_min) + b.v_min, 0.0f, 1.0f);
  }
}

int uv_to_texel(float x, int r) {
  if (r < 2) throw std::invalid_argument("uv_to_texel: texture size " + std::to_string(r) + ", expected >= 2");
  if (!(x >= 0)) x = 0;  // NaN goes to 0 too
  if (x > 1) x = 1;
  return int(std::nearbyint(x * float(r - 1)));  // round half to even, like PyTorch
}

// ---------------------------------------------------------------------------------------------------
// Hairline: height of the hairline (z, metres) as a function of the azimuth around the vertical axis
// through the tragions, phi = 0 at the face, 180 at the back (degrees, symmetric).

bool in_scalp_region(const float p[3]) {
  static const float kPhi[] = {0, 20, 35, 50, 62, 72, 78, 82, 87, 116, 126, 136, 150, 180};
  static const float kZ[] = {0.083f, 0.084f, 0.090f, 0.073f, 0.048f, 0.018f, -0.004f,
                             0.006f, 0.042f, 0.044f, 0.024f, -0.010f, -0.042f, -0.052f};
  const float phi = float(std::atan2(std::fabs(p[0]), -p[1]) * 180.0 / kPi);
  const int n = int(sizeof kPhi / sizeof kPhi[0]);
  float zh = kZ[n - 1];
  for (int i = 0; i + 1 < n; ++i)
    if (phi <= kPhi[i + 1]) {
      const float t = (phi - kPhi[i]) / (kPhi[i + 1] - kPhi[i]);
      zh = kZ[i] + t * (kZ[i + 1] - kZ[i]);
      break;
    }
  return p[2] > zh;
}

// ---------------------------------------------------------------------------------------------------

namespace {

void face_centroid(const Mesh& m, size_t f, float out[3]) {
  for (int k = 0; k < 3; ++k)
    out[k] = (m.vertices[3 * m.faces[3 * f] + k] + m.vertices[3 * m.faces[3 * f + 1] + k] +
              m.vertices[3 * m.faces[3 * f + 2] + k]) / 3.0f;
}

double face_area(const Mesh& m, size_t f) {
  const float* a = &m.vertices[3 * m.faces[3 * f]];
  const float* b = &m.vertices[3 * m.faces[3 * f + 1]];
  const float* c = &m.vertices[3 * m.faces[3 * f + 2]];
  const double e1[3] = {double(b[0]) - a[0], double(b[1]) - a[1], double(b[2]) - a[2]};
  const double e2[3] = {double(c[0]) - a[0], double(c[1]) - a[1], double(c[2]) - a[2]};
  const double n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
  return 0.5 * std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
}

// Deterministic 64-bit generator (splitmix64), identical on every platform.
struct Rng {
  uint64_t s;
  explicit Rng(uint64_t seed) : s(seed * 0x9E3779B97F4A7C15ull + 0x632BE59BD9B4E019ull) {}
  uint64_t next() {
    uint64_t z = (s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  double uniform() { return double(next() >> 11) * (1.0 / 9007199254740992.0); }
};

}  // namespace

void Head::finish(bool compute_bounds) {
  mesh_.validate("head mesh");
  bvh_ = std::make_shared<MeshBVH>(mesh_);
  sdf_ = std::make_shared<SdfGridOnDemand>(bvh_);
  const size_t nv = mesh_.num_vertices(), nf = mesh_.num_faces();
  normals_.assign(nv * 3, 0.0f);
  for (size_t f = 0; f < nf; ++f) {
    const int32_t* t = &mesh_.faces[3 * f];
    const float* a = &mesh_.vertices[3 * t[0]];
    const float* b = &mesh_.vertices[3 * t[1]];
    const float* c = &mesh_.vertices[3 * t[2]];
    const float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]}, e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
    const float n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
    for (int v = 0; v < 3; ++v)
      for (int k = 0; k < 3; ++k) normals_[3 * t[v] + k] += n[k];  // |n| = 2 area: area weighting
  }
  for (size_t v = 0; v < nv; ++v) {
    float* n = &normals_[3 * v];
    const float l = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (l > 0) { n[0] /= l; n[1] /= l; n[2] /= l; } else { n[2] = 1; }
  }
  if (!compute_bounds) return;
  // Centroid: bounding-box centre in x, y; z = 0 (the tragion plane, our origin's height).
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t v = 0; v < nv; ++v)
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], mesh_.vertices[3 * v + k]);
      hi[k] = std::max(hi[k], mesh_.vertices[3 * v + k]);
    }
  centroid_[0] = 0.5f * (lo[0] + hi[0]);
  centroid_[1] = 0.5f * (lo[1] + hi[1]);
  centroid_[2] = 0.0f;
  // Scalp bounds: extent of the scalp vertices' (u, v), symmetric in u (mirror u -> 1 - u), 0.005 margin.
  std::vector<uint8_t> on_scalp(nv, 0);
  for (size_t f = 0; f < num_scalp_faces_; ++f)
    for (int c = 0; c < 3; ++c) on_scalp[mesh_.faces[3 * f + c]] = 1;
  float umin = 1, umax = 0, vmin = 1, vmax = 0;
  for (size_t v = 0; v < nv; ++v) {
    if (!on_scalp[v]) continue;
    float uvw[3];
    cartesian_to_spherical(&mesh_.vertices[3 * v], 1, centroid_, uvw);
    umin = std::min(umin, uvw[0]); umax = std::max(umax, uvw[0]);
    vmin = std::min(vmin, uvw[1]); vmax = std::max(vmax, uvw[1]);
  }
  const float margin = 0.005f;
  const float ulo = std::min(umin, 1.0f - umax) - margin;
  bounds_.u_min = ulo;
  bounds_.u_max = 1.0f - ulo;
  bounds_.v_min = vmin - margin;
  bounds_.v_max = vmax + margin;
}

Head Head::generate(const HeadParams& params) {
  Head head;
  head.params = params;
  Mesh raw = make_head(params);
  // Reorder faces: scalp first (stable), so the scalp is a prefix of the face list.
  const size_t nf = raw.num_faces();
  std::vector<int32_t> scalp, rest;
  for (size_t f = 0; f < nf; ++f) {
    float c[3];
    face_centroid(raw, f, c);
    (in_scalp_region(c) ? scalp : rest).push_back(int32_t(f));
  }
  head.mesh_.vertices = std::move(raw.vertices);
  head.mesh_.faces.reserve(nf * 3);
  for (auto* list : {&scalp, &rest})
    for (int32_t f : *list)
      for (int c = 0; c < 3; ++c) head.mesh_.faces.push_back(raw.faces[3 * f + c]);
  head.num_scalp_faces_ = scalp.size();
  head.finish(true);
  // uvs: the rescaled spherical uv of every vertex (one uv per vertex).
  const size_t nv = head.mesh_.num_vertices();
  std::vector<float> uvw(nv * 3), uv(nv * 2);
  cartesian_to_spherical(head.mesh_.vertices.data(), nv, head.centroid_, uvw.data());
  for (size_t v = 0; v < nv; ++v) { uv[2 * v] = uvw[3 * v]; uv[2 * v + 1] = uvw[3 * v + 1]; }
  head.mesh_.uvs.resize(nv * 2);
  rescale_uv(uv.data(), nv, head.bounds_, head.mesh_.uvs.data());
  head.mesh_.face_uvs = head.mesh_.faces;
  return head;
}

Mesh Head::scalp_mesh() const {
  Mesh out;
  std::unordered_map<int32_t, int32_t> remap;
  for (size_t f = 0; f < num_scalp_faces_; ++f)
    for (int c = 0; c < 3; ++c) {
      const int32_t v = mesh_.faces[3 * f + c];
      auto it = remap.find(v);
      int32_t nvid;
      if (it == remap.end()) {
        nvid = int32_t(out.vertices.size() / 3);
        remap.emplace(v, nvid);
        for (int k = 0; k < 3; ++k) out.vertices.push_back(mesh_.vertices[3 * v + k]);
        float uvw[3], uv_hat[2];
        cartesian_to_spherical(&mesh_.vertices[3 * v], 1, centroid_, uvw);
        rescale_uv(uvw, 1, bounds_, uv_hat);  // reads (u, v) = uvw[0..1]
        out.uvs.push_back(uv_hat[0]);
        out.uvs.push_back(uv_hat[1]);
      } else {
        nvid = it->second;
      }
      out.faces.push_back(nvid);
    }
  out.face_uvs = out.faces;
  return out;
}

const SdfGrid& SdfGridOnDemand::grid() const {
  if (built_.load(std::memory_order_acquire)) return grid_;
  std::lock_guard<std::mutex> lock(mutex_);
  if (!built_.load(std::memory_order_relaxed)) {
    const float* lo = bvh_->bounds_min();
    const float* hi = bvh_->bounds_max();
    const float m = margin_;
    const float glo[3] = {lo[0] - m, lo[1] - m, lo[2] - m}, ghi[3] = {hi[0] + m, hi[1] + m, hi[2] + m};
    grid_ = SdfGrid::build(*bvh_, glo, ghi, cell_);
    built_.store(true, std::memory_order_release);
  }
  return grid_;
}

bool SdfGridOnDemand::built() const { return built_; }

double Head::scalp_area() const {
  double a = 0;
  for (size_t f = 0; f < num_scalp_faces_; ++f) a += face_area(mesh_, f);
  return a;
}

size_t Head::uv_to_points(const float* uv, size_t n, float* xyz, uint8_t* hit, int32_t* face) const {
  size_t misses = 0;
#pragma omp parallel for schedule(dynamic, 256) reduction(+ : misses)
  for (long long i = 0; i < (long long)n; ++i) {
    const float u = uv[2 * i], v = uv[2 * i + 1];
    RayHit h;
    if (u > 0 && u < 1 && v > 0 && v < 1) {
      float d[3];
      spherical_direction(u, v, d);
      h = bvh_->raycast(centroid_, d);
    }
    hit[i] = h.hit() ? 1 : 0;
    if (face) face[i] = h.face;
    if (h.hit()) {
      const int32_t* t = &mesh_.faces[3 * h.face];
      const float b0 = 1 - h.b1 - h.b2;
      for (int k = 0; k < 3; ++k)
        xyz[3 * i + k] = b0 * mesh_.vertices[3 * t[0] + k] + h.b1 * mesh_.vertices[3 * t[1] + k] +
                         h.b2 * mesh_.vertices[3 * t[2] + k];
    } else {
      xyz[3 * i] = xyz[3 * i + 1] = xyz[3 * i + 2] = NAN;
      ++misses;
    }
  }
  return misses;
}

RootSet Head::sample_roots(size_t count, uint64_t seed, bool poisson, const Image* mask, float* spacing) const {
  if (count < 1 || count > 1000000)
    throw std::invalid_argument("sample_roots: count " + std::to_string(count) + ", expected 1..1000000");
  if (num_scalp_faces_ == 0) throw std::runtime_error("sample_roots: the head has no scalp faces");
  if (mask && (mask->channels < 1 || mask->width < 2 || mask->height < 2 ||
               mask->pixels.size() != size_t(mask->width) * mask->height * mask->channels))
    throw std::invalid_argument("sample_roots: mask image must be at least 2x2 with consistent pixels");
  std::vector<double> cdf(num_scalp_faces_);
  double total = 0;
  for (size_t f = 0; f < num_scalp_faces_; ++f) cdf[f] = (total += face_area(mesh_, f));
  Rng rng(seed);
  // One uniform-by-area candidate: position and interpolated normal.
  auto candidate = [&](float* p, float* n) {
    const double r = rng.uniform() * total;
    size_t f = size_t(std::upper_bound(cdf.begin(), cdf.end(), r) - cdf.begin());
    if (f >= num_scalp_faces_) f = num_scalp_faces_ - 1;
    const double s = std::sqrt(rng.uniform()), t = rng.uniform();
    const float w0 = float(1 - s), w1 = float(s * (1 - t)), w2 = float(s * t);
    const int32_t* tri = &mesh_.faces[3 * f];
    float len = 0;
    for (int k = 0; k < 3; ++k) {
      p[k] = w0 * mesh_.vertices[3 * tri[0] + k] + w1 * mesh_.vertices[3 * tri[1] + k] +
             w2 * mesh_.vertices[3 * tri[2] + k];
      n[k] = w0 * normals_[3 * tri[0] + k] + w1 * normals_[3 * tri[1] + k] + w2 * normals_[3 * tri[2] + k];
      len += n[k] * n[k];
    }
    len = std::sqrt(len);
    for (int k = 0; k < 3; ++k) n[k] /= len;
  };
  auto masked_out = [&](const float* p) {
    if (!mask) return false;
    float uvw[3], uvh[2];
    cartesian_to_spherical(p, 1, centroid_, uvw);
    rescale_uv(uvw, 1, bounds_, uvh);
    const int col = uv_to_texel(uvh[0], mask->width), row = uv_to_texel(uvh[1], mask->height);
    return mask->pixels[(size_t(row) * mask->width + col) * mask->channels] <= 127;
  };
  RootSet roots;
  roots.positions.reserve(count * 3);
  roots.normals.reserve(count * 3);
  const size_t max_tries = 200 * count + 100000;
  size_t tries = 0;
  if (!poisson) {
    while (roots.size() < count) {
      if (++tries > max_tries)
        throw std::runtime_error("sample_roots: the mask leaves (almost) no scalp: " + std::to_string(roots.size()) +
                                 " of " + std::to_string(count) + " roots placed");
      float p[3], n[3];
      candidate(p, n);
      if (masked_out(p)) continue;
      roots.positions.insert(roots.positions.end(), p, p + 3);
      roots.normals.insert(roots.normals.end(), n, n + 3);
    }
    if (spacing) *spacing = 0;
    return roots;
  }
  // Poisson disk by dart throwing with a hash grid; the radius shrinks by 10% whenever 30 candidates per
  // missing root in a row are rejected, so the count is always reached. The final radius is the minimum
  // spacing of the whole set (earlier roots were placed with larger radii).
  float radius = float(0.75 * std::sqrt(total / double(count)));
  const float* lo = bvh_->bounds_min();
  std::unordered_map<uint64_t, std::vector<int32_t>> grid;
  float cell = radius;
  auto key = [&](int i, int j, int k) {
    return (uint64_t(uint32_t(i)) << 42) ^ (uint64_t(uint32_t(j) & 0x1FFFFF) << 21) ^ uint64_t(uint32_t(k) & 0x1FFFFF);
  };
  auto cell_of = [&](const float* p, int* c) {
    for (int k = 0; k < 3; ++k) c[k] = int(std::floor((p[k] - lo[k]) / cell));
  };
  size_t rejected = 0;
  while (roots.size() < count) {
    float p[3], n[3];
    candidate(p, n);
    if (masked_out(p)) {
      if (++tries > max_tries) throw std::runtime_error("sample_roots: the mask leaves (almost) no scalp");
      continue;
    }
    int c[3];
    cell_of(p, c);
    bool ok = true;
    for (int dk = -1; dk <= 1 && ok; ++dk)
      for (int dj = -1; dj <= 1 && ok; ++dj)
        for (int di = -1; di <= 1 && ok; ++di) {
          auto it = grid.find(key(c[0] + di, c[1] + dj, c[2] + dk));
          if (it == grid.end()) continue;
          for (int32_t q : it->second) {
            const float* r = &roots.positions[3 * q];
            const float d2 = (p[0] - r[0]) * (p[0] - r[0]) + (p[1] - r[1]) * (p[1] - r[1]) + (p[2] - r[2]) * (p[2] - r[2]);
            if (d2 < radius * radius) { ok = false; break; }
          }
        }
    if (!ok) {
      if (++rejected > 30 * (count - roots.size()) + 1000) {
        radius *= 0.9f;  // cell stays >= radius, so the 3x3x3 neighbourhood still covers the disk
        rejected = 0;
      }
      continue;
    }
    rejected = 0;
    grid[key(c[0], c[1], c[2])].push_back(int32_t(roots.size()));
    roots.positions.insert(roots.positions.end(), p, p + 3);
    roots.normals.insert(roots.normals.end(), n, n + 3);
  }
  if (spacing) *spacing = radius;
  return roots;
}

Image Head::scalp_mask(int size) const {
  if (size < 2 || size > 4096)
    throw std::invalid_argument("scalp_mask: size " + std::to_string(size) + ", expected 2..4096");
  const size_t n = size_t(size) * size;
  std::vector<float> uv_hat(n * 2), uv(n * 2), xyz(n * 3);
  for (int r = 0; r < size; ++r)
    for (int c = 0; c < size; ++c) {
      uv_hat[2 * (size_t(r) * size + c)] = texel_to_uv(c, size);
      uv_hat[2 * (size_t(r) * size + c) + 1] = texel_to_uv(r, size);
    }
  unrescale_uv(uv_hat.data(), n, bounds_, uv.data());
  std::vector<uint8_t> hit(n);
  std::vector<int32_t> face(n);
  uv_to_points(uv.data(), n, xyz.data(), hit.data(), face.data());
  Image img;
  img.width = img.height = size;
  img.channels = 1;
  img.pixels.assign(n, 0);
  for (size_t i = 0; i < n; ++i)
    if (hit[i] && is_scalp_face(face[i])) img.pixels[i] = 255;
  for (int r = 0; r < size; ++r)
    for (int c = 0; c < size / 2; ++c) {
      uint8_t& a = img.pixels[size_t(r) * size + c];
      uint8_t& b = img.pixels[size_t(r) * size + (size - 1 - c)];
      a = b = std::max(a, b);
    }
  return img;
}

// ---------------------------------------------------------------------------------------------------
// Measurements.

std::string HeadMeasurements::to_string() const {
  char buf[512];
  std::snprintf(buf, sizeof buf,
                "head length %.1f cm, breadth %.1f cm, height (chin to top) %.1f cm, face width %.1f cm, "
                "ear to ear %.1f cm, neck circumference %.1f cm, volume %.0f cm3, area %.0f cm2, scalp area %.0f cm2",
                head_length * 100, head_breadth * 100, head_height * 100, face_width * 100, ear_to_ear * 100,
                neck_circumference * 100, volume * 1e6, area * 1e4, scalp_area * 1e4);
  return buf;
}

HeadMeasurements Head::measure() const {
  HeadMeasurements m;
  const MeshBVH& b = *bvh_;
  auto cast = [&](float ox, float oy, float oz, float dx, float dy, float dz) {
    const float o[3] = {ox, oy, oz}, d[3] = {dx, dy, dz};
    const RayHit h = b.raycast(o, d);
    return h.hit() ? h.t : NAN;
  };
  const HeadLandmarks lm = head_landmarks();
  const float far = 1.0f;
  const double front = -far + cast(0, -far, lm.glabella_z, 0, 1, 0);  // y of the glabella
  double back = -1;
  for (float z = 0.0f; z <= 0.1f; z += 0.002f) back = std::max(back, double(far - cast(0, far, z, 0, -1, 0)));
  m.head_length = back - front;
  double breadth = 0;
  for (float z = 0.045f; z <= 0.11f; z += 0.002f)
    for (float y = -0.04f; y <= 0.07f; y += 0.002f) breadth = std::max(breadth, double(far - cast(far, y, z, -1, 0, 0)));
  m.head_breadth = 2 * breadth;
  double top = -1, chin = 1;
  for (size_t v = 0; v < mesh_.num_vertices(); ++v) top = std::max(top, double(mesh_.vertices[3 * v + 2]));
  for (float y = -0.1f; y <= -0.065f; y += 0.001f) {
    const float t = cast(0, y, -far, 0, 0, 1);
    if (std::isfinite(t)) chin = std::min(chin, double(-far + t));
  }
  m.head_height = top - chin;
  double face = 0;
  for (float z = -0.015f; z <= 0.015f; z += 0.002f)
    for (float y = -0.075f; y <= -0.04f; y += 0.002f) face = std::max(face, double(far - cast(far, y, z, -1, 0, 0)));
  m.face_width = 2 * face;
  m.ear_to_ear = 2 * (far - cast(far, -0.010f, 0.0f, -1, 0, 0));
  // Neck: perimeter of the section z = -0.12 (only the neck reaches that low).
  const float zc = -0.12f;
  double perim = 0;
  for (size_t f = 0; f < mesh_.num_faces(); ++f) {
    const float* p[3];
    for (int c = 0; c < 3; ++c) p[c] = &mesh_.vertices[3 * mesh_.faces[3 * f + c]];
    float pts[2][3];
    int np = 0;
    for (int e = 0; e < 3 && np < 2; ++e) {
      const float* a = p[e];
      const float* q = p[(e + 1) % 3];
      if ((a[2] < zc) != (q[2] < zc)) {
        const float t = (zc - a[2]) / (q[2] - a[2]);
        for (int k = 0; k < 3; ++k) pts[np][k] = a[k] + t * (q[k] - a[k]);
        ++np;
      }
    }
    if (np == 2)
      perim += std::sqrt(double(pts[0][0] - pts[1][0]) * (pts[0][0] - pts[1][0]) +
                         double(pts[0][1] - pts[1][1]) * (pts[0][1] - pts[1][1]));
  }
  m.neck_circumference = perim;
  double vol = 0, area = 0;
  for (size_t f = 0; f < mesh_.num_faces(); ++f) {
    const float* a = &mesh_.vertices[3 * mesh_.faces[3 * f]];
    const float* bb = &mesh_.vertices[3 * mesh_.faces[3 * f + 1]];
    const float* c = &mesh_.vertices[3 * mesh_.faces[3 * f + 2]];
    vol += (double(a[0]) * (double(bb[1]) * c[2] - double(bb[2]) * c[1]) -
            double(a[1]) * (double(bb[0]) * c[2] - double(bb[2]) * c[0]) +
            double(a[2]) * (double(bb[0]) * c[1] - double(bb[1]) * c[0])) / 6.0;
    area += face_area(mesh_, f);
  }
  m.volume = vol;
  m.area = area;
  m.scalp_area = scalp_area();
  return m;
}

// ---------------------------------------------------------------------------------------------------
// Files.


void Head::save(const std::string& dir) const {
  const std::string comment =
      "Perm Hair head (perm head, generator version " + std::to_string(kGeneratorVersion) +
      "). Metres, +Z up, face toward -Y, origin between the tragions.\nFaces 1.." + std::to_string(num_scalp_faces_) +
      " are the scalp; uv = rescaled spherical scalp uv (injective on the scalp only).";
  write_mesh_obj(dir + "/head.obj", mesh_, comment);
  write_mesh_obj(dir + "/scalp.obj", scalp_mesh(),
                 "Perm Hair scalp submesh of head.obj; uv = rescaled spherical scalp uv (non-overlapping).");
  write_png(dir + "/scalp_mask.png", scalp_mask(256));
  perm::write_roots(dir + "/roots_10k.txt", sample_roots(10000, 0, false));
  const HeadMeasurements m = measure();
  nlohmann::json j;
  j["generator"] = "perm::make_head (native/src/scalp/head.cpp)";
  j["generator_version"] = kGeneratorVersion;
  j["params"] = {{"cell_m", params.cell}, {"neck_bottom_m", params.neck_bottom}};
  j["frame"] = "blender: +Z up, face toward -Y, symmetric about x = 0";
  j["units"] = "m";
  j["origin"] = "midpoint between the tragions, at tragion height";
  j["centroid"] = {centroid_[0], centroid_[1], centroid_[2]};
  j["centroid_rule"] = "bounding-box centre in x and y; z = 0 (tragion height)";
  j["scalp_bounds"] = {bounds_.u_min, bounds_.u_max, bounds_.v_min, bounds_.v_max};
  j["vertex_count"] = mesh_.num_vertices();
  j["triangle_count"] = mesh_.num_faces();
  j["scalp_triangle_count"] = num_scalp_faces_;
  j["scalp_area_cm2"] = m.scalp_area * 1e4;
  j["bbox_min"] = {bvh_->bounds_min()[0], bvh_->bounds_min()[1], bvh_->bounds_min()[2]};
  j["bbox_max"] = {bvh_->bounds_max()[0], bvh_->bounds_max()[1], bvh_->bounds_max()[2]};
  j["measurements_cm"] = {{"head_length", m.head_length * 100}, {"head_breadth", m.head_breadth * 100},
                          {"head_height", m.head_height * 100}, {"face_width", m.face_width * 100},
                          {"ear_to_ear", m.ear_to_ear * 100}, {"neck_circumference", m.neck_circumference * 100}};
  j["volume_cm3"] = m.volume * 1e6;
  j["area_cm2"] = m.area * 1e4;
  j["sdf_grid"] = {{"cell_m", 0.004}, {"margin_m", 0.02}, {"bounds", "mesh bounding box + margin"}};
  j["roots_10k"] = {{"count", 10000}, {"seed", 0}, {"sampling", "uniform by area"}};
  write_file_atomic(dir + "/head.json", j.dump(2) + "\n");
}

Head Head::load(const std::string& dir) {
  const std::string jpath = dir + "/head.json";
  const std::string text = read_file(jpath, size_t(16) << 20, "head description");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const std::exception& e) {
    throw std::runtime_error(jpath + ": invalid JSON: " + e.what());
  }
  Head head;
  head.mesh_ = read_mesh_obj(dir + "/head.obj");
  auto field = [&](const char* name) -> const nlohmann::json& {
    if (!j.is_object() || !j.contains(name)) throw std::runtime_error(jpath + ": missing field '" + name + "'");
    return j[name];
  };
  auto floats = [&](const char* name, size_t n, float* out) {
    const auto& a = field(name);
    if (!a.is_array() || a.size() != n)
      throw std::runtime_error(jpath + ": field '" + name + "' must be an array of " + std::to_string(n) + " numbers");
    for (size_t i = 0; i < n; ++i) {
      if (!a[i].is_number()) throw std::runtime_error(jpath + ": field '" + name + "' must hold numbers");
      out[i] = a[i].get<float>();
      if (!std::isfinite(out[i])) throw std::runtime_error(jpath + ": field '" + name + "' must be finite");
    }
  };
  floats("centroid", 3, head.centroid_);
  float b[4];
  floats("scalp_bounds", 4, b);
  if (!(b[0] >= 0 && b[0] < b[1] && b[1] <= 1 && b[2] >= 0 && b[2] < b[3] && b[3] <= 1))
    throw std::runtime_error(jpath + ": field 'scalp_bounds' must be [u_min < u_max, v_min < v_max] within [0,1]");
  head.bounds_ = {b[0], b[1], b[2], b[3]};
  const auto& ns = field("scalp_triangle_count");
  if (!ns.is_number_unsigned() || ns.get<size_t>() > head.mesh_.num_faces())
    throw std::runtime_error(jpath + ": field 'scalp_triangle_count' must be an integer <= the " +
                             std::to_string(head.mesh_.num_faces()) + " triangles of head.obj");
  head.num_scalp_faces_ = ns.get<size_t>();
  if (j.contains("params") && j["params"].is_object()) {
    const auto& p = j["params"];
    if (p.contains("cell_m") && p["cell_m"].is_number()) head.params.cell = p["cell_m"].get<float>();
    if (p.contains("neck_bottom_m") && p["neck_bottom_m"].is_number())
      head.params.neck_bottom = p["neck_bottom_m"].get<float>();
  }
  if (head.mesh_.num_faces() == 0) throw std::runtime_error(dir + "/head.obj: no triangles");
  head.finish(false);
  return head;
}

}  // namespace perm
