// Hair on any head: our template head (perm/scalp.h, the space every model lives in) registered onto a user's
// triangle mesh, in the user's own frame and units.
//
//   user mesh --fit--> similarity (rotation, scale, translation) + a smooth displacement field of the template
//   roots on the user's scalp --template_roots--> the same faces and barycentrics on the undeformed template
//   template strands (M(θ, β, R) at those roots) --carry_strands--> the user's frame, roots exactly on the user's
//   mesh, pushed out of the user's head with their segment lengths kept
//
// Registration: candidate orientations (the mesh's up axis +Z or +Y, twelve facings about it) each aligned by a
// similarity ICP (closest points both ways, trimmed, Umeyama), the best kept; then a non-rigid fit of a deformation
// graph on the template (Gaussian-blended node offsets, a smoothness term between neighbouring nodes, stiff to
// soft), sampled on a regular grid. A full-body mesh (much taller than wide) is cut to its top 14 % first. The
// user's scalp: the user faces whose closest point on the deformed template lies on its scalp, near and facing
// the same way. Units: metres of the template; the user's own units for everything in the user frame.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "perm/mesh.h"
#include "perm/roots.h"

namespace perm {

class Head;
class MeshBVH;
struct SdfGrid;

struct HeadFitOptions {
  std::string units = "auto";       // "auto" | "m" | "cm" | "mm": the mesh's length unit (auto: from its size)
  std::string up = "auto";          // "auto" | "z" | "y": the mesh's up axis (auto: both tried, the better fit kept)
  std::vector<uint8_t> skin_faces;  // #F: 1 = may be the head's skin (a vertex group / face selection); empty: all
  // Where the face looks, in the mesh's frame (e.g. Blender's front, -Y); zero: no hint. Among the orientations
  // that fit nearly as well as the best (1.5x its error), one that faces this way (within 30 degrees) is chosen.
  float facing[3] = {0, 0, 0};
  int rigid_iterations = 40;        // point-to-plane steps on the best orientation (it stops once settled)
  int nonrigid_iterations = 8;      // deformation-graph steps (stiff to soft)
  int nodes = 250;                  // deformation-graph nodes on the template
  // Called between stages with a stage name and its share done (0..1); false cancels (std::runtime_error).
  std::function<bool(const std::string& stage, double done)> progress;
};

// x_user = scale * R * x + t: the template frame (metres, +Z up, face -Y) to the user's.
struct Similarity {
  double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  double scale = 1;
  double t[3] = {0, 0, 0};
  void apply(const float* in, size_t n, float* out) const;          // template -> user
  void apply_inverse(const float* in, size_t n, float* out) const;  // user -> template
};

// A displacement field in the template frame on a regular grid, trilinear; points outside it take the value at
// the nearest grid point (a constant extension far from the head).
struct DisplacementGrid {
  float origin[3] = {0, 0, 0};
  float cell = 0.01f;
  int nx = 0, ny = 0, nz = 0;
  std::vector<float> d;  // #nx*ny*nz*3, x fastest
  void displace(const float* in, size_t n, float* out) const;  // out = in + d(in) (in may equal out)
  void displace_one(const float in[3], float out[3]) const;    // one point; the grid has at least 2 per axis
};

struct HeadRegistration {
  Similarity to_user;
  DisplacementGrid field;   // the template's shape -> the user's, in the template frame
  std::string units, up;    // detected or given: "m" / "cm" / "mm" (or "scaled" when auto found no unit), "z" / "y"
  bool body = false;        // the mesh was a full body, cut to its head
  double residual_median = 0, residual_p95 = 0;  // user units: deformed template scalp vertices to the user mesh
  double rigid_residual = 0;  // template metres: the trimmed mean distance of the best similarity (before the field)
  // Degrees: the mean angle between our scalp's normals (after the similarity) and the user's surface normals at
  // the closest points. Small on any rounded head (a sphere too); large where the mesh is flat-faced (a box).
  double normal_deviation = 0;
  // Template points to the user's frame: to_user(p + field(p)).
  void to_user_frame(const float* in, size_t n, float* out) const;         // parallel for many points
  void to_user_frame_serial(const float* in, size_t n, float* out) const;  // the same on the calling thread
  // One line: units, up, scale, residuals.
  std::string describe() const;
};

// A user's head mesh with our template head registered onto it (any frame, units and topology): roots on its scalp,
// where they sit on our head, and strands carried from our head onto it. Points are float32 (N, 3) in the mesh's own
// frame and units.
class UserHead {
 public:
  UserHead();
  ~UserHead();
  UserHead(UserHead&&) noexcept;
  UserHead& operator=(UserHead&&) noexcept;
  UserHead(const UserHead&);

