// libFuzzer target: the Perm root-file reader (perm::parse_roots); accepted files must round-trip.
#include <cmath>
#include <string>

#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm::RootSet r;
  try {
    r = perm::parse_roots(std::string(reinterpret_cast<const char*>(data), size), "fuzz.txt");
  } catch (const std::runtime_error&) {
    return 0;
  }
  perm_fuzz::check(r.positions.size() == r.normals.size(), "one normal per root");
  for (size_t i = 0; i < r.size(); ++i) {
    const float* n = r.normals.data() + 3 * i;
    perm_fuzz::check(std::abs(std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) - 1.0f) < 1e-4f, "unit normals");
  }
  const perm::RootSet back = perm::parse_roots(perm::format_roots(r), "fuzz round trip");
  perm_fuzz::check(back.positions == r.positions, "positions round trip");
  return 0;
}
