// Bounding-volume hierarchy over a triangle mesh: ray casting, closest point and signed distance, plus a
// precomputed signed-distance grid. Units are those of the mesh (metres for our head).
//
// The tree is built once (median split on the longest centroid axis, leaves of <= 4 triangles, nodes
// flattened depth-first) and is read-only afterwards, so every query may run from many threads.
// The sign of the distance comes from angle-weighted pseudo-normals (Baerentzen & Aanaes 2005): correct
// for a watertight, consistently oriented mesh; meaningless otherwise.
#pragma once

#include <cstdint>
#include <vector>

#include "perm/mesh.h"

namespace perm {

struct RayHit {
  float t = 0;        // ray parameter: hit = origin + t * dir (distance if dir is unit)
  int32_t face = -1;  // hit triangle, -1 = miss
  float b1 = 0, b2 = 0;  // barycentric weights of the triangle's 2nd and 3rd vertex
  bool hit() const { return face >= 0; }
};

struct ClosestPoint {
  float point[3] = {0, 0, 0};  // closest point on the mesh
  float distance = 0;          // unsigned Euclidean distance
  int32_t face = -1;           // triangle holding it
};

class MeshBVH {
 public:
  MeshBVH() = default;
  // Keeps a copy of the vertices and faces (mesh.validate() must pass; at least one face).
  explicit MeshBVH(const Mesh& mesh);

  // Closest hit with t in (t_min, t_max) along origin + t*dir (dir need not be unit, must be non-zero).
  RayHit raycast(const float origin[3], const float dir[3], float t_min = 0.0f,
                 float t_max = 3.4e38f) const;
  // Batched: origins, dirs #N*3; hits #N. OpenMP over rays.
  void raycast(const float* origins, const float* dirs, size_t n, RayHit* hits) const;

  // max_distance: a known upper bound on the distance (prunes the search); if no triangle lies within
  // it, the search is repeated without the bound.
  ClosestPoint closest_point(const float p[3], float max_distance = 3.4e38f) const;
  // Negative inside, positive outside.
  float signed_distance(const float p[3], float max_distance = 3.4e38f) const;
  // Batched: points #N*3 -> out #N. OpenMP.
  void signed_distance(const float* points, size_t n, float* out) const;

  size_t num_faces() const { return faces_.size() / 3; }
  size_t num_nodes() const { return nodes_.size(); }
  const float* bounds_min() const { return nodes_.empty() ? nullptr : nodes_[0].lo; }
  const float* bounds_max() const { return nodes_.empty() ? nullptr : nodes_[0].hi; }

  struct Node {
    float lo[3], hi[3];
    int32_t first;  // leaf: first index into order_; inner: index of the right child (left is this+1)
    int32_t count;  // leaf: triangle count (> 0); inner: 0
  };

 private:
  std::vector<float> vertices_;    // #V*3
  std::vector<int32_t> faces_;     // #F*3
  std::vector<int32_t> order_;     // #F, leaf ranges index this
  std::vector<Node> nodes_;
  std::vector<float> face_normals_;    // #F*3 unit
  std::vector<float> edge_normals_;    // #F*9: pseudo-normal of edge (v0v1), (v1v2), (v2v0)
  std::vector<float> vertex_normals_;  // #V*3 angle-weighted
  int32_t build(int32_t begin, int32_t end, std::vector<float>& centroids);

  friend struct SdfGrid;
  // Closest-point search that only accepts a triangle strictly closer than sqrt(best_d2): on return
  // best_d2, best_face (and best_point when non-null) describe the closest triangle, unchanged if none is
  // closer. closest_point and SdfGrid::build share it, so both give the same bits.
  void closest_search(const float p[3], float& best_d2, int32_t& best_face, float* best_point) const;
  // +distance or -distance by the pseudo-normal of the feature of face f closest to p.
  float signed_by_face(const float p[3], int32_t f, float distance) const;
};

// Signed distance sampled on a regular grid, trilinear lookup. Value at grid point (i,j,k) =
// signed distance at origin + cell*(i,j,k); values are stored i fastest.
struct SdfGrid {
  float origin[3] = {0, 0, 0};
  float cell = 0;           // grid spacing
  int nx = 0, ny = 0, nz = 0;
  std::vector<float> values;  // #nx*ny*nz

  // Signed distance at every grid point covering [lo, hi] (OpenMP; the same values on any thread count):
  //  1. seeds: each triangle against the grid points within one cell of it, so a point closer than a cell
  //     to the mesh holds its exact closest triangle;
  //  2. an exact Euclidean distance transform of the seed points gives every point its nearest seed;
  //  3. a point that may be closer than exact_band_cells * cell to the mesh (its nearest seed is closer
  //     than that + sqrt(3)/2 cells) is searched in the BVH from that seed's triangle: exact there, the
  //     same value as build_exact (up to ties between triangles at the same distance);
  //  4. farther points keep the distance to their seed's triangle, lowered by chamfer sweeps
  //     (d(x) <= d(n) + |x - n|): never below the exact distance, 1-Lipschitz between neighbouring
  //     points, within a few tenths of a cell of the exact distance on our head (docs/MODEL.md);
  //  5. the sign is MeshBVH::signed_distance's: the pseudo-normal of the closest feature found.
  // Falls back to build_exact when no triangle comes within a cell of any grid point. Throws
  // std::invalid_argument for a non-positive cell, empty or non-finite bounds, more than 2048 points along
  // an axis or a negative / non-finite exact_band_cells.
  static SdfGrid build(const MeshBVH& bvh, const float lo[3], const float hi[3], float cell,
                       float exact_band_cells = 5.0f);
  // The reference: MeshBVH::signed_distance at every grid point (slower: a full search per point).
  static SdfGrid build_exact(const MeshBVH& bvh, const float lo[3], const float hi[3], float cell);
  // Trilinear value at p; points outside the grid are clamped to it and the distance to the grid box is
  // added (so the value stays a conservative "outside" estimate). grad (3 floats) = the trilinear
  // gradient if non-null.
  float sample(const float p[3], float* grad = nullptr) const;
  void sample(const float* points, size_t n, float* out, float* grads = nullptr) const;
};

}  // namespace perm
