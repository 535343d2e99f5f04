// Dense 2D orientation map of an image with per-pixel confidence, from a bank of oriented Gabor filters
// (several scales x K orientations), as the hair-capture literature does (Paris et al. 2004; Chai et al. 2012).
//
// Filter of strand direction theta (pixel coordinates: u right, v DOWN, theta = atan2(dv, du) in [0, pi)),
// wavelength lambda across the strand, quadrature pair (complex), applied by FFT:
//   g(x) = exp(-(s^2 / (2 sa^2) + n^2 / (2 sc^2))) exp(2 pi i n / lambda),  s = x.(cos, sin), n = x.(-sin, cos),
//   sa = along_ratio * lambda, sc = across_ratio * lambda; peak gain 1 at the matched frequency.
// Response F(theta) = sum over scales of |g * I|. Per pixel: phi = argmax F (refined by a parabola through
// the neighbouring bins, so the error is far below pi/K), and
//   confidence = sqrt( sum_k d(theta_k, phi)^2 (F(phi) - F(theta_k))^2 / sum_k d(theta_k, phi)^2 ) / (F(phi) + e)
// (Paris' variance, divided by the peak so it lies in [0, 1]; e = 0.1 * mean peak response keeps flat
// regions low). d = angular distance modulo pi. Optional refinement (iterations > 1): each extra iteration
// smooths the doubled-angle field confidence * (cos 2phi, sin 2phi) with a Gaussian of sigma = min lambda / 2
// and multiplies the confidence by the local coherence (isolated, inconsistent directions fade).
#pragma once

#include <string>
#include <vector>

#include "perm/image.h"

namespace perm::fit {

struct OrientationOptions {
  int orientations = 32;                          // K >= 4
  std::vector<float> wavelengths = {4, 8, 16};    // lambda per scale, pixels (each in [2, 256])
  float along_ratio = 1.0f;                        // sa / lambda
  float across_ratio = 0.5f;                       // sc / lambda
  int iterations = 1;                              // 1 = no refinement (1..10)
};

struct OrientationMap {
  int width = 0, height = 0;
  std::vector<float> phi;         // #H*W radians in [0, pi), pixel coordinates (v down)
  std::vector<float> confidence;  // #H*W in [0, 1]
};

// Gabor orientation map of a grey image (any scale; a PNG as [0, 1]): phi (H, W) radians in [0, pi), pixel
// coordinates with v down, and confidence (H, W) in [0, 1]. Throws std::invalid_argument (ValueError in Python)
// for bad sizes/options.
// C++: grey is #H*W intensities.
// Python: an image (H, W) float, or uint8 (H, W[, C]) scaled to [0, 1]; returns (phi, confidence).
OrientationMap orientation_map(const std::vector<float>& grey, int width, int height,
                               const OrientationOptions& options = {});

// Luminance (Rec. 709) of an 8-bit image in [0, 1], #H*W; alpha is ignored.
std::vector<float> grey_of(const Image& image);

// Colour view (H, W, 3) RGB: hue = 2 phi (so opposite directions share a colour), value = confidence (x mask if
// given, (H, W) in [0, 1]).
//
// Python fit.orientation_image: Colour view (H, W, 3) uint8 of an orientation map, phi (H, W) and confidence
// (H, W): hue = 2 phi (so opposite directions share a colour), value = confidence.
Image orientation_image(const OrientationMap& map, const std::vector<float>* mask = nullptr);
// Same colouring for rendered (cos 2phi, sin 2phi) vectors (#H*W*2), value = |vector| x alpha.
Image orientation_image(const std::vector<float>& vectors, const std::vector<float>& alpha, int width, int height);

// float32 .npy array of shape (H, W, 2): [..., 0] = phi, [..., 1] = confidence.
void write_orientation_npy(const std::string& path, const OrientationMap& map);

}  // namespace perm::fit
