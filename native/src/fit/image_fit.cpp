// Image targets, the combined image loss and the point-fitting loop.
#include "perm/fit/image_fit.h"
#include "perm/file.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <stdexcept>

#include "perm/fit/losses.h"

namespace perm::fit {

Image read_image(const std::string& path) {
  const std::string bytes = read_file(path, size_t(512) << 20, "image");
  const auto* magic = reinterpret_cast<const unsigned char*>(bytes.data());
  const size_t got = bytes.size();
  if (got >= 3 && magic[0] == 0xFF && magic[1] == 0xD8 && magic[2] == 0xFF)
    throw std::runtime_error(path + ": JPEG images are not supported by this build; convert it to PNG "
                             "(e.g. `convert in.jpg out.png`)");
  if (got < 8 || !(magic[0] == 0x89 && magic[1] == 'P' && magic[2] == 'N' && magic[3] == 'G'))
    throw std::runtime_error(path + ": not a PNG image (expected the PNG signature)");
  return decode_png(magic, got, path);
}

std::vector<float> hair_mask(const Image& image, const Image* mask, const std::string& iname,
                             const std::string& mname) {
  if (image.width < 1 || image.height < 1 || image.channels < 1 || image.channels > 4 ||
      image.pixels.size() != size_t(image.width) * image.height * image.channels)
    throw std::invalid_argument(iname + ": inconsistent or empty image");
  const size_t np = size_t(image.width) * image.height;
  std::vector<float> m(np);
  if (mask) {
    if (mask->width != image.width || mask->height != image.height)
      throw std::invalid_argument(mname + ": mask is " + std::to_string(mask->width) + "x" +
                                  std::to_string(mask->height) + " but " + iname + " is " +
                                  std::to_string(image.width) + "x" + std::to_string(image.height) +
                                  "; expected the same size");
    if (mask->pixels.size() != np * size_t(mask->channels) || mask->channels < 1)
      throw std::invalid_argument(mname + ": inconsistent mask image");
    // Grey: the value; grey+alpha / RGBA: the alpha; RGB: the first channel.
    const int c = mask->channels, ch = (c == 2 || c == 4) ? c - 1 : 0;
    for (size_t p = 0; p < np; ++p) m[p] = float(mask->pixels[p * c + ch]) / 255.0f;
  } else {
    const int c = image.channels;
    if (c != 2 && c != 4)
      throw std::invalid_argument(iname + ": no hair mask given and the image has no alpha channel; pass --mask "
                                  "or an RGBA/grey+alpha PNG");
    for (size_t p = 0; p < np; ++p) m[p] = float(image.pixels[p * c + c - 1]) / 255.0f;
  }
  size_t on = 0;
  for (float v : m) on += v > 0.5f;
  const std::string src = mask ? mname : iname + " (alpha)";
  if (on < 16) throw std::invalid_argument(src + ": the hair mask is empty (" + std::to_string(on) + " pixels > 0.5)");
  if (on == np) throw std::invalid_argument(src + ": the hair mask covers the whole image; expected hair and background");
  return m;
}

ImageTarget make_target(const Image& image, const Image* mask, const Camera& camera, const float lo[3],
                        const float hi[3], const OrientationOptions* oo, const std::string& iname,
                        const std::string& mname) {
  camera.validate("camera");
  if (camera.width != image.width || camera.height != image.height)
    throw std::invalid_argument("camera: image size " + std::to_string(camera.width) + "x" +
                                std::to_string(camera.height) + " differs from " + iname + " (" +
                                std::to_string(image.width) + "x" + std::to_string(image.height) + ")");
  check_in_view(camera, lo, hi, "camera");
  ImageTarget t;
  t.width = image.width;
  t.height = image.height;
  t.mask = hair_mask(image, mask, iname, mname);
  t.image = image;
  if (oo) t.orientation = orientation_map(grey_of(image), image.width, image.height, *oo);
  return t;
}

ImageLossTerms image_loss(const Strands& strands, const Camera& camera, const ImageTarget& target,
                          const RasterOptions& raster, const ImageLossWeights& w, const SdfGrid* sdf,
                          const std::vector<float>* rest, std::vector<float>* grad_points, RasterOutput* rendered,
                          RasterWorkspace* workspace) {
  if (camera.width != target.width || camera.height != target.height)
    throw std::invalid_argument("image_loss: camera and target sizes differ");
  RasterOutput r = rasterize(strands, camera, raster, workspace);
  const size_t np = size_t(target.width) * target.height;
  ImageLossTerms L;
  RasterGrad g;
  const bool need = grad_points != nullptr;
  std::vector<float> tmp;
  if (w.mask_iou != 0) {
    L.mask_iou = mask_iou_loss(r.alpha, target.mask, need ? &tmp : nullptr);
    L.total += w.mask_iou * L.mask_iou;
    if (need) {
      g.alpha.assign(np, 0);
      for (size_t p = 0; p < np; ++p) g.alpha[p] += w.mask_iou * tmp[p];
    }
  }
  if (w.mask_bce != 0) {
    L.mask_bce = mask_bce_loss(r.alpha, target.mask, need ? &tmp : nullptr);
    L.total += w.mask_bce * L.mask_bce;
    if (need) {
      if (g.alpha.empty()) g.alpha.assign(np, 0);
      for (size_t p = 0; p < np; ++p) g.alpha[p] += w.mask_bce * tmp[p];
    }
  }
  if (w.orientation != 0 && !target.orientation.phi.empty()) {
    L.orientation = orientation_loss(r.orientation, target.orientation.phi, target.orientation.confidence,
                                     target.mask, need ? &tmp : nullptr);
    L.total += w.orientation * L.orientation;
    if (need) {
      g.orientation = tmp;
      for (float& v : g.orientation) v *= w.orientation;
    }
  }
  if (need) rasterize_backward(strands, camera, raster, r, g, *grad_points, workspace);
  if (sdf && w.penetration != 0) {
    L.penetration = penetration_loss(strands, *sdf, w.penetration_margin, need ? &tmp : nullptr);
    L.total += w.penetration * L.penetration;
    if (need)
      for (size_t i = 0; i < tmp.size(); ++i) (*grad_points)[i] += w.penetration * tmp[i];
  }
  if (rest && w.length != 0) {
    L.length = length_loss(strands, *rest, need ? &tmp : nullptr);
    L.total += w.length * L.length;
    if (need)
      for (size_t i = 0; i < tmp.size(); ++i) (*grad_points)[i] += w.length * tmp[i];
  }
  size_t inter = 0, uni = 0;
  for (size_t p = 0; p < np; ++p) {
    const bool a = r.alpha[p] > 0.5f, m = target.mask[p] > 0.5f;
    inter += a && m;
    uni += a || m;
  }
  L.iou = uni ? float(double(inter) / double(uni)) : 1.0f;
  if (rendered) *rendered = std::move(r);
  else if (workspace) workspace->recycle(std::move(r));
  return L;
}

PointFitResult fit_points(const Strands& init, const Camera& camera, const ImageTarget& target, const SdfGrid* sdf,
                          const PointFitOptions& o, const std::function<bool(const FitProgress&)>& progress,
                          const std::atomic<bool>* cancel) {
  init.validate("fit_points: initial strands");
  if (o.iterations < 0 || o.iterations > 100000)
    throw std::invalid_argument("fit_points: iterations: expected 0..100000");
  if (!(o.lr > 0 && o.lr < 1)) throw std::invalid_argument("fit_points: lr: expected a value in (0, 1) metres");
  PointFitResult res;
  Strands s = init;
  const std::vector<float> rest = rest_lengths(init);
  std::vector<uint8_t> fixed(init.num_points(), 0);
  if (o.fix_roots)
    for (size_t i = 0; i < init.num_strands(); ++i)
      if (init.strand_size(i) > 0) fixed[size_t(init.offsets[i])] = 1;
  const size_t n = s.points.size();
  std::vector<float> m(n, 0), v(n, 0), grad;
  RasterWorkspace ws;  // the rasteriser's buffers, reused from step to step
  const float b1 = 0.9f, b2 = 0.999f, eps = 1e-8f;
  res.strands = s;
  res.best.total = INFINITY;
  for (int it = 0; it <= o.iterations; ++it) {
    if (cancel && cancel->load()) {
      res.cancelled = true;
      break;
    }
    const ImageLossTerms L = image_loss(s, camera, target, o.raster, o.weights, sdf, &rest, &grad, nullptr, &ws);
    res.history.push_back(L);
    if (L.total < res.best.total) {
      res.best = L;
      res.strands = s;
    }
    if (progress && !progress(FitProgress{it, o.iterations, L})) {
      res.cancelled = true;
      break;
    }
    if (it == o.iterations) break;
    // Adam (bias-corrected), per coordinate.
    const float c1 = 1 - std::pow(b1, float(it + 1)), c2 = 1 - std::pow(b2, float(it + 1));
#pragma omp parallel for schedule(static) if (n > 60000)
    for (long long i = 0; i < (long long)n; ++i) {
      if (fixed[size_t(i) / 3]) continue;
      m[i] = b1 * m[i] + (1 - b1) * grad[i];
      v[i] = b2 * v[i] + (1 - b2) * grad[i] * grad[i];
      s.points[i] -= o.lr * (m[i] / c1) / (std::sqrt(v[i] / c2) + eps);
    }
  }
  return res;
}

Image fit_overlay(const ImageTarget& t, const RasterOutput& r) {
  const int W = t.width, H = t.height;
  const size_t np = size_t(W) * H;
  if (r.width != W || r.height != H) throw std::invalid_argument("fit_overlay: rendered and target sizes differ");
  const Image col = orientation_image(r.orientation, std::vector<float>(np, 1.0f), W, H);
  Image out;
  out.width = W;
  out.height = H;
  out.channels = 3;
  out.pixels.resize(3 * np);
  const bool has = t.image.width == W && t.image.height == H && !t.image.pixels.empty();
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const size_t p = size_t(y) * W + x;
      float base[3] = {0, 0, 0};
      if (has) {
        const int c = t.image.channels;
        for (int k = 0; k < 3; ++k) base[k] = 0.5f * t.image.pixels[p * c + (c >= 3 ? k : 0)];
      }
      const float a = std::min(1.0f, r.alpha[p] * 1.2f);
      for (int k = 0; k < 3; ++k) base[k] = (1 - a) * base[k] + a * col.pixels[3 * p + k];
      // Target mask outline: a mask pixel with a non-mask 4-neighbour.
      const bool in = t.mask[p] > 0.5f;
      bool edge = false;
      if (in)
        for (auto [dx, dy] : {std::pair{1, 0}, {-1, 0}, {0, 1}, {0, -1}}) {
          const int xx = x + dx, yy = y + dy;
          if (xx < 0 || yy < 0 || xx >= W || yy >= H || t.mask[size_t(yy) * W + xx] <= 0.5f) edge = true;
        }
      for (int k = 0; k < 3; ++k) out.pixels[3 * p + k] = edge ? 255 : uint8_t(std::lround(std::clamp(base[k], 0.f, 255.f)));
    }
  return out;
}

}  // namespace perm::fit
