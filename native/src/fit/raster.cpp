// Soft strand rasteriser: forward by 16x16 tiles (segments binned in order, so sums are deterministic),
// backward by segments (each reads the per-pixel sums of the forward pass and owns its own gradient).
#include "perm/fit/raster.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace perm::fit {
namespace {

constexpr int kTile = 16;
// Below this much work the threads cost more than they save (and on a loaded machine much more).
constexpr size_t kParallelMin = 20000;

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
}

Projected project_all(const Strands& s, const Camera& c) {
  const size_t n = s.num_points();
  Projected p;
  p.uv.resize(2 * n);
  p.depth.resize(n);
  p.valid.resize(n);
#pragma omp parallel for schedule(static) if (n > kParallelMin)
  for (long long i = 0; i < (long long)n; ++i)
    p.valid[i] = c.project(&s.points[3 * i], &p.uv[2 * i], &p.depth[i]) ? 1 : 0;
  return p;
}

std::vector<Seg> make_segments(const Strands& s, const Projected& p, int w, int h, float radius) {
  std::vector<Seg> segs;
  segs.reserve(s.num_points());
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
  return segs;
}

// Footprint at pixel centre (px, py): returns a (0 outside), t, and r = pixel - closest point.
inline float footprint(const Seg& g, float px, float py, float inv_r2, float opacity, float& t, float& rx, float& ry,
                       float& s) {
  const float wx = px - g.x0, wy = py - g.y0;
  t = (wx * g.dx + wy * g.dy) * g.inv_len2;
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  rx = wx - t * g.dx;
  ry = wy - t * g.dy;
  s = 1.0f - (rx * rx + ry * ry) * inv_r2;
  if (s <= 0) return 0;
  return opacity * s * s * s;
}

}  // namespace

RasterOutput rasterize(const Strands& strands, const Camera& camera, const RasterOptions& opt) {
  check(strands, camera, opt);
  const int W = camera.width, H = camera.height;
  if (W > 32767 || H > 32767) throw std::invalid_argument("rasterize: camera: image too large");
  const Projected proj = project_all(strands, camera);
  const std::vector<Seg> segs = make_segments(strands, proj, W, H, opt.radius_px);

  // Bin segments into tiles, in segment order.
  const int tw = (W + kTile - 1) / kTile, th = (H + kTile - 1) / kTile;
  std::vector<int64_t> start(size_t(tw) * th + 1, 0);
  for (const Seg& g : segs)
    for (int ty = g.py0 / kTile; ty <= g.py1 / kTile; ++ty)
      for (int tx = g.px0 / kTile; tx <= g.px1 / kTile; ++tx) ++start[size_t(ty) * tw + tx + 1];
  for (size_t i = 1; i < start.size(); ++i) start[i] += start[i - 1];
  std::vector<int32_t> list(size_t(start.back()));
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (size_t i = 0; i < segs.size(); ++i) {
      const Seg& g = segs[i];
      for (int ty = g.py0 / kTile; ty <= g.py1 / kTile; ++ty)
        for (int tx = g.px0 / kTile; tx <= g.px1 / kTile; ++tx) list[size_t(fill[size_t(ty) * tw + tx]++)] = int32_t(i);
    }
  }

  RasterOutput out;
  out.width = W;
  out.height = H;
  const size_t np = size_t(W) * H;
  out.alpha.assign(np, 0);
  out.orientation.assign(2 * np, 0);
  out.depth.assign(np, 0);
  out.depth_front.assign(np, 0);
  out.weight.assign(np, 0);
  const float inv_r2 = 1.0f / (opt.radius_px * opt.radius_px);
  const float op = opt.opacity, half = 0.5f * opt.opacity;

