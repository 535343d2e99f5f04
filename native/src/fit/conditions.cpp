// Condition renders: mask, depth, lines and orientation from the soft rasteriser.
#include "perm/fit/conditions.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <stdexcept>

#include "perm/fit/orientation.h"

namespace perm::fit {
namespace {

Image grey(int w, int h) {
  Image g;
  g.width = w;
  g.height = h;
  g.channels = 1;
  g.pixels.assign(size_t(w) * h, 0);
  return g;
}

}  // namespace

ConditionImages render_conditions(const Strands& strands, const Camera& camera, const ConditionOptions& o) {
  if (o.line_max_strands < 0) throw std::invalid_argument("render_conditions: line_max_strands: expected >= 0");
  const RasterOutput r = rasterize(strands, camera, o.raster);
  const int W = camera.width, H = camera.height;
  const size_t np = size_t(W) * H;
  ConditionImages out;
  out.mask = grey(W, H);
  for (size_t p = 0; p < np; ++p) out.mask.pixels[p] = uint8_t(std::lround(255 * std::clamp(r.alpha[p], 0.f, 1.f)));

  // Depth: the front-most well-covered hair, near = white.
  float lo = INFINITY, hi = -INFINITY;
  for (size_t p = 0; p < np; ++p)
    if (r.depth_front[p] > 0) { lo = std::min(lo, r.depth_front[p]); hi = std::max(hi, r.depth_front[p]); }
  out.depth = grey(W, H);
  if (std::isfinite(lo)) {
    out.depth_near = lo;
    out.depth_far = hi;
    const float span = std::max(hi - lo, 1e-6f);
    for (size_t p = 0; p < np; ++p)
      if (r.depth_front[p] > 0)
        out.depth.pixels[p] = uint8_t(std::lround(255 - 254 * std::clamp((r.depth_front[p] - lo) / span, 0.f, 1.f)));
  }

  // Lines: a thin render of a subset of strands, plus the silhouette of the mask.
  Strands sub;
  const size_t C = strands.num_strands();
  const size_t step = (o.line_max_strands > 0 && C > size_t(o.line_max_strands))
                          ? (C + size_t(o.line_max_strands) - 1) / size_t(o.line_max_strands) : 1;
  if (step == 1) sub = strands;
  else
    for (size_t i = 0; i < C; i += step) sub.add_strand(strands.strand(i), strands.strand_size(i));
  RasterOptions thin = o.raster;
  thin.radius_px = o.line_radius_px;
  thin.opacity = 0.6f;
  const RasterOutput l = rasterize(sub, camera, thin);
  out.lines = grey(W, H);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const size_t p = size_t(y) * W + x;
      float v = l.alpha[p];
      const bool in = r.alpha[p] > 0.5f;
      if (in)
        for (auto [dx, dy] : {std::pair{1, 0}, {-1, 0}, {0, 1}, {0, -1}}) {
          const int xx = x + dx, yy = y + dy;
          if (xx < 0 || yy < 0 || xx >= W || yy >= H || r.alpha[size_t(yy) * W + xx] <= 0.5f) v = 1;
        }
      out.lines.pixels[p] = uint8_t(std::lround(255 * std::clamp(v, 0.f, 1.f)));
    }
  out.orientation = orientation_image(r.orientation, r.alpha, W, H);
  return out;
}

void write_conditions(const std::string& dir, const ConditionImages& c) {
  if (!std::filesystem::is_directory(dir)) throw std::runtime_error(dir + ": not a directory");
  write_png(dir + "/mask.png", c.mask);
  write_png(dir + "/depth.png", c.depth);
  write_png(dir + "/lines.png", c.lines);
  write_png(dir + "/orientation.png", c.orientation);
}

}  // namespace perm::fit
