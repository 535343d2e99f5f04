// Shared by the libFuzzer targets: a reader may throw the errors it documents, nothing else; whatever it
// accepts must survive a write -> read round trip bit-exactly.
#pragma once

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <stdexcept>

#include "perm/io.h"

namespace perm_fuzz {

inline void check(bool ok, const char* what) {
  if (!ok) {
    std::fprintf(stderr, "fuzz invariant failed: %s\n", what);
    std::abort();
  }
}

inline bool bit_equal(const perm::Strands& a, const perm::Strands& b) {
  return a.offsets == b.offsets && a.points.size() == b.points.size() &&
         (a.points.empty() || std::memcmp(a.points.data(), b.points.data(), a.points.size() * sizeof(float)) == 0);
}

// Parse `data` as `format`; if accepted, the strands must be valid and re-encode to the same strands.
inline void fuzz_hair_format(const uint8_t* data, size_t size, perm::HairFormat format,
                             const perm::ReadOptions& options = {}) {
  perm::HairAttributes attrs;
  perm::Strands s;
  try {
    s = perm::parse_hair(data, size, format, "fuzz", &attrs, options);
  } catch (const std::runtime_error&) {
    return;
  } catch (const std::invalid_argument&) {
    return;
  }
  s.validate("fuzz result");
  perm::WriteOptions o;
  o.attributes = &attrs;
  const std::vector<uint8_t> again = perm::encode_hair(s, format, o);
  perm::HairAttributes attrs2;
  const perm::Strands back = perm::parse_hair(again.data(), again.size(), format, "fuzz round trip", &attrs2);
  check(bit_equal(s, back), "write -> read round trip changed the strands");
  check(attrs.thickness.size() == attrs2.thickness.size() && attrs.colors.size() == attrs2.colors.size(),
        "write -> read round trip changed the .hair attributes");
}

}  // namespace perm_fuzz
