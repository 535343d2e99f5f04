// The scalp: our head with its hair-bearing region, the spherical scalp map of Perm (PERM_REFERENCE §5,
// after Wang et al. 2009) in our frame, ray casting from the centroid, root sampling and the scalp mask.
//
// Frame: metres, +Z up, face looking toward -Y (see perm/head.h for the origin). The spherical map works in
// the official axes: a point q = x - c goes to (x_o, y_o, z_o) = (q_x, q_z, -q_y) (up is y_o, face +z_o), then
//   p = q_o / (|q_o| + 1e-7),  u = acos(p_x / sqrt(p_x^2 + (p_y+1)^2)) / pi,  v = acos(p_z / sqrt(p_z^2 + (p_y+1)^2)) / pi,
//   w = |q|.   u grows toward -X (the head's own right side), v toward the back (+Y).
// Centroid c: the head's bounding-box centre in x and y, and z = 0 (tragion height). The official rule forces
// the up coordinate to 0 because their head origin sits at ear level; ours does too, by construction.
// Normalised ("rescaled") scalp uv: u_hat = (u - u_min)/(u_max - u_min), v_hat likewise, clamped to [0,1].
// Texture convention: column <-> u_hat, row <-> v_hat; texel centre j of an R-wide texture is at j/(R-1);
// nearest texel = round(u_hat ).
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "perm/bvh.h"
#include "perm/head.h"
#include "perm/image.h"
#include "perm/mesh.h"
#include "perm/roots.h"

namespace perm {

struct ScalpBounds {
  // The official defaults (their head); Head computes its own from its scalp region.
  float u_min = 0.1870f, u_max = 0.8018f, v_min = 0.4011f, v_max = 0.8047f;
};

// §5.2 in our frame: points xyz (metres) -> (u, v, w), u, v in [0,1], w metres. centroid: 3 floats.
// C++: xyz #N*3 -> uvw #N*3.
// Python: points (N,3) float32 -> (N,3).
void cartesian_to_spherical(const float* xyz, size_t n, const float centroid[3], float* uvw);
// §5.3, exact inverse of the above: (u, v, w) -> points xyz (metres).
// C++: uvw #N*3 -> xyz #N*3.
// Python: (N,3) float32 -> (N,3).
void spherical_to_cartesian(const float* uvw, size_t n, const float centroid[3], float* xyz);
// Unit direction (our frame) of spherical (u, v), §5.3: a = cot(pi u), b = cot(pi v), h = 2/(a^2+b^2+1),
// p_o = (h a, h - 1, h b). u, v must lie in (0, 1).
void spherical_direction(float u, float v, float dir[3]);

// Spherical uv -> normalised scalp uv_hat by the scalp bounds, clamped to [0,1] (as the official code does).
// C++: uv #N*2 -> uv_hat #N*2.
// Python: uv (N,2) float32 -> uv_hat (N,2); bounds = [u_min, u_max, v_min, v_max].
void rescale_uv(const float* uv, size_t n, const ScalpBounds& b, float* uv_hat);
// Inverse of rescale_uv (also clamped to [0,1]).
void unrescale_uv(const float* uv_hat, size_t n, const ScalpBounds& b, float* uv);
// Texel conventions of a size-wide axis (size = r >= 2): centre of texel j, j / (size-1), and (uv_to_texel) the
// nearest texel of x in [0,1].
inline float texel_to_uv(int j, int r) { return float(j) / float(r - 1); }
// Nearest texel of normalised coordinate x in [0,1] on a size-wide axis: round(x (size-1)).
int uv_to_texel(float x, int r);

// The hairline of our generated head: true if surface point p (our frame, metres) lies in the hair-bearing
// region (frontal hairline ~6 cm above the brows, receding temples, sideburns in front of the ears,
// around and above the ears, nape at ear-lobe level).
bool in_scalp_region(const float p[3]);

struct HeadMeasurements {  // metres (areas m^2)
  double head_length = 0;   // glabella to the back of the skull
  double head_breadth = 0;  // widest, above the ears
  double head_height = 0;   // chin (menton) to the top of the head
  double face_width = 0;    // across the cheekbones
  double ear_to_ear = 0;    // tragion to tragion
  double neck_circumference = 0;  // perimeter of the horizontal section 12 cm below the tragions
  double volume = 0, area = 0, scalp_area = 0;
  std::string to_string() const;
};

// A head's signed-distance grid (Head::sdf_grid), built on its first lookup (thread-safe) and shared by every
// copy of the head and by whoever keeps the handle (PermModel's θ rejection): holding one costs nothing until
// a lookup needs the grid (SdfGrid::build; build times in docs/MODEL.md).
class SdfGridOnDemand {
 public:
  // cell: grid spacing, margin: how far beyond the mesh's box the grid reaches (the mesh's units; our head's: m).
  explicit SdfGridOnDemand(std::shared_ptr<const MeshBVH> bvh, float cell = 0.004f, float margin = 0.02f)
      : bvh_(std::move(bvh)), cell_(cell), margin_(margin) {}
  const SdfGrid& grid() const;
  bool built() const;  // has a lookup built it yet?

