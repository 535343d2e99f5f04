// Single-view image fit, image side: the target (image, hair mask, orientation map), the combined image
// loss on strand points with its gradient, and a fitting loop that optimises the points directly (Adam).
// The model-side fit (theta, beta through perm/model/perm.h) uses image_loss() for d loss / d points.
#pragma once

#include <atomic>
#include <functional>
#include <string>
#include <vector>

#include "perm/bvh.h"
#include "perm/fit/camera.h"
#include "perm/fit/orientation.h"
#include "perm/fit/raster.h"
#include "perm/image.h"
#include "perm/strands.h"

namespace perm::fit {

struct ImageTarget {
  int width = 0, height = 0;
  std::vector<float> mask;         // #H*W in [0, 1]: hair
  OrientationMap orientation;      // phi and confidence #H*W (empty = no orientation term)
  Image image;                     // the decoded input (for overlays); may be empty
};

// Decode an image file (PNG; JPEG and anything else -> a clear error naming the file and the format).
Image read_image(const std::string& path);

// The hair mask as #H*W in [0, 1]: from `mask` (grey, or the alpha / first channel of a colour image) if
// given, else from the image's alpha channel. Throws std::invalid_argument, naming `image_name` /
// `mask_name`, if the sizes differ, there is no alpha and no mask, or the mask is empty (< 16 pixels > 0.5)
// or covers the whole image.
std::vector<float> hair_mask(const Image& image, const Image* mask, const std::string& image_name = "image",
                             const std::string& mask_name = "mask");

// Everything checked before long work starts: camera valid and of the image's size, the head box in view
// (check_in_view), mask valid; then the orientation map is computed (when options != nullptr).
ImageTarget make_target(const Image& image, const Image* mask, const Camera& camera, const float head_lo[3],
                        const float head_hi[3], const OrientationOptions* orientation_options,
                        const std::string& image_name = "image", const std::string& mask_name = "mask");

struct ImageLossWeights {
  float mask_iou = 1.0f;
  float mask_bce = 0.0f;
  float orientation = 0.1f;
  float penetration = 100.0f;  // per m^2 of squared penetration depth
  float penetration_margin = 0.001f;  // m
  float length = 1.0f;         // inextensibility (point fits only; rest lengths given)
};

struct ImageLossTerms {
  float total = 0, mask_iou = 0, mask_bce = 0, orientation = 0, penetration = 0, length = 0;
  float iou = 0;  // hard IoU of (alpha > 0.5) against (mask > 0.5), for reports
};

// Loss of strands seen by `camera` against `target`, and d loss / d points (#P*3) if grad_points != null.
// sdf may be null (no penetration term); rest may be null (no length term). A fit loop passes its
// RasterWorkspace (perm/fit/raster.h): the same values, without fresh buffers every step.
ImageLossTerms image_loss(const Strands& strands, const Camera& camera, const ImageTarget& target,
                          const RasterOptions& raster, const ImageLossWeights& weights, const SdfGrid* sdf,
                          const std::vector<float>* rest, std::vector<float>* grad_points,
                          RasterOutput* rendered = nullptr, RasterWorkspace* workspace = nullptr);

struct PointFitOptions {
  int iterations = 150;
  float lr = 1e-3f;             // Adam step, metres
  bool fix_roots = true;        // point 0 of each strand stays on the scalp
  RasterOptions raster;
  ImageLossWeights weights;
};

struct FitProgress {
  int iteration = 0, iterations = 0;
  ImageLossTerms terms;
};

struct PointFitResult {
  Strands strands;                 // the best iterate (lowest total loss)
  ImageLossTerms best;
  std::vector<ImageLossTerms> history;  // one per iteration
  bool cancelled = false;
};

// Adam on the strand points (roots fixed if asked) against a hair mask (H, W) [and an image's orientation map;
// the head's SDF occludes hair behind it and adds the penetration term; length_weight: inextensibility].
// progress (optional) is called after every iteration and may return false to stop; cancel (optional) is polled
// every iteration. Returns the best iterate so far in either case.
// Python: head is a perm.Head; progress(iteration, iterations, terms); returns (strands, best terms, history,
// cancelled).
PointFitResult fit_points(const Strands& init, const Camera& camera, const ImageTarget& target,
                          const SdfGrid* sdf, const PointFitOptions& options,
                          const std::function<bool(const FitProgress&)>& progress = {},
                          const std::atomic<bool>* cancel = nullptr);

// Overlay for reports: the input image dimmed, rendered coverage tinted by the rendered orientation
// colour, the target mask outline in white. RGB, the image's size.
Image fit_overlay(const ImageTarget& target, const RasterOutput& rendered);

}  // namespace perm::fit
