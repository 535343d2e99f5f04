// Soft strand rasteriser, forward and backward by 16x16 tiles: segments binned in order, each tile row of
// a segment processed as one fixed-width branch-free vector loop; the backward pass writes one gradient per
// (tile, segment) entry and sums entries per segment in a fixed order, so results are deterministic.
#include "perm/fit/raster.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <stdexcept>
#include <string>

#include "../cpu/target_clones.h"
#include "perm/memory.h"

namespace perm::fit {
namespace {

constexpr int kTile = 16;
// Below this much work the threads cost more than they save (and on a loaded machine much more).
constexpr size_t kParallelMin = 20000;

// v as n copies of `value`: reusing its capacity (a workspace's buffer from the last step), else on huge pages
// advised before the first touch (perm/memory.h: fresh pages cost more than this whole pass otherwise).
template <typename T>
void fresh(std::vector<T>& v, size_t n, T value) {
  grow_huge(v, n);
  v.assign(n, value);
}

struct Projected {
  std::vector<float> uv;       // #P*2
  std::vector<float> depth;    // #P
  std::vector<uint8_t> valid;  // #P
};

// A projected segment, pixels. (x0, y0) + t (dx, dy), t in [0, 1]; depth z0 + t dz.
struct Seg {
  float x0, y0, dx, dy, inv_len2, z0, dz, c0, c1;
  int32_t point;  // index of its first point
  int16_t px0, px1, py0, py1;  // inclusive pixel range of its footprint, clamped to the image
};

void check(const Strands& s, const Camera& c, const RasterOptions& o) {
  s.validate("rasterize: strands");
  c.validate("rasterize: camera");
  if (!(o.radius_px >= 0.25f && o.radius_px <= 64))
    throw std::invalid_argument("rasterize: radius_px " + std::to_string(o.radius_px) + ": expected [0.25, 64] pixels");
  if (!(o.opacity > 0 && o.opacity < 1))
    throw std::invalid_argument("rasterize: opacity " + std::to_string(o.opacity) + ": expected a value in (0, 1)");
  if (!(o.eps > 0 && o.eps < 1)) throw std::invalid_argument("rasterize: eps: expected a value in (0, 1)");
  for (float v : s.points)
    if (!std::isfinite(v)) throw std::invalid_argument("rasterize: strands: non-finite point coordinate");
  if (o.occluder && o.occluder->size() != size_t(c.width) * c.height)
    throw std::invalid_argument("rasterize: occluder: expected width*height depths");
}

void project_all(const Strands& s, const Camera& c, Projected& p) {
  const size_t n = s.num_points();
  fresh(p.uv, 2 * n, 0.0f);
  fresh(p.depth, n, 0.0f);
  fresh(p.valid, n, uint8_t(0));
#pragma omp parallel for schedule(static) if (n > kParallelMin)
  for (long long i = 0; i < (long long)n; ++i)
    p.valid[i] = c.project(&s.points[3 * i], &p.uv[2 * i], &p.depth[i]) ? 1 : 0;
}

void make_segments(const Strands& s, const Projected& p, int w, int h, float radius, std::vector<Seg>& segs) {
  grow_huge(segs, s.num_points());
  segs.clear();
  for (size_t i = 0; i < s.num_strands(); ++i) {
    for (int32_t k = s.offsets[i]; k + 1 < s.offsets[i + 1]; ++k) {
      if (!p.valid[k] || !p.valid[k + 1]) continue;
      Seg g;
      g.x0 = p.uv[2 * k];
      g.y0 = p.uv[2 * k + 1];
      g.dx = p.uv[2 * k + 2] - g.x0;
      g.dy = p.uv[2 * k + 3] - g.y0;
      g.z0 = p.depth[k];
      g.dz = p.depth[k + 1] - g.z0;
      const float l2 = g.dx * g.dx + g.dy * g.dy;
      if (l2 > 1e-12f) {
        g.inv_len2 = 1.0f / l2;
        g.c0 = (g.dx * g.dx - g.dy * g.dy) * g.inv_len2;
        g.c1 = 2 * g.dx * g.dy * g.inv_len2;
      } else {
        g.inv_len2 = 0;
        g.c0 = g.c1 = 0;
      }
      g.point = k;
      // Pixel j is touched if |j + 0.5 - x| < R for some x on the segment.
      const float xmin = std::min(g.x0, g.x0 + g.dx) - radius, xmax = std::max(g.x0, g.x0 + g.dx) + radius;
      const float ymin = std::min(g.y0, g.y0 + g.dy) - radius, ymax = std::max(g.y0, g.y0 + g.dy) + radius;
      if (xmax < 0 || ymax < 0 || xmin > float(w) || ymin > float(h)) continue;
      g.px0 = int16_t(std::max(0, int(std::ceil(xmin - 0.5f))));
      g.px1 = int16_t(std::min(w - 1, int(std::floor(xmax - 0.5f))));
      g.py0 = int16_t(std::max(0, int(std::ceil(ymin - 0.5f))));
      g.py1 = int16_t(std::min(h - 1, int(std::floor(ymax - 0.5f))));
      if (g.px0 > g.px1 || g.py0 > g.py1) continue;
      segs.push_back(g);
    }
  }
}

// Columns [ja, jb] of row centre py that the footprint can touch: only segment points with |y - py| < R
// matter, so clip t to that band first (conservative, exact for the bounding capsule).
inline void row_span(const Seg& g, float py, float radius, int& ja, int& jb) {
  float t0 = 0, t1 = 1;
  if (std::fabs(g.dy) > 1e-6f) {
    const float inv = 1.0f / g.dy;
    float a = (py - radius - g.y0) * inv, b = (py + radius - g.y0) * inv;
    if (a > b) std::swap(a, b);
    t0 = std::max(0.0f, a);
    t1 = std::min(1.0f, b);
    if (t0 > t1) { ja = 1; jb = 0; return; }
  }
  const float xa = g.x0 + t0 * g.dx, xb = g.x0 + t1 * g.dx;
  ja = std::max(int(g.px0), int(std::ceil(std::min(xa, xb) - radius - 0.5f)));
  jb = std::min(int(g.px1), int(std::floor(std::max(xa, xb) + radius - 0.5f)));
}

// Segments binned into kTile x kTile tiles, in segment order: tile k holds list[start[k] .. start[k+1]).
struct Bins {
  int tw = 0, th = 0;
  std::vector<int64_t> start;
  std::vector<int32_t> list;
  std::vector<int64_t> fill;  // scratch of bin_segments
};

void bin_segments(const std::vector<Seg>& segs, int W, int H, Bins& b) {
  b.tw = (W + kTile - 1) / kTile;
  b.th = (H + kTile - 1) / kTile;
  b.start.assign(size_t(b.tw) * b.th + 1, 0);
  for (const Seg& g : segs)
    for (int ty = g.py0 / kTile; ty <= g.py1 / kTile; ++ty)
      for (int tx = g.px0 / kTile; tx <= g.px1 / kTile; ++tx) ++b.start[size_t(ty) * b.tw + tx + 1];
  for (size_t i = 1; i < b.start.size(); ++i) b.start[i] += b.start[i - 1];
  fresh(b.list, size_t(b.start.back()), int32_t(0));
  b.fill.assign(b.start.begin(), b.start.end() - 1);
  std::vector<int64_t>& fill = b.fill;
  for (size_t i = 0; i < segs.size(); ++i) {
    const Seg& g = segs[i];
    for (int ty = g.py0 / kTile; ty <= g.py1 / kTile; ++ty)
      for (int tx = g.px0 / kTile; tx <= g.px1 / kTile; ++tx) b.list[size_t(fill[size_t(ty) * b.tw + tx]++)] = int32_t(i);
  }
}

// What a forward pass projects, cuts and bins (the backward pass of the same strands needs the same), with
// the inputs it was made from.
struct Geometry {
  Projected proj;
  std::vector<Seg> segs;
  Bins bins;
  const float* points = nullptr;
  size_t num_points = 0;
  float radius = 0;
  uint64_t pass = 0;  // the forward pass that made it (RasterOutput::pass), 0 = none or being remade

