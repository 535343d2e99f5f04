// Differentiable soft rasteriser for strands: coverage, 2D orientation and depth images with gradients
// back to the 3D strand points.
//
// Every segment (p_k, p_k+1) of every strand is projected (perm/fit/camera.h) and splatted with a smooth,
// compactly supported footprint of the pixel centre's distance r to the projected segment:
//   a = opacity * (1 - r^2 / R^2)^3  for r < R (radius_px), else 0          (C2, close to a Gaussian of sigma R/3)
// and accumulated per pixel over every segment i that touches it:
//   alpha = 1 - prod_i (1 - a_i)                                  soft coverage in [0, 1)
//   orientation = sum_i a_i (cos 2phi_i, sin 2phi_i) / (sum_i a_i + eps)  2D direction, 180-degree symmetric
//   depth = sum_i a_i z_i / (sum_i a_i + eps)                       coverage-weighted depth (m)
// phi_i = atan2(dv, du) of the projected segment in pixel coordinates (u right, v DOWN); z_i = depth of
// the closest point on the segment. depth_front (not differentiable) is the nearest z_i with a_i >= opacity/2.
// Segments with an end behind the near plane are dropped. Degenerate (zero-length) projections carry no
// orientation. Deterministic: binned into 16x16 tiles in segment order, no atomics; OpenMP over tiles.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "perm/bvh.h"
#include "perm/fit/camera.h"
#include "perm/strands.h"

namespace perm::fit {

struct RasterOptions {
  float radius_px = 1.5f;  // footprint support radius R, pixels
  float opacity = 0.7f;    // peak per-segment coverage in (0, 1); > 0.5 so one strand counts as covered
  float eps = 1e-4f;       // in the orientation / depth normalisation
  // Optional occluder (e.g. the head, occluder_depth()): #H*W depths in metres (INFINITY = none). A
  // segment's footprint is hidden at pixels where its depth is beyond the occluder's (a step: no gradient
  // flows through visibility). Must outlive the call.
  const std::vector<float>* occluder = nullptr;
};

// Depth (metres along the camera's -Z) of the head seen through every pixel centre (the first hit of the ray
// against the mesh's BVH), (H, W), INFINITY where the ray misses. OpenMP.
std::vector<float> occluder_depth(const MeshBVH& bvh, const Camera& camera);

struct RasterOutput {
  int width = 0, height = 0;
  std::vector<float> alpha;        // #H*W, row-major, top row first
  std::vector<float> orientation;  // #H*W*2 (cos 2phi, sin 2phi) weighted average, |.| <= 1
  std::vector<float> depth;        // #H*W metres (0 where nothing is drawn)
  std::vector<float> depth_front;  // #H*W metres, nearest well-covered segment (0 = none)
  std::vector<float> weight;       // #H*W sum_i a_i (kept for the backward pass)
  uint64_t pass = 0;               // the rasterize() call with a workspace that made it (0: none)
};

// Gradients of a scalar loss with respect to the outputs (each may be empty = zero).
struct RasterGrad {
  std::vector<float> alpha;        // #H*W
  std::vector<float> orientation;  // #H*W*2
  std::vector<float> depth;        // #H*W
};

// Buffers a loop of forward / backward passes reuses from step to step (an image fit: no fresh pages per
// step), and the forward pass's projected, binned segments, which the backward pass of the same strands (same
// points buffer and count, camera size and radius) takes instead of making them again. One per loop; not for
// two threads at once. Without one, each call allocates its own.
class RasterWorkspace {
 public:
  RasterWorkspace();
  ~RasterWorkspace();
  RasterWorkspace(RasterWorkspace&&) noexcept;
  RasterWorkspace& operator=(RasterWorkspace&&) noexcept;
  // Hands a forward output's arrays back for the next rasterize() to fill (the caller is done with it).
  void recycle(RasterOutput&& out);
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Soft strand rasteriser, forward: alpha (H, W), orientation (H, W, 2) = weighted (cos 2phi, sin 2phi), depth
// (H, W) m, depth_front (H, W) m, weight (H, W). strands: world points (metres, our frame). Throws
// std::invalid_argument (ValueError in Python) for invalid strands, camera or options.
// Python: returns a dict of those arrays.
RasterOutput rasterize(const Strands& strands, const Camera& camera, const RasterOptions& options = {},
                       RasterWorkspace* workspace = nullptr);

// Backward: d loss / d strand points (P, 3) from the output gradients d loss / d alpha (H, W), orientation (H, W,
// 2), depth (H, W), given the forward output of the same strands, camera and options.
// C++: written to grad_points (#P*3, resized).
// Python: a gradient given as None is 0.
void rasterize_backward(const Strands& strands, const Camera& camera, const RasterOptions& options,
                        const RasterOutput& forward, const RasterGrad& grad, std::vector<float>& grad_points,
                        RasterWorkspace* workspace = nullptr);

}  // namespace perm::fit
