// Root sets: where strands grow on the scalp, with surface normals.
#pragma once

#include <string>
#include <vector>

namespace perm {

struct RootSet {
  std::vector<float> positions;  // #N*3, frame of the producer (ours: metres, +Z up, face -Y)
  std::vector<float> normals;    // #N*3 unit normals (may be empty)
  size_t size() const { return positions.size() / 3; }
};

}  // namespace perm
