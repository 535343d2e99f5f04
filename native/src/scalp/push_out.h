// Follow the leader out of a head (internal): one strand's points pushed out of the surface of a signed distance
// grid, each segment keeping its length. carry_strands (register/user_head.cpp) does it on a user's head; an image
// fit for a user's head does it on ours (fit/image_fit_model.cpp) so that it renders what the carry will show.
#pragma once

#include <cmath>
#include <cstddef>

#include "perm/bvh.h"

namespace perm::scalp_detail {

// In place, p: points x 3 floats (point 0, the root, stays). Each later point closer to the surface than margin
// (same units as the grid) is moved out along the distance gradient, then back to its segment's length from the
// point before it (and out again if that tipped it back in); the rest of the strand moves with it, so the shape
// beyond it is kept. clear(q, p_q) may return true for a point known to be clear (a cheap bound) to skip its
// lookups; it must never return true for a point that is not. Always inlined, so a caller compiled for several
// instruction sets (carry_strands) gets its own copy (FMA contractions included) of this loop.
template <class Clear>
[[gnu::always_inline]] inline void push_strand_out(const SdfGrid& sdf, float* p, size_t points, float margin,
                                                   Clear&& clear) {
  for (size_t q = 1; q < points; ++q) {
    float* cur = p + 3 * q;
    const float* prev = cur - 3;
    if (clear(q, cur)) continue;
    if (sdf.sample(cur, nullptr) >= margin) continue;  // without the gradient: most of these are clear too
    float g[3];
    const float d = sdf.sample(cur, g);
    const float seg[3] = {cur[0] - prev[0], cur[1] - prev[1], cur[2] - prev[2]};
    const float len = std::sqrt(seg[0] * seg[0] + seg[1] * seg[1] + seg[2] * seg[2]);
    const float gl = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    if (!(gl > 0)) continue;
    for (int k = 0; k < 3; ++k) cur[k] += (margin - d) * g[k] / gl;
    const float nseg[3] = {cur[0] - prev[0], cur[1] - prev[1], cur[2] - prev[2]};
    const float nl = std::sqrt(nseg[0] * nseg[0] + nseg[1] * nseg[1] + nseg[2] * nseg[2]);
    if (nl > 0)
      for (int k = 0; k < 3; ++k) cur[k] = prev[k] + nseg[k] * (len / nl);
    // Keeping the length can tip it back in where the strand runs into the head: then out again, longer.
    const float d2 = sdf.sample(cur, g);
    const float g2 = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    if (d2 < margin && g2 > 0)
      for (int k = 0; k < 3; ++k) cur[k] += (margin - d2) * g[k] / g2;
    // The rest of the strand moves with this point, so the shape beyond it is kept.
    const float moved[3] = {cur[0] - (prev[0] + seg[0]), cur[1] - (prev[1] + seg[1]), cur[2] - (prev[2] + seg[2])};
    for (size_t r = q + 1; r < points; ++r)
      for (int k = 0; k < 3; ++k) p[3 * r + size_t(k)] += moved[k];
  }
}

inline void push_strand_out(const SdfGrid& sdf, float* p, size_t points, float margin) {
  push_strand_out(sdf, p, points, margin, [](size_t, const float*) { return false; });
}

}  // namespace perm::scalp_detail
