// Geometry textures fitted to hair files (PERM_REFERENCE §5.7, in our frame and on our head).
//
// Per hairstyle: every strand's root goes to normalised scalp uv (spherical map, rescale, clamp); every
// texel of an R x R grid takes the nearest root within `mask_radius` (normalised uv; mask = 1 there) and
// starts from the code of that root's strand; texels farther from every root get the code of an all-zero
// strand (as the official textures). Then Adam refines the texels that are some root's nearest texel:
// loss = L_geo (perm/hair.h) between decode(texel code at each root) and the strands, gradient = L_geo's
// point gradient times the decode basis transposed (GEMMs). Strands sharing a texel ("hash collisions")
// pull it toward their common best code; all other texels keep their initial codes.
// Units: those of the codec (ours: metres, Blender frame); the strands must be in the codec's frame.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <vector>

#include "perm/hair.h"
#include "perm/strands.h"
#include "perm/texture.h"

namespace perm {

class Head;
class StrandCodec;

struct TextureFitOptions {
  int resolution = 256;        // R: the texture is K x R x R
  float mask_radius = 0.01f;   // normalised uv (≈ 2.55 texels at R = 256), the official DIST_THRESHOLD
  int iterations = 500;        // Adam steps (0 = nearest-root initialisation only)
  // Adam step size in codec units. The official 0.001 is in centimetres; ours are metres, so the same step
  // is 1e-5 (0.001 m would move each coefficient by up to a millimetre per step, 100x the official rate).
  float learning_rate = 1e-5f;
  float beta1 = 0.9f, beta2 = 0.999f, eps = 1e-8f;  // torch.optim.Adam defaults, as the official fit
  // L_geo is evaluated on strands scaled by this factor (0 = to centimetres from the codec's units: 100 for
  // metres). L_geo's position term has units and its direction/curvature terms do not, so the official
  // balance (pos in cm) needs the scale; on metres the refinement would trade position for curvature.
  float loss_scale = 0.0f;
};

struct TextureFit {
  GeometryTexture texture;            // K x R x R codes + R x R mask
  std::vector<float> roots_uvw;       // #N*3 spherical (u, v, w) of every root, u and v not rescaled, w in codec units
  std::vector<int32_t> root_texels;   // #N nearest texel (row*R + col) of every root
  size_t refined_texels = 0;          // distinct nearest texels (the ones Adam moves)
  double position_error_initial = 0;  // mean point distance (codec units) of the strands decoded at their texel
  double position_error_final = 0;    //   ... before and after the refinement
  GeoLoss loss_initial, loss_final;   // L_geo (on strands in centimetres, see loss_scale) before and after
  double seconds = 0;
};

// Called after each Adam step with (step 1..iterations, L_geo); return false to stop early (cancel).
using FitCallback = std::function<bool(int step, const GeoLoss& loss)>;

// Fits a geometry texture to strands: nearest root per texel within mask_radius (normalised uv), then Adam on
// L_geo. strands: N >= 1 strands of exactly 100 points (resample first), finite, in the codec's frame (ours,
// metres). Throws std::invalid_argument (ValueError in Python) naming the problem (empty, wrong point count, bad
// options, empty codec).
// Python: returns a dict: coeffs (K, R, R), mask (R, R), roots_uvw (N, 3), root_texels (N,), refined_texels,
// position_error_initial/final (m), loss_initial/final.
TextureFit fit_texture(const Strands& strands, const Head& head, const StrandCodec& codec,
                       const TextureFitOptions& options = {}, const FitCallback& callback = nullptr);

// Nearest root (index into the #N roots) of every texel of an R x R grid within `radius` in normalised uv,
// or -1: roots_uv_hat is #N*2 (u_hat, v_hat) in [0,1]. Ties go to the lower root index. dist2 (optional)
// receives the squared distances (#R*R, +inf where -1). OpenMP.
std::vector<int32_t> nearest_root_per_texel(const float* roots_uv_hat, size_t n, int resolution, float radius,
                                            std::vector<float>* dist2 = nullptr);

}  // namespace perm
