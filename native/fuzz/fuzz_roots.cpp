// libFuzzer target: the Perm root-file reader (perm::parse_roots); accepted files must round-trip.
#include <algorithm>
#include <cmath>
#include <string>

#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm::RootSet r;
  std::vector<size_t> bad;
  try {
    r = perm::parse_roots(std::string(reinterpret_cast<const char*>(data), size), "fuzz.txt", &bad);
  } catch (const std::runtime_error&) {
    return 0;
  }
  perm_fuzz::check(r.positions.size() == r.normals.size(), "one normal per root");
  perm_fuzz::check(std::is_sorted(bad.begin(), bad.end()), "bad normals listed in root order");
  for (size_t i = 0; i < r.size(); ++i) {
    const float* n = r.normals.data() + 3 * i;
    const bool is_bad = std::binary_search(bad.begin(), bad.end(), i);
    if (is_bad) perm_fuzz::check(n[0] == 0 && n[1] == 0 && n[2] == 0, "a bad normal is left (0, 0, 0)");
    else perm_fuzz::check(std::abs(std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) - 1.0f) < 1e-4f, "unit normals");
  }
  // A root file needs every normal: give the bad ones one, as a head would.
  perm::fill_root_normals(r, bad, [](const float*, float* n) { n[2] = 2.0f; });
  const perm::RootSet back = perm::parse_roots(perm::format_roots(r), "fuzz round trip");
  perm_fuzz::check(back.positions == r.positions, "positions round trip");
  return 0;
}
