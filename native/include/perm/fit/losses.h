// Image-fit losses with gradients. Image arrays are #H*W row-major (top row first), like RasterOutput.
// Each returns the loss and, if `grad` is non-null, writes (resizes) d loss / d input.
#pragma once

#include <cstddef>
#include <vector>

#include "perm/bvh.h"
#include "perm/strands.h"

namespace perm::fit {

// Soft IoU loss: 1 - sum(alpha m) / (sum(alpha) + sum(m) - sum(alpha m) + eps), alpha, target (H, W) in [0, 1],
// and its gradient (the shape of alpha).
// C++: alpha, target #H*W; grad (optional) receives the gradient.
// Python: returns (loss, gradient).
float mask_iou_loss(const std::vector<float>& alpha, const std::vector<float>& target, std::vector<float>* grad,
                    float eps = 1e-6f);

// Mean binary cross-entropy over pixels and its gradient, alpha clamped to [1e-6, 1 - 1e-6] (zero gradient where
// clamped).
// Python: returns (loss, gradient).
float mask_bce_loss(const std::vector<float>& alpha, const std::vector<float>& target, std::vector<float>* grad);

// Confidence-weighted orientation loss inside the target mask:
//   L = sum_p w_p (1 - o_p . (cos 2phi_p, sin 2phi_p)) / (sum_p w_p + eps),   w_p = confidence_p * mask_p,
// o = the rendered orientation ((H, W, 2), RasterOutput::orientation, |o| <= 1), phi = the target orientation
// ((H, W) radians, perm/fit/orientation.h). With |o| = 1 this is 1 - cos 2(phi_rendered - phi); mixed or
// missing rendered directions (|o| < 1) cost more. Also d L / d o (H, W, 2).
// C++: the arrays are flat (#H*W, #H*W*2); grad (optional) receives d L / d o.
// Python: returns (loss, d loss / d orientation).
float orientation_loss(const std::vector<float>& orientation, const std::vector<float>& target_phi,
                       const std::vector<float>& confidence, const std::vector<float>& mask, std::vector<float>* grad,
                       float eps = 1e-6f);

// Head penetration: mean over the strands' points (excluding each strand's root when skip_roots) of
// max(0, margin - sdf(p))^2, sdf from the head's signed-distance grid (Head::sdf_grid(), metres, negative
// inside). grad: #P*3 (zero rows for roots). Points outside the grid count as outside.
float penetration_loss(const Strands& strands, const SdfGrid& sdf, float margin, std::vector<float>* grad,
                       bool skip_roots = true);

// Inextensibility regulariser for point fits: mean over segments of (|p_k+1 - p_k| - l_k)^2 / l_k^2, with
// rest lengths l (#segments in strand order, from rest_lengths()). grad: #P*3.
float length_loss(const Strands& strands, const std::vector<float>& rest, std::vector<float>* grad);
std::vector<float> rest_lengths(const Strands& strands);

}  // namespace perm::fit
