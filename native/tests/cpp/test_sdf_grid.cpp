// SdfGrid::build (seeds, distance transform, exact band, chamfer far field) against SdfGrid::build_exact
// (MeshBVH::signed_distance at every grid point) on the same grid: our head, and a user-like mesh that is
// open, has several shells that cross each other and is in centimetres.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "perm/scalp.h"

namespace {

const perm::Head& head() {
  static const perm::Head h = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

// The grid Head::sdf_grid uses: the mesh box grown by `margin`, spacing `cell`.
void grid_bounds(const perm::MeshBVH& bvh, float margin, float* lo, float* hi) {
  for (int k = 0; k < 3; ++k) {
    lo[k] = bvh.bounds_min()[k] - margin;
    hi[k] = bvh.bounds_max()[k] + margin;
  }
}

// Our head in centimetres without its neck cap (open), plus a small copy floating in front of the face
// (a separate shell) and one sunk halfway into the side of the head (shells crossing each other).
perm::Mesh user_like_mesh() {
  const perm::Mesh& h = head().mesh();
  perm::Mesh out;
  auto add_copy = [&](float scale, const float* shift, bool drop_neck_cap) {
    const int32_t base = int32_t(out.num_vertices());
    for (size_t v = 0; v < h.num_vertices(); ++v)
      for (int k = 0; k < 3; ++k) out.vertices.push_back(100.0f * (scale * h.vertices[3 * v + k] + shift[k]));
    for (size_t f = 0; f < h.num_faces(); ++f) {
      float zc = 0;
      for (int c = 0; c < 3; ++c) zc += h.vertices[3 * size_t(h.faces[3 * f + c]) + 2] / 3;
      if (drop_neck_cap && zc < -0.16f) continue;
      for (int c = 0; c < 3; ++c) out.faces.push_back(base + h.faces[3 * f + c]);
    }
  };
  const float none[3] = {0, 0, 0}, front[3] = {0, -0.16f, 0.02f}, side[3] = {0.085f, 0, 0.03f};
  add_copy(1.0f, none, true);
  add_copy(0.2f, front, false);
  add_copy(0.3f, side, false);
  return out;
}

struct Comparison {
  size_t near = 0, far = 0;           // grid points with |exact| below / from the band on
  double near_max_err = 0;            // max |fast - exact| over the near points
  double far_max_over = 0;            // max |fast| - |exact| over the far points
  double min_over = 0;                // min |fast| - |exact| over all points (>= 0: never below the exact)
  size_t near_sign_diff = 0, far_sign_diff = 0;
  double lipschitz = 0;               // max ||v(a)| - |v(b)|| / cell over neighbouring points along an axis
};

Comparison compare(const perm::SdfGrid& fast, const perm::SdfGrid& exact, float band) {
  Comparison c;
  for (size_t i = 0; i < exact.values.size(); ++i) {
    const float a = fast.values[i], e = exact.values[i];
    const double over = double(std::fabs(a)) - std::fabs(e);
    c.min_over = std::min(c.min_over, over);
    const bool sign_diff = (a < 0) != (e < 0);
    if (std::fabs(e) < band) {
      ++c.near;
      c.near_max_err = std::max(c.near_max_err, double(std::fabs(a - e)));
      c.near_sign_diff += sign_diff;
    } else {
      ++c.far;
      c.far_max_over = std::max(c.far_max_over, over);
      c.far_sign_diff += sign_diff;
    }
  }
  const int nx = fast.nx, ny = fast.ny, nz = fast.nz;
  for (int k = 0; k < nz; ++k)
    for (int j = 0; j < ny; ++j)
      for (int i = 0; i < nx; ++i) {
        const size_t id = (size_t(k) * ny + j) * nx + i;
        const size_t next[3] = {i + 1 < nx ? id + 1 : id, j + 1 < ny ? id + size_t(nx) : id,
                                k + 1 < nz ? id + size_t(nx) * ny : id};
        for (size_t n : next)
          c.lipschitz = std::max(c.lipschitz, std::fabs(double(std::fabs(fast.values[id])) - std::fabs(fast.values[n])) /
                                                  fast.cell);
      }
  return c;
}

void print(const char* what, const Comparison& c, float unit) {
  std::printf("%s: %zu near points, max error %.3g mm, %zu sign differences; %zu far points, max over %.3g mm, "
              "%zu sign differences; min over %.3g mm; Lipschitz %.5f\n",
              what, c.near, c.near_max_err * unit, c.near_sign_diff, c.far, c.far_max_over * unit, c.far_sign_diff,
              c.min_over * unit, c.lipschitz);
}

}  // namespace

// Our head on its own grid (4 mm, box + 2 cm): equal to the exact grid wherever the exact distance is below
// 2 cm, the same sign everywhere, never below the exact distance, at most half a cell above it beyond the
// band, and 1-Lipschitz between neighbouring grid points.
TEST(SdfGrid, BuildMatchesTheExactGridOnOurHead) {
  const perm::MeshBVH& bvh = head().bvh();
  const float cell = 0.004f, band = 5 * cell;
  float lo[3], hi[3];
  grid_bounds(bvh, 0.02f, lo, hi);
  const perm::SdfGrid fast = perm::SdfGrid::build(bvh, lo, hi, cell, 5.0f);
  const perm::SdfGrid exact = perm::SdfGrid::build_exact(bvh, lo, hi, cell);
  ASSERT_EQ(fast.nx, exact.nx);
  ASSERT_EQ(fast.ny, exact.ny);
  ASSERT_EQ(fast.nz, exact.nz);
  for (int k = 0; k < 3; ++k) EXPECT_EQ(fast.origin[k], exact.origin[k]);
  const Comparison c = compare(fast, exact, band);
  print("our head", c, 1000.0f);
  EXPECT_GT(c.near, 50000u);
  EXPECT_GT(c.far, 100000u);
  EXPECT_LE(c.near_max_err, 1e-6) << "the band must be exact";
  EXPECT_EQ(c.near_sign_diff, 0u);
  EXPECT_EQ(c.far_sign_diff, 0u);
  EXPECT_GE(c.min_over, -1e-6) << "a value below the exact distance";
  EXPECT_LE(c.far_max_over, 0.5 * cell);
  EXPECT_LE(c.lipschitz, 1.0 + 1e-4);
  // The head's own (on-demand) grid is this build.
  EXPECT_EQ(head().sdf_grid().values, fast.values);
}

// A mesh with a hole, crossing shells and centimetre units: the band is still exact (it is a search of the
// same triangles), values stay upper bounds, and the sign differs only where an open or crossing mesh makes
// the pseudo-normal sign ambiguous far from the surface.
TEST(SdfGrid, BuildMatchesTheExactGridOnAnOpenMultiShellMesh) {
  const perm::Mesh mesh = user_like_mesh();
  const perm::MeshBVH bvh(mesh);
  const float cell = 0.4f, band = 5 * cell;  // centimetres
  float lo[3], hi[3];
  grid_bounds(bvh, 2.0f, lo, hi);
  const perm::SdfGrid fast = perm::SdfGrid::build(bvh, lo, hi, cell, 5.0f);
  const perm::SdfGrid exact = perm::SdfGrid::build_exact(bvh, lo, hi, cell);
  const Comparison c = compare(fast, exact, band);
  print("open multi-shell mesh (cm)", c, 10.0f);
  EXPECT_LE(c.near_max_err, 1e-4) << "the band must be exact (1 um in cm)";
  EXPECT_LE(c.near_sign_diff, c.near / 10000);
  EXPECT_LE(c.far_sign_diff, c.far / 1000);
  EXPECT_GE(c.min_over, -1e-4);
  EXPECT_LE(c.far_max_over, 0.5 * cell);
  EXPECT_LE(c.lipschitz, 1.0 + 1e-4);
}

// The result does not depend on the thread count (a layer of each pass reads only finished values).
TEST(SdfGrid, BuildIsTheSameOnOneThread) {
#ifdef _OPENMP
  const perm::MeshBVH& bvh = head().bvh();
  float lo[3], hi[3];
  grid_bounds(bvh, 0.02f, lo, hi);
  const perm::SdfGrid many = perm::SdfGrid::build(bvh, lo, hi, 0.004f);
  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  const perm::SdfGrid one = perm::SdfGrid::build(bvh, lo, hi, 0.004f);
  omp_set_num_threads(threads);
  EXPECT_EQ(one.values, many.values);
#else
  GTEST_SKIP() << "built without OpenMP";
#endif
}

// A wider band reaches further: with band 0 only the points within a cell of the mesh are exact, and the
// rest are still upper bounds within half a cell.
TEST(SdfGrid, BandWidthIsHonoured) {
  const perm::MeshBVH& bvh = head().bvh();
  const float cell = 0.004f;
  float lo[3], hi[3];
  grid_bounds(bvh, 0.02f, lo, hi);
  const perm::SdfGrid exact = perm::SdfGrid::build_exact(bvh, lo, hi, cell);
  const perm::SdfGrid none = perm::SdfGrid::build(bvh, lo, hi, cell, 0.0f);
  const Comparison c0 = compare(none, exact, cell);
  EXPECT_LE(c0.near_max_err, 1e-6) << "points within a cell are seeds: exact";
  EXPECT_GE(c0.min_over, -1e-6);
  EXPECT_LE(c0.far_max_over, 0.5 * cell);
  const perm::SdfGrid wide = perm::SdfGrid::build(bvh, lo, hi, cell, 8.0f);
  const Comparison c8 = compare(wide, exact, 8 * cell);
  EXPECT_LE(c8.near_max_err, 1e-6);
}

// A grid whose bottom is 5 mm above the flat cap closing the neck (the mesh goes on below it): the points of
// its bottom layer inside the neck are 5 mm from triangles with no seed in the grid, and must still be exact.
TEST(SdfGrid, GridCuttingThroughTheMeshIsExactNearTheCut) {
  const perm::MeshBVH& bvh = head().bvh();
  const float cell = 0.004f;
  float lo[3], hi[3];
  grid_bounds(bvh, 0.02f, lo, hi);
  lo[2] = -0.16f;  // the neck cap is at z = -0.165
  const perm::SdfGrid fast = perm::SdfGrid::build(bvh, lo, hi, cell);
  const perm::SdfGrid exact = perm::SdfGrid::build_exact(bvh, lo, hi, cell);
  const Comparison c = compare(fast, exact, 5 * cell);
  EXPECT_LE(c.near_max_err, 1e-6);
  EXPECT_EQ(c.near_sign_diff, 0u);
  EXPECT_GE(c.min_over, -1e-6);
}

// A grid that no triangle comes within a cell of (the whole grid far from the mesh) has no seeds: the build
// falls back to the exact one.
TEST(SdfGrid, GridAwayFromTheMeshFallsBackToExact) {
  const perm::MeshBVH& bvh = head().bvh();
  const float lo[3] = {0.5f, 0.5f, 0.5f}, hi[3] = {0.6f, 0.55f, 0.58f};
  const perm::SdfGrid fast = perm::SdfGrid::build(bvh, lo, hi, 0.01f);
  const perm::SdfGrid exact = perm::SdfGrid::build_exact(bvh, lo, hi, 0.01f);
  EXPECT_EQ(fast.values, exact.values);
  for (float v : fast.values) EXPECT_GT(v, 0.5f);
}

TEST(SdfGrid, RejectsBadArguments) {
  const perm::MeshBVH& bvh = head().bvh();
  const float lo[3] = {-0.1f, -0.1f, -0.1f}, hi[3] = {0.1f, 0.1f, 0.1f}, nan_hi[3] = {0.1f, NAN, 0.1f};
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, 0.0f), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, -0.004f), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, NAN), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, nan_hi, 0.004f), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, hi, lo, 0.004f), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, 0.004f, -1.0f), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, 0.004f, NAN), std::invalid_argument);
  EXPECT_THROW(perm::SdfGrid::build(bvh, lo, hi, 1e-5f), std::invalid_argument) << "over 2048 points per axis";
  EXPECT_THROW(perm::SdfGrid::build_exact(bvh, lo, hi, 0.0f), std::invalid_argument);
}
