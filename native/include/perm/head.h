// Our own procedural head: a smooth implicit surface (smooth union of ellipsoids and capsules: cranium,
// forehead, face, cheeks, brow ridge, nose, lips, jaw, chin, ears, neck) polygonised by marching
// tetrahedra into a watertight, consistently oriented (counter-clockwise seen from outside) triangle mesh,
// then decimated by shortest-edge collapse (topology-preserving, vertices re-projected onto the surface).
//
// Frame: metres, +Z up, face looking toward -Y, symmetric about x = 0. Origin: midway between the two
// tragions (the ear notches), at tragion height. Deterministic: the same parameters give the same bits.
#pragma once

#include <cstddef>
#include <string>

#include "perm/mesh.h"

namespace perm {

struct HeadParams {
  float cell = 0.0035f;    // polygonisation grid spacing, metres
  size_t target_triangles = 30000;  // shortest-edge collapse down to this many triangles (0 = keep all)
  float neck_bottom = -0.165f;  // z of the flat cut closing the neck, metres
};

// Signed distance (approximate, metres) of the implicit head at p (our frame); negative inside.
float head_implicit(const float p[3], const HeadParams& params = {});

// The polygonised head. Throws std::invalid_argument for a cell outside [1 mm, 2 cm].
Mesh make_head(const HeadParams& params = {});

// Reference landmarks of the generator (our frame, metres), used for the hairline and measurements.
struct HeadLandmarks {
  float glabella_z = 0.030f;     // height of the brow ridge / glabella
  float tragion_x = 0.0725f;     // half of the ear-to-ear (tragion) distance
  float ear_lobe_z = -0.030f;    // bottom of the ear lobes
  float chin_y = -0.083f;        // depth of the chin centre
};
HeadLandmarks head_landmarks();

}  // namespace perm
