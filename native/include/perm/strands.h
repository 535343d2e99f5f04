// Strands: the one hair representation that crosses every boundary of the product.
//
// Flat float32 positions (#P by 3, row-major, x y z interleaved) plus per-strand offsets (#C+1): strand i
// owns points [offsets[i], offsets[i+1]). This is the layout Blender's Curves, numpy and every hair file
// format want, so it is handed over without copies. Frame: whatever the producer says; everything the
// product makes itself is in Blender's frame (metres, +Z up, face toward -Y).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace perm {

// Hair strands as flat buffers: ``points`` float32 (P, 3) and ``offsets`` int32 (C+1,); strand i is
// ``points[offsets[i]:offsets[i+1]]``. ``points`` and ``offsets`` are zero-copy views into this object (they keep it
// alive); ``points`` is writable, ``offsets`` read-only (the native code trusts them). Units and frame are the
// producer's (ours: metres, +Z up, face -Y).
struct Strands {
  // Positions.
  // C++: #P*3 floats.
  // Python: a float32 (P, 3) view (no copy).
  std::vector<float> points;
  // Strand offsets: C+1 of them, offsets[0] == 0, non-decreasing, the last == P (the number of points).
  // Python: an int32 (C+1,) read-only view (no copy): make new Strands to change the topology.
  std::vector<int32_t> offsets{0};

  size_t num_strands() const { return offsets.empty() ? 0 : offsets.size() - 1; }
  size_t num_points() const { return points.size() / 3; }
  size_t strand_size(size_t i) const { return size_t(offsets[i + 1] - offsets[i]); }
  const float* strand(size_t i) const { return points.data() + 3 * size_t(offsets[i]); }
  float* strand(size_t i) { return points.data() + 3 * size_t(offsets[i]); }

  // Points per strand when every strand has exactly that many (the common case after resampling); 0 if there are
  // no strands or the counts differ.
  size_t uniform_size() const;

  // Append one strand of n points (xyz interleaved).
  void add_strand(const float* xyz, size_t n);

  // Strands with `count` strands of `n` points each, positions zero.
  static Strands uniform(size_t count, size_t n);

  // Throws std::invalid_argument naming the problem if offsets/points are inconsistent.
  void validate(const std::string& what = "strands") const;

  bool operator==(const Strands& o) const { return points == o.points && offsets == o.offsets; }
  // Bound in Python only (native/python/src), documented here:
  // Python Strands.init: Copy from points (P, 3) and offsets (C+1,); validated.
  // Python Strands.from_array: Strands of equal length from an array (C, N, 3).
  // Python Strands.as_array: float32 (C, N, 3) view (no copy); needs a uniform point count.

};

}  // namespace perm