  // Made by the forward pass that gave `fwd` (the pass fixes the image size), from these strands and radius.
  bool made_for(const RasterOutput& fwd, const Strands& s, float r) const {
    return fwd.pass != 0 && fwd.pass == pass && points == s.points.data() && num_points == s.num_points() &&
           radius == r;
  }
  void make(const Strands& s, const Camera& c, float r) {
    pass = 0;
    project_all(s, c, proj);
    make_segments(s, proj, c.width, c.height, r, segs);
    bin_segments(segs, c.width, c.height, bins);
    points = s.points.data();
    num_points = s.num_points();
    radius = r;
  }
};

}  // namespace

namespace {

// One tile of the forward pass (compiled for the baseline, AVX2 and AVX-512, picked at run time: its fixed-width
// tile-row loops are what vectorise).
PERM_TARGET_CLONES
void forward_tile(int tile, const Bins& bins, const std::vector<Seg>& segs, const RasterOptions& opt, int W, int H,
                  float inv_r2, float op, float half, RasterOutput& out) {
  const int tw = bins.tw;
  const std::vector<int64_t>& start = bins.start;
  const std::vector<int32_t>& list = bins.list;
    const int tx = tile % tw, ty = tile / tw;
    const int x0 = tx * kTile, y0 = ty * kTile;
    float T[kTile * kTile], S[kTile * kTile], N0[kTile * kTile], N1[kTile * kTile], Z[kTile * kTile],
        F[kTile * kTile];
    float OC[kTile * kTile];  // occluder depth (INFINITY = none)
    for (int i = 0; i < kTile * kTile; ++i) { T[i] = 1; S[i] = N0[i] = N1[i] = Z[i] = 0; F[i] = OC[i] = INFINITY; }
    if (opt.occluder)
      for (int i = y0; i < std::min(H, y0 + kTile); ++i)
        for (int j = x0; j < std::min(W, x0 + kTile); ++j) OC[(i - y0) * kTile + (j - x0)] = (*opt.occluder)[size_t(i) * W + j];
    for (int64_t e = start[tile]; e < start[tile + 1]; ++e) {
      const Seg& g = segs[size_t(list[size_t(e)])];
      const int ia = std::max<int>(g.py0, y0), ib = std::min<int>(g.py1, y0 + kTile - 1);
      for (int i = ia; i <= ib; ++i) {
        const float py = float(i) + 0.5f;
        int ja, jb;
        row_span(g, py, opt.radius_px, ja, jb);
        if (jb < x0 || ja > x0 + kTile - 1 || ja > jb) continue;
        float* Tr = T + (i - y0) * kTile;
        float* Sr = S + (i - y0) * kTile;
        float* N0r = N0 + (i - y0) * kTile;
        float* N1r = N1 + (i - y0) * kTile;
        float* Zr = Z + (i - y0) * kTile;
        float* Fr = F + (i - y0) * kTile;
        const float* OCr = OC + (i - y0) * kTile;
        // Segment fields as locals (the vectoriser does not load struct members in the loop).
        const float gdx = g.dx, gdy = g.dy, gil = g.inv_len2, gz0 = g.z0, gdz = g.dz, gc0 = g.c0, gc1 = g.c1;
        const float wy = py - g.y0, wx0 = float(x0) + 0.5f - g.x0;
        // The whole tile row, branch-free: a fixed trip count vectorises without epilogues, and pixels
        // outside the footprint get a = 0 (no change).
#pragma omp simd
        for (int j = 0; j < kTile; ++j) {
          const float wx = wx0 + float(j);
          const float tu = (wx * gdx + wy * gdy) * gil;
          const float t = tu < 0.0f ? 0.0f : (tu > 1.0f ? 1.0f : tu);
          const float rx = wx - t * gdx, ry = wy - t * gdy;
          const float q0 = 1.0f - (rx * rx + ry * ry) * inv_r2;
          const float q = q0 > 0.0f ? q0 : 0.0f;
          const float z = gz0 + t * gdz;
          const float a = z < OCr[j] ? op * q * q * q : 0.0f;
          const float Tn = Tr[j] * (1.0f - a);
          Tr[j] = Tn < 1e-30f ? 0.0f : Tn;
          Sr[j] += a;
          N0r[j] += a * gc0;
          N1r[j] += a * gc1;
          Zr[j] += a * z;
          Fr[j] = (a >= half && z < Fr[j]) ? z : Fr[j];
        }
      }
    }
    for (int i = y0; i < std::min(H, y0 + kTile); ++i)
      for (int j = x0; j < std::min(W, x0 + kTile); ++j) {
        const int l = (i - y0) * kTile + (j - x0);
        const size_t p = size_t(i) * W + j;
        const float inv = 1.0f / (S[l] + opt.eps);
        out.alpha[p] = 1.0f - T[l];
        out.weight[p] = S[l];
        out.orientation[2 * p] = N0[l] * inv;
        out.orientation[2 * p + 1] = N1[l] * inv;
        out.depth[p] = Z[l] * inv;
        out.depth_front[p] = std::isfinite(F[l]) ? F[l] : 0.0f;
      }
  }

// One tile of the backward pass: the gradients of its (tile, segment) entries into eg (6 floats each).
PERM_TARGET_CLONES
void backward_tile(int tile, const Bins& bins, const std::vector<Seg>& segs, const RasterOptions& opt,
                   const RasterOutput& fwd, const RasterGrad& grad, bool gA, bool gO, bool gD, int W, int H,
                   float inv_r2, float op, float* egp) {
  constexpr int kT2 = kTile * kTile;
    const int x0 = (tile % bins.tw) * kTile, y0 = (tile / bins.tw) * kTile;
    // Tile-local per-pixel inputs (zero outside the image, so those pixels contribute nothing):
    // A = dL/dalpha (1 - alpha), G0 G1 = dL/dorientation, O0 O1 = orientation, IV = 1 / (sum a + eps),
    // GD = dL/ddepth, D = depth.
    float A[kT2], G0[kT2], G1[kT2], O0[kT2], O1[kT2], IV[kT2], GD[kT2], D[kT2], OC[kT2];
    for (int l = 0; l < kT2; ++l) {
      const int i = y0 + l / kTile, j = x0 + l % kTile;
      A[l] = G0[l] = G1[l] = O0[l] = O1[l] = IV[l] = GD[l] = D[l] = 0;
      OC[l] = INFINITY;
      if (i >= H || j >= W) continue;
      const size_t p = size_t(i) * W + j;
      if (opt.occluder) OC[l] = (*opt.occluder)[p];
      A[l] = gA ? grad.alpha[p] * (1.0f - fwd.alpha[p]) : 0.0f;
      G0[l] = gO ? grad.orientation[2 * p] : 0.0f;
      G1[l] = gO ? grad.orientation[2 * p + 1] : 0.0f;
      O0[l] = fwd.orientation[2 * p];
      O1[l] = fwd.orientation[2 * p + 1];
      IV[l] = 1.0f / (fwd.weight[p] + opt.eps);
      GD[l] = gD ? grad.depth[p] : 0.0f;
      D[l] = fwd.depth[p];
    }
    for (int64_t e = bins.start[tile]; e < bins.start[tile + 1]; ++e) {
      const Seg& g = segs[size_t(bins.list[size_t(e)])];
      const float gdx = g.dx, gdy = g.dy, gil = g.inv_len2, gz0 = g.z0, gdz = g.dz, gc0 = g.c0, gc1 = g.c1;
      // Per-lane sums over the entry's rows, reduced once per entry (a reduction per tile row cost more than the
      // row's own arithmetic): the eight gradient terms of this segment, lane j = tile column j.
      float P0X[kTile] = {}, P0Y[kTile] = {}, P1X[kTile] = {}, P1Y[kTile] = {}, Z0[kTile] = {}, Z1[kTile] = {},
            SC0[kTile] = {}, SC1[kTile] = {};
      const int ia = std::max<int>(g.py0, y0), ib = std::min<int>(g.py1, y0 + kTile - 1);
      for (int i = ia; i <= ib; ++i) {
        const float py = float(i) + 0.5f;
        int ja, jb;
        row_span(g, py, opt.radius_px, ja, jb);
        if (jb < x0 || ja > x0 + kTile - 1 || ja > jb) continue;
        const int r = (i - y0) * kTile;
        const float wy = py - g.y0, wx0 = float(x0) + 0.5f - g.x0;
#pragma omp simd
        for (int j = 0; j < kTile; ++j) {
          const int l = r + j;
          const float wx = wx0 + float(j);
          const float tu = (wx * gdx + wy * gdy) * gil;
          const float t = tu < 0.0f ? 0.0f : (tu > 1.0f ? 1.0f : tu);
          const float rx = wx - t * gdx, ry = wy - t * gdy;
          const float s0 = 1.0f - (rx * rx + ry * ry) * inv_r2;
          const float z = gz0 + t * gdz;
          const float s = (s0 > 0.0f && z < OC[l]) ? s0 : 0.0f;  // hidden = outside the footprint
          const float a = op * s * s * s;
          const float inv = IV[l];
          // d alpha / d a_i = prod_{j != i} (1 - a_j) = (1 - alpha) / (1 - a_i).
          const float da = A[l] / (1.0f - a) + (G0[l] * (gc0 - O0[l]) + G1[l] * (gc1 - O1[l])) * inv +
                           GD[l] * (z - D[l]) * inv;
          SC0[j] += G0[l] * a * inv;
          SC1[j] += G1[l] * a * inv;
          const float dz_pix = GD[l] * a * inv;
          // a(r2): da/dr2 = -3 op s^2 / R^2; with t at the optimum (or clamped), dr2/dp0 = -2 (1-t) r,
          // dr2/dp1 = -2 t r.
          const float k = da * (6.0f * op * s * s * inv_r2);
          // Interior t: z depends on the end points through t = (w . d) / |d|^2, w = pixel - p0.
          const float qz = (tu > 0.0f && tu < 1.0f) ? dz_pix * gdz * gil : 0.0f;
          const float ax = wx - 2 * t * gdx, ay = wy - 2 * t * gdy;  // (w - 2 t d)
          P0X[j] += k * (1 - t) * rx + qz * (-gdx - ax);
          P0Y[j] += k * (1 - t) * ry + qz * (-gdy - ay);
          P1X[j] += k * t * rx + qz * ax;
          P1Y[j] += k * t * ry + qz * ay;
          Z0[j] += dz_pix * (1 - t);
          Z1[j] += dz_pix * t;
        }
      }
      float p0x = 0, p0y = 0, p1x = 0, p1y = 0, z0 = 0, z1 = 0, sc0 = 0, sc1 = 0;
      for (int j = 0; j < kTile; ++j) {  // lanes in a fixed order: the same bits with any thread count
        p0x += P0X[j], p0y += P0Y[j], p1x += P1X[j], p1y += P1Y[j];
        z0 += Z0[j], z1 += Z1[j], sc0 += SC0[j], sc1 += SC1[j];
      }
      if ((sc0 != 0 || sc1 != 0) && gil > 0) {
        // Through the direction c = ((dx^2 - dy^2), 2 dx dy) / L2 of the segment.
        const float il4 = gil * gil;
        const float ddx = (sc0 * 4 * gdx * gdy * gdy + sc1 * 2 * gdy * (gdy * gdy - gdx * gdx)) * il4;
        const float ddy = (-sc0 * 4 * gdy * gdx * gdx + sc1 * 2 * gdx * (gdx * gdx - gdy * gdy)) * il4;
        p1x += ddx; p1y += ddy; p0x -= ddx; p0y -= ddy;
      }
      float* o = egp + 6 * size_t(e);
      o[0] = p0x; o[1] = p0y; o[2] = p1x; o[3] = p1y; o[4] = z0; o[5] = z1;
    }
  }

}  // namespace

struct RasterWorkspace::Impl {
  Geometry geometry;
  std::vector<float> eg, sg, guv;  // the backward pass's per-entry, per-segment and per-point sums
  RasterOutput spare;              // arrays handed back by recycle(), for the next forward pass
};

RasterWorkspace::RasterWorkspace() : impl_(std::make_unique<Impl>()) {}
RasterWorkspace::~RasterWorkspace() = default;
RasterWorkspace::RasterWorkspace(RasterWorkspace&&) noexcept = default;
RasterWorkspace& RasterWorkspace::operator=(RasterWorkspace&&) noexcept = default;

void RasterWorkspace::recycle(RasterOutput&& out) { impl_->spare = std::move(out); }

RasterOutput rasterize(const Strands& strands, const Camera& camera, const RasterOptions& opt,
                       RasterWorkspace* workspace) {
  check(strands, camera, opt);
  const int W = camera.width, H = camera.height;
  if (W > 32767 || H > 32767) throw std::invalid_argument("rasterize: camera: image too large");
  Geometry local;
  Geometry& geo = workspace ? workspace->impl_->geometry : local;
  geo.make(strands, camera, opt.radius_px);
  const std::vector<Seg>& segs = geo.segs;
  const Bins& bins = geo.bins;
  const int tw = bins.tw, th = bins.th;

  RasterOutput out;
  if (workspace) {
    out = std::move(workspace->impl_->spare);  // last step's arrays: no fresh pages
    static std::atomic<uint64_t> passes{0};
    out.pass = geo.pass = ++passes;
  }
  out.width = W;
  out.height = H;
  const size_t np = size_t(W) * H;
  fresh(out.alpha, np, 0.0f);
  fresh(out.orientation, 2 * np, 0.0f);
  fresh(out.depth, np, 0.0f);
  fresh(out.depth_front, np, 0.0f);
  fresh(out.weight, np, 0.0f);
  const float inv_r2 = 1.0f / (opt.radius_px * opt.radius_px);
  const float op = opt.opacity, half = 0.5f * opt.opacity;

#pragma omp parallel for schedule(dynamic, 1) if (segs.size() > kParallelMin / 4)
  for (int tile = 0; tile < tw * th; ++tile) forward_tile(tile, bins, segs, opt, W, H, inv_r2, op, half, out);
  return out;
}

void rasterize_backward(const Strands& strands, const Camera& camera, const RasterOptions& opt,
                        const RasterOutput& fwd, const RasterGrad& grad, std::vector<float>& grad_points,
                        RasterWorkspace* workspace) {
  check(strands, camera, opt);
  const int W = camera.width, H = camera.height;
  const size_t np = size_t(W) * H;
  if (fwd.width != W || fwd.height != H || fwd.alpha.size() != np || fwd.weight.size() != np ||
      fwd.orientation.size() != 2 * np || fwd.depth.size() != np)
    throw std::invalid_argument("rasterize_backward: forward output does not match the camera's image size");
  if (!grad.alpha.empty() && grad.alpha.size() != np)
    throw std::invalid_argument("rasterize_backward: grad.alpha: expected H*W values");
  if (!grad.orientation.empty() && grad.orientation.size() != 2 * np)
    throw std::invalid_argument("rasterize_backward: grad.orientation: expected H*W*2 values");
  if (!grad.depth.empty() && grad.depth.size() != np)
    throw std::invalid_argument("rasterize_backward: grad.depth: expected H*W values");
  const bool gA = !grad.alpha.empty(), gO = !grad.orientation.empty(), gD = !grad.depth.empty();

  // The forward pass's projection, segments and bins when the workspace holds those of these strands.
  Geometry local;
  Geometry& geo = workspace ? workspace->impl_->geometry : local;
  if (!geo.made_for(fwd, strands, opt.radius_px)) geo.make(strands, camera, opt.radius_px);
  const Projected& proj = geo.proj;
  const std::vector<Seg>& segs = geo.segs;
  const Bins& bins = geo.bins;
  const float inv_r2 = 1.0f / (opt.radius_px * opt.radius_px);
  const float op = opt.opacity;

  RasterWorkspace::Impl local_buffers;
  RasterWorkspace::Impl& buf = workspace ? *workspace->impl_ : local_buffers;
  const size_t ne = bins.list.size();
  // Per tile entry (segment e in its tile): d loss / d (u0, v0, u1, v1, z0, z1).
  std::vector<float>& eg = buf.eg;
  fresh(eg, 6 * ne, 0.0f);
#pragma omp parallel for schedule(dynamic, 1) if (segs.size() > kParallelMin / 4)
  for (int tile = 0; tile < bins.tw * bins.th; ++tile)
    backward_tile(tile, bins, segs, opt, fwd, grad, gA, gO, gD, W, H, inv_r2, op, eg.data());
  // Entries -> segments, serially in entry order (deterministic).
  std::vector<float>& sg = buf.sg;
  fresh(sg, 6 * segs.size(), 0.0f);
  for (size_t e = 0; e < ne; ++e) {
    float* d = &sg[6 * size_t(bins.list[e])];
    const float* o = &eg[6 * e];
    for (int k = 0; k < 6; ++k) d[k] += o[k];
  }

  // Per point: sum the (at most two) segments it ends, in order, then chain through the projection.
  const size_t n = strands.num_points();
  std::vector<float>& guv = buf.guv;  // (du, dv, dz) per point
  fresh(guv, 3 * n, 0.0f);
  for (size_t si = 0; si < segs.size(); ++si) {
    const float* o = &sg[6 * si];
    const size_t k = size_t(segs[si].point);
    guv[3 * k] += o[0]; guv[3 * k + 1] += o[1]; guv[3 * k + 2] += o[4];
    guv[3 * k + 3] += o[2]; guv[3 * k + 4] += o[3]; guv[3 * k + 5] += o[5];
  }
  if (grad_points.capacity() < 3 * n) fresh(grad_points, 3 * n, 0.0f);
  else grad_points.assign(3 * n, 0.0f);
#pragma omp parallel for schedule(static) if (n > kParallelMin)
  for (long long i = 0; i < (long long)n; ++i) {
    const float* g = &guv[3 * i];
    if (!proj.valid[i] || (g[0] == 0 && g[1] == 0 && g[2] == 0)) continue;
    float uv[2], d, J[6];
    camera.project(&strands.points[3 * i], uv, &d, J);
    for (int k = 0; k < 3; ++k)  // depth = -(R_2 . X + t_2)
      grad_points[3 * i + k] = g[0] * J[k] + g[1] * J[3 + k] - g[2] * camera.R[6 + k];
  }
}

std::vector<float> occluder_depth(const MeshBVH& bvh, const Camera& c) {
  c.validate("occluder_depth: camera");
  const int W = c.width, H = c.height;
  const size_t np = size_t(W) * H;
  std::vector<float> depth(np, INFINITY);
  float eye[3];
  c.centre(eye);
#pragma omp parallel for schedule(dynamic, 4)
  for (int i = 0; i < H; ++i)
    for (int j = 0; j < W; ++j) {
      // Camera-frame direction of the pixel centre (depth 1), then to the world: d = R^T (x, y, -1).
      const float x = (float(j) + 0.5f - c.cx) / c.fx, y = -(float(i) + 0.5f - c.cy) / c.fy;
      float d[3];
      for (int k = 0; k < 3; ++k) d[k] = c.R[k] * x + c.R[3 + k] * y - c.R[6 + k];
      const RayHit h = bvh.raycast(eye, d);
      if (h.hit()) depth[size_t(i) * W + j] = h.t;  // |d . forward| = 1, so t is the depth
    }
  return depth;
}

}  // namespace perm::fit