#pragma omp parallel for schedule(dynamic, 1) if (segs.size() > kParallelMin / 4)
  for (int tile = 0; tile < tw * th; ++tile) {
    const int tx = tile % tw, ty = tile / tw;
    const int x0 = tx * kTile, y0 = ty * kTile;
    float T[kTile * kTile], S[kTile * kTile], N0[kTile * kTile], N1[kTile * kTile], Z[kTile * kTile],
        F[kTile * kTile];
    for (int i = 0; i < kTile * kTile; ++i) { T[i] = 1; S[i] = N0[i] = N1[i] = Z[i] = 0; F[i] = INFINITY; }
    for (int64_t e = start[tile]; e < start[tile + 1]; ++e) {
      const Seg& g = segs[size_t(list[size_t(e)])];
      const int ja = std::max<int>(g.px0, x0), jb = std::min<int>(g.px1, x0 + kTile - 1);
      const int ia = std::max<int>(g.py0, y0), ib = std::min<int>(g.py1, y0 + kTile - 1);
      for (int i = ia; i <= ib; ++i) {
        const float py = float(i) + 0.5f;
        for (int j = ja; j <= jb; ++j) {
          float t, rx, ry, s;
          const float a = footprint(g, float(j) + 0.5f, py, inv_r2, op, t, rx, ry, s);
          if (a <= 0) continue;
          const int l = (i - y0) * kTile + (j - x0);
          const float z = g.z0 + t * g.dz;
          T[l] *= 1.0f - a;
          if (T[l] < 1e-30f) T[l] = 0;
          S[l] += a;
          N0[l] += a * g.c0;
          N1[l] += a * g.c1;
          Z[l] += a * z;
          if (a >= half && z < F[l]) F[l] = z;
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
  return out;
}

void rasterize_backward(const Strands& strands, const Camera& camera, const RasterOptions& opt,
                        const RasterOutput& fwd, const RasterGrad& grad, std::vector<float>& grad_points) {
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

  const Projected proj = project_all(strands, camera);
  const std::vector<Seg> segs = make_segments(strands, proj, W, H, opt.radius_px);
  const float inv_r2 = 1.0f / (opt.radius_px * opt.radius_px);
  const float op = opt.opacity;

  // Per segment: d loss / d (u0, v0, u1, v1, z0, z1).
  std::vector<float> sg(segs.size() * 6);
#pragma omp parallel for schedule(dynamic, 256) if (segs.size() > kParallelMin / 4)
  for (long long si = 0; si < (long long)segs.size(); ++si) {
    const Seg& g = segs[size_t(si)];
    double p0x = 0, p0y = 0, p1x = 0, p1y = 0, z0 = 0, z1 = 0, gc0 = 0, gc1 = 0;
    for (int i = g.py0; i <= g.py1; ++i) {
      const float py = float(i) + 0.5f;
      for (int j = g.px0; j <= g.px1; ++j) {
        float t, rx, ry, s;
        const float a = footprint(g, float(j) + 0.5f, py, inv_r2, op, t, rx, ry, s);
        if (a <= 0) continue;
        const size_t p = size_t(i) * W + j;
        const float inv = 1.0f / (fwd.weight[p] + opt.eps);
        const float z = g.z0 + t * g.dz;
        float da = 0, dz_pix = 0;
        if (gA) da += grad.alpha[p] * (1.0f - fwd.alpha[p]) / (1.0f - a);
        if (gO) {
          const float go0 = grad.orientation[2 * p], go1 = grad.orientation[2 * p + 1];
          da += (go0 * (g.c0 - fwd.orientation[2 * p]) + go1 * (g.c1 - fwd.orientation[2 * p + 1])) * inv;
          gc0 += double(go0 * a * inv);
          gc1 += double(go1 * a * inv);
        }
        if (gD) {
          da += grad.depth[p] * (z - fwd.depth[p]) * inv;
          dz_pix = grad.depth[p] * a * inv;
        }
        // a(r2): da/dr2 = -3 op s^2 / R^2; with t at the optimum (or clamped), dr2/dp0 = -2 (1-t) r,
        // dr2/dp1 = -2 t r.
        const float k = da * (-3.0f * op * s * s * inv_r2) * -2.0f;
        p0x += double(k * (1 - t) * rx);
        p0y += double(k * (1 - t) * ry);
        p1x += double(k * t * rx);
        p1y += double(k * t * ry);
        z0 += double(dz_pix * (1 - t));
        z1 += double(dz_pix * t);
        if (dz_pix != 0 && t > 0 && t < 1) {
          // Interior: z depends on the end points through t = (w . d) / |d|^2, w = pixel - p0.
          const float wx = float(j) + 0.5f - g.x0, wy = py - g.y0;
          const float q = dz_pix * g.dz * g.inv_len2;
          const float ax = wx - 2 * t * g.dx, ay = wy - 2 * t * g.dy;  // (w - 2 t d)
          p1x += double(q * ax);
          p1y += double(q * ay);
          p0x += double(q * (-g.dx - ax));
          p0y += double(q * (-g.dy - ay));
        }
      }
    }
    if ((gc0 != 0 || gc1 != 0) && g.inv_len2 > 0) {
      // c = ((dx^2 - dy^2), 2 dx dy) / L2.
      const double dx = g.dx, dy = g.dy, il4 = double(g.inv_len2) * g.inv_len2;
      const double ddx = gc0 * 4 * dx * dy * dy * il4 + gc1 * 2 * dy * (dy * dy - dx * dx) * il4;
      const double ddy = -gc0 * 4 * dy * dx * dx * il4 + gc1 * 2 * dx * (dx * dx - dy * dy) * il4;
      p1x += ddx; p1y += ddy; p0x -= ddx; p0y -= ddy;
    }
    float* o = &sg[6 * size_t(si)];
    o[0] = float(p0x); o[1] = float(p0y); o[2] = float(p1x); o[3] = float(p1y); o[4] = float(z0); o[5] = float(z1);
  }

  // Per point: sum the (at most two) segments it ends, in order, then chain through the projection.
  const size_t n = strands.num_points();
  std::vector<float> guv(3 * n, 0.0f);  // (du, dv, dz) per point
  for (size_t si = 0; si < segs.size(); ++si) {
    const float* o = &sg[6 * si];
    const size_t k = size_t(segs[si].point);
    guv[3 * k] += o[0]; guv[3 * k + 1] += o[1]; guv[3 * k + 2] += o[4];
    guv[3 * k + 3] += o[2]; guv[3 * k + 4] += o[3]; guv[3 * k + 5] += o[5];
  }
  grad_points.assign(3 * n, 0.0f);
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

}  // namespace perm::fit
