// Mirror augmentation: a hairstyle reflected through our head's symmetry plane x = 0 (Blender frame).
//
// Strands: x -> -x for every point (roots included), strand order kept. Textures: the spherical map sends
// x -> -x to u -> 1 - u, so column j of the mirror holds the mirrored strand of the texel at 1 - u(j), and
// each code becomes the code of the mirrored strand, c' = E·M·(d0 + Dᵀc) + e0 (M negates x; a K x K affine
// map, exact when the codec's subspace is closed under mirroring, as for a codec fitted with mirrored
// strands, see train_codec). Column j maps onto column R-1-j only if the scalp bounds are symmetric
// (u_min + u_max = 1). Our head's are (0.24253 + 0.75747 = 1 to float precision). The official bounds are
// not (0.1870 + 0.8018 = 0.9888, PERM_REFERENCE §9.11): there the mirror of texel column j sits 4.6
// texels away from column R-1-j. mirror_texture resamples the source column for each output column
// (nearest), so it is right for any bounds; output texels whose source falls outside the scalp box are bald.
#pragma once

#include "perm/scalp.h"
#include "perm/strands.h"
#include "perm/texture.h"

namespace perm {
class StrandCodec;
}

namespace perm::train {

// Strands mirrored through x = 0.
Strands mirror_strands(const Strands& strands);
// In place on #N*3 points or directions.
void mirror_points(float* xyz, size_t n);

// Mirrors a texture (K, R, R) + mask (R, R) through x = 0 (u -> 1 - u), with the codes of the mirrored strands: K
// <= codec.num_coeffs() (coefficients 0..K-1); bald output texels get the code of the all-zero strand
// (codec.encode_offset()). bounds: the scalp bounds the texture was made with.
GeometryTexture mirror_texture(const GeometryTexture& texture, const StrandCodec& codec, const ScalpBounds& bounds);

}  // namespace perm::train
