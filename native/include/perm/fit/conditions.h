// Condition renders (the paper's hair-conditioned image generation): the hair's mask, depth, line map and
// orientation map from any camera, as 8-bit images (the structure inputs text-to-image tools take).
#pragma once

#include <string>

#include "perm/fit/camera.h"
#include "perm/fit/raster.h"
#include "perm/image.h"
#include "perm/strands.h"

namespace perm::fit {

struct ConditionOptions {
  RasterOptions raster{1.5f, 0.7f, 1e-4f};  // mask / depth / orientation footprint
  float line_radius_px = 0.7f;             // thin strands for the line map
  int line_max_strands = 1000;             // every k-th strand so lines stay legible (0 = all)
  // raster.occluder (e.g. occluder_depth(head.bvh(), camera)) hides hair behind the head in every map.
};

struct ConditionImages {
  Image mask;         // grey: 255 * alpha
  Image depth;        // grey: near hair white, far hair dark (normalised over the hair's depth range), 0 = none
  Image lines;        // grey: white strand lines + the silhouette outline on black
  Image orientation;  // RGB: hue = 2 phi, value = coverage (perm/fit/orientation.h colouring)
  float depth_near = 0, depth_far = 0;  // metres, the range mapped to 255..1
};

// Condition renders (hair behind `head`, a perm.Head or perm.UserHead in the camera's frame, hidden) as uint8 arrays:
// mask (H, W), depth (H, W; near white), lines (H, W), orientation (H, W, 3).
ConditionImages render_conditions(const Strands& strands, const Camera& camera, const ConditionOptions& options = {});
// Writes mask.png, depth.png, lines.png, orientation.png into the existing directory `dir`.
void write_conditions(const std::string& dir, const ConditionImages& images);

}  // namespace perm::fit
