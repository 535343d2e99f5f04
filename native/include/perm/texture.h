// Geometry textures: a hairstyle as a map over the scalp's normalised uv, each texel holding the codec
// coefficients of the strand growing there, plus a baldness mask (PERM_REFERENCE §3.5, §5.4-5.7).
//
// Layout: coeffs is channel-major (C, H, W) float32 like the official [64, 256, 256] arrays; texel
// (row, col) = (v_hat index, u_hat index); texel centre j sits at j/(R-1). mask (H, W): 1 = hair.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "perm/roots.h"

namespace perm {

class Head;
class StrandCodec;
struct ScalpBounds;

struct GeometryTexture {
  int channels = 0, height = 0, width = 0;
  std::vector<float> coeffs;  // #C*H*W
  std::vector<uint8_t> mask;  // #H*W, 1 = hair grows here
  float at(int c, int row, int col) const { return coeffs[(size_t(c) * height + row) * width + col]; }
};

// The 3D root of every texel of a resolution x resolution texture on the head (ray cast from the
// centroid, §5.3): roots (#R*R, row-major) with normals, valid[i] = 1 where the ray hits a scalp face.
struct TexelRoots {
  int resolution = 0;
  RootSet roots;               // #R*R entries; NaN where invalid
  std::vector<uint8_t> valid;  // #R*R
  size_t num_valid() const;
};
TexelRoots texel_roots(const Head& head, int resolution);

// Geometry texture files (safetensors): `texture` F32 [C, H, W], `mask` U8 [1, H, W], and __metadata__
// {"format": "perm-texture", "version": "1", ...extra}. Reading validates names, dtypes, shapes and mask values
// (0/1) and names the file in every error. Writing (this function) is atomic.
void write_texture(const std::string& path, const GeometryTexture& texture,
                   const std::map<std::string, std::string>& metadata = {});
// Read a geometry texture file: (coeffs (C, H, W), mask (H, W), metadata dict).
GeometryTexture read_texture(const std::string& path, std::map<std::string, std::string>* metadata = nullptr);

// Nearest texel (row, col) of every root for a texture of `resolution` (§5.6): roots #N*3 (our frame) ->
// texel index row*R + col, #N.
std::vector<int32_t> nearest_texels(const Head& head, const float* roots, size_t n, int resolution);
// The same for any scalp map: centroid [3] (our frame) and bounds (a model's configuration).
std::vector<int32_t> nearest_texels(const float* centroid, const ScalpBounds& bounds, const float* roots, size_t n,
                                    int resolution);

}  // namespace perm