 private:
  std::shared_ptr<const MeshBVH> bvh_;
  float cell_, margin_;
  // A mutex and a flag rather than std::call_once, whose pthread_once would raise the module's glibc need to 2.34.
  mutable std::mutex mutex_;
  mutable std::atomic<bool> built_{false};
  mutable SdfGrid grid_;
};

// Our generated head (metres, +Z up, face toward -Y, origin between the tragions) with its scalp.
class Head {
 public:
  // Generates our head mesh (perm/head.h; deterministic), marks its scalp faces and computes its centroid and
  // scalp bounds.
  static Head generate(const HeadParams& params = {});
  // Loads dir/head.obj and dir/head.json, as written by save() (`perm head` writes assets/head). Errors name the
  // file and the field.
  static Head load(const std::string& dir);
  // Writes head.obj, scalp.obj, scalp_mask.png, head.json and roots_10k.txt (perm::write_roots) into dir (must
  // exist).
  void save(const std::string& dir) const;

  // Whole head, watertight; faces [0, num_scalp_faces()) are the scalp. uvs = rescaled spherical uv
  // (clamped) of every vertex: injective on the scalp only.
  const Mesh& mesh() const { return mesh_; }
  size_t num_scalp_faces() const { return num_scalp_faces_; }
  bool is_scalp_face(int32_t f) const { return f >= 0 && size_t(f) < num_scalp_faces_; }
  // Scalp submesh with its own compact vertices and the rescaled scalp uvs (in (0,1), non-overlapping).
  Mesh scalp_mesh() const;
  // centre of the spherical map, metres
  const float* centroid() const { return centroid_; }
  // [u_min, u_max, v_min, v_max]
  const ScalpBounds& scalp_bounds() const { return bounds_; }
  // Unit vertex normals, area weighted.
  // C++: #V*3.
  // Python: (V,3).
  const std::vector<float>& vertex_normals() const { return normals_; }
  const MeshBVH& bvh() const { return *bvh_; }
  // Signed-distance grid over the head's bounding box + 2 cm, 4 mm cells (trilinear error < 1 mm within
  // 1 cm of the surface; see the tests). Built on first use, thread-safe.
  const SdfGrid& sdf_grid() const { return sdf_->grid(); }
  // The same grid as a handle that outlives this Head object and builds nothing until used.
  std::shared_ptr<const SdfGridOnDemand> sdf_grid_on_demand() const { return sdf_; }
  // Scalp area, m^2.
  double scalp_area() const;
  // Anthropometric measurements in metres (areas m^2, volume m^3).
  HeadMeasurements measure() const;

  // §5.3 two-component path: spherical uv #N*2 (not rescaled) -> first hit of the ray from the centroid,
  // xyz #N*3. hit #N: 1 = hit, 0 = miss (xyz set to NaN). face #N (optional): hit face or -1.
  // Returns the number of misses. OpenMP.
  size_t uv_to_points(const float* uv, size_t n, float* xyz, uint8_t* hit, int32_t* face = nullptr) const;

  // Roots over the scalp faces: count in [1, 1e6]. Uniform by area, or Poisson-disk (blue noise; its minimum
  // spacing is returned, metres). mask (optional, 1 channel, any size): keep only roots whose rescaled uv falls on a
  // texel > 127. Deterministic for a given seed. Normals: interpolated vertex normals (unit).
  // C++: the spacing goes to *spacing when given.
  // Python: RootSample(positions (N,3) metres, normals (N,3) unit, spacing: minimum spacing in metres (Poisson) or
  // 0); a named tuple, so `pos, normals, _ = head.sample_roots(n)` works too.
  RootSet sample_roots(size_t count, uint64_t seed = 0, bool poisson = false, const Image* mask = nullptr,
                       float* spacing = nullptr) const;

  // size x size grey image (0/255): white where the texel's uv maps (ray cast) onto the scalp; made exactly
  // left/right symmetric by OR-ing with its mirror (column j <-> size-1-j). size in [2, 4096].
  // Python: (size, size) uint8; rows = v_hat, columns = u_hat.
  Image scalp_mask(int size = 256) const;


  HeadParams params;

  // Bound in Python only (native/python/src), documented here:
  // Python Head.vertices: (V,3) float32 metres
  // Python Head.faces: (F,3) int32, counter-clockwise from outside; rows [0, num_scalp_faces) are the scalp
  // Python Head.cartesian_to_spherical: (N,3) metres -> (u, v, w) (N,3) around this head's centroid.
  // Python Head.spherical_to_cartesian: (N,3) uvw -> exact points; (N,2) uv -> first hit of the ray from the
  // centroid. Returns (points (N,3), hit (N,) bool); misses are NaN rows with hit False.
  // Python Head.raycast: Closest hits: origins, dirs (N,3) -> (t (N,) float32 in units of |dir|, inf = miss; face
  // (N,) int32, -1 = miss).
  // Python Head.closest_point: (N,3) -> (closest points (N,3), distances (N,), faces (N,) int32).
  // Python Head.signed_distance: (N,3) metres -> (N,) signed distance (negative inside). exact=False uses the 4 mm
  // SDF grid (trilinear).
  // Python Head.sdf_gradient: SdfSample(distances (N,) grid signed distance, gradients (N,3) its trilinear
  // gradient).

 private:
  Mesh mesh_;
  size_t num_scalp_faces_ = 0;
  float centroid_[3] = {0, 0, 0};
  ScalpBounds bounds_;
  std::vector<float> normals_;
  std::shared_ptr<MeshBVH> bvh_;
  std::shared_ptr<SdfGridOnDemand> sdf_;
  void finish(bool compute_bounds);
};


}  // namespace perm
