// Private to register/: mesh helpers and the two halves of the fit that register.cpp strings together.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <vector>

#include "perm/mesh.h"
#include "perm/register.h"

namespace perm {
class MeshBVH;
}

namespace perm::register_detail {

struct Vec3 {
  float x = 0, y = 0, z = 0;
};

// Four floats (ints), of which the first three are a point, a displacement or a cell index (GCC / Clang vector
// extensions: SSE on x86-64, NEON on arm64, scalar code elsewhere); the field and the skin test use them.
typedef float F4 __attribute__((vector_size(16)));
typedef int I4 __attribute__((vector_size(16)));

inline F4 load4(const float* p) {
  F4 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline F4 point4(const float* p) { return F4{p[0], p[1], p[2], 0.f}; }  // the last point of an array
inline F4 point4_fast(const float* p) { return load4(p); }               // reads p[3] too (the next point)

double triangle_area(const Mesh& m, size_t f);
void triangle_normal(const Mesh& m, size_t f, float n[3]);  // unit (0 for a degenerate face)
std::array<float, 3> face_centroid(const Mesh& m, size_t f);
double bbox_diagonal(const std::vector<float>& vertices);
// Bounding box of the faces with mask[f] != 0.
void face_bbox(const Mesh& m, const std::vector<uint8_t>& mask, float lo[3], float hi[3]);
// The faces with mask[f] != 0, their vertices compacted.
Mesh submesh(const Mesh& m, const std::vector<uint8_t>& mask);
// n points uniform by area over the mesh, deterministic in seed.
std::vector<Vec3> sample_surface(const Mesh& m, size_t n, uint64_t seed);
// A uniform double in [0, 1) from a 64-bit state (splitmix64): the same on every platform.
double next_uniform(uint64_t& state);

// The non-rigid half: a deformation graph on the template (template frame) fitted to the user's surface seen
// through T, sampled on a grid around the template. sub / usr_bvh: the user's head region in its frame.
DisplacementGrid fit_displacement(const Mesh& templ, const std::vector<float>& templ_normals, const Similarity& T,
                                  const Mesh& sub, const MeshBVH& usr_bvh, const HeadFitOptions& options,
                                  const std::function<void(double)>& progress);

// User faces (with region[f]) whose centroid's closest point on the deformed template (vertices `deformed`, the
// template's faces) is on one of its first `scalp_faces` faces, within 1 cm (template metres) and facing the
// same way. #F of 0/1.
std::vector<uint8_t> transfer_scalp(const Mesh& user, const std::vector<uint8_t>& region, const Similarity& T,
                                    const std::vector<float>& deformed, const Mesh& templ, size_t scalp_faces);

}  // namespace perm::register_detail
