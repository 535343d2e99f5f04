// Per-strand realism: whether a model's strands look like its data's strand by strand, where perm eval's
// precision/recall (per-style descriptors) cannot see it (frizz on a straight cut, hooks on a short one).
//
// Per strand (points p_0..p_{n-1}, metres, our frame, +Z up):
//   length       arc length (m)
//   straightness chord / arc, in [0, 1]
//   curvature    mean inverse circumradius over the interior points (perm::curvature, 1/m)
//   curvature_cv std / mean of those interior curvatures along the strand (0 on a perfect helix or arc)
//   wavelength   curl wavelength (m): 2 × arc / the sign changes of the strand's sideways offset from its
//                chord along its main offset axis (a side counts beyond 0.1 % of the arc); a strand with fewer
//                than two changes bends, and gets 2 × arc
//   droop        share of the arc length whose segments point down (dz < 0)
//   root_tilt    angle (radians) between the first segment and the head's outward normal at the root (the
//                signed-distance grid's gradient there)
// Distributions are compared by the 1-D Wasserstein distance W1, normalised by the data's inter-quartile range
// (its standard deviation when the range is 0); the floor is W1 between two disjoint sets of data styles of
// the same size, the value two samples of the same distribution give.
#pragma once

#include <array>
#include <cstddef>
#include <string>
#include <vector>

#include "perm/strands.h"

namespace perm {
struct SdfGrid;
}

namespace perm::train {

struct StrandMeasures {
  static constexpr int kCount = 7;
  static const std::array<const char*, kCount>& names();  // "length", "straightness", ... as above
  std::array<std::vector<double>, kCount> values;          // one value per strand and measure
  size_t size() const { return values[0].size(); }
  // Adds every strand of s with >= 3 points and a positive length (others carry no shape). sdf: the head's
  // signed-distance grid for root_tilt (nullptr: root_tilt not measured, left NaN).
  void add(const Strands& s, const SdfGrid* sdf);
  void append(const StrandMeasures& other);
};

// W1 between the empirical distributions of a and b (quantile integral over 2048 levels; either may be empty:
// then NaN).
double wasserstein1(std::vector<double> a, std::vector<double> b);
double median_of(std::vector<double> v);  // NaN when empty (NaN values are skipped)

struct RealismRow {
  std::string measure;
  double model_median = 0, data_median = 0;
  double w1_norm = 0;     // W1(model, data) / the data's spread
  double floor_norm = 0;  // W1(data, other data) / the data's spread
};
struct RealismStage {
  std::string stage;  // "guides", "guides upsampled (no residual)", "full model"
  size_t strands = 0;
  std::vector<RealismRow> rows;
};
// Rows for every measure of `model` against `data`, with the floor from `data` against `data_other`.
RealismStage compare_strands(const std::string& stage, const StrandMeasures& model, const StrandMeasures& data,
                             const StrandMeasures& data_other);

}  // namespace perm::train