  // Registers our head (the template) onto `mesh` (any frame, units, topology). The error (std::invalid_argument,
  // ValueError in Python) names what is wrong with a mesh that cannot be a head (too few faces, non-finite, flat, no
  // scalp found).
  // Python: vertices float32 (V, 3), faces int (F, 3); units auto|m|cm|mm, up auto|z|y; skin_faces (F,) limits it
  // to the faces that may be skin (a vertex group); facing (3,): where the face looks, preferred among orientations
  // that fit nearly as well; progress(stage, done) may return False to cancel.
  static UserHead fit(const Mesh& mesh, const Head& templ, const HeadFitOptions& options = {});
  // A user-head directory as save() writes it: mesh.obj (the user's mesh as given) and registration.safetensors.
  static UserHead load(const std::string& dir, const Head& templ);
  // Write mesh.obj (the mesh as given) and registration.safetensors into dir.
  void save(const std::string& dir) const;
  // Whether dir holds a user head (registration.safetensors) rather than our own head.
  static bool is_user_head_dir(const std::string& dir);

  const Mesh& mesh() const { return mesh_; }
  // 1 on the faces hair grows from (the scalp).
  // Python: uint8 (F,).
  const std::vector<uint8_t>& scalp_faces() const { return scalp_; }
  // Where hair grows, as the user paints it (a "Scalp" vertex group) instead of the transferred scalp: one value per
  // face, non-zero = scalp; at least one face.
  // Python: (F,).
  void set_scalp_faces(const std::vector<uint8_t>& scalp);
  size_t num_scalp_faces() const;
  // Scalp area in the mesh's (user) units squared.
  double scalp_area() const;
  // dict: units, up, body, scale, rotation (9), translation (3), residual_median, residual_p95, text
  const HeadRegistration& registration() const { return reg_; }
  const MeshBVH& bvh() const;       // of the user's mesh, user frame
  const SdfGrid& sdf_grid() const;  // of the user's mesh, built on first use (thread-safe)

  // Roots over the user's scalp, uniform by area, deterministic in seed; normals interpolated. User frame.
  // Python: UserRootSample(positions (N, 3), normals (N, 3)), a named tuple.
  RootSet sample_roots(size_t count, uint64_t seed = 0) const;
  // Where roots on the user's mesh sit on our head (template frame, metres): the same face and barycentrics on the
  // template.
  // C++: roots and the result are #n*3 floats.
  // Python: (N, 3).
  std::vector<float> template_roots(const float* roots, size_t n) const;
  // In place: template strands grown at template_roots(roots), to the user's frame: every point through
  // to_user_frame, each strand shifted so its root is exactly roots[i], then pushed out of the user's head (follow
  // the leader: a point inside is moved out along the distance gradient, the next segment keeps its length).
  // C++: pts is #strands*points*3 floats.
  // Python: strands (N, P, 3) float32.
  void carry_strands(float* pts, size_t strands, size_t points, const float* roots) const;
  // The other way, for grooms made on the user's head: strands (user frame) in place to the template frame (our
  // head's), through the similarity's inverse and the field's (fixed-point iterations), each root exactly at
  // template_roots() of its root.
  // C++: pts is #strands*points*3 floats.
  // Python: strands (N, P, 3) float32.
  void pull_strands(float* pts, size_t strands, size_t points) const;

 private:
  Mesh mesh_;
  std::vector<uint8_t> scalp_;
  HeadRegistration reg_;
  std::vector<float> deformed_template_;  // template vertices + field, template frame
  std::shared_ptr<const Mesh> templ_mesh_;
  struct Cache;
  std::shared_ptr<Cache> cache_;  // BVHs and the SDF grid (rebuilt from the above)
  void finish(const Head& templ);  // the deformed template, the BVHs, the SDF handle, the scalp index
  void index_scalp();
  // Bound in Python only (native/python/src), documented here:
  // Python UserHead.closest_point: On the user's mesh (its frame): (N,3) -> ClosestPoints(points (N,3), distances
  // (N,), faces (N,) int32; scalp_faces[face] says whether it is scalp), a named tuple.
  // Python UserHead.to_user_frame: Template-frame points (N, 3) to the mesh's frame (the similarity and the field).

};

}  // namespace perm
