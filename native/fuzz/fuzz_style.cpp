// libFuzzer target: the groom style JSON reader (perm::groom::style_from_json). It may throw
// std::invalid_argument only; whatever it accepts must be valid and survive to_json -> style_from_json.
#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include "perm/groom.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  perm::groom::Style s;
  try {
    s = perm::groom::style_from_json(text);
  } catch (const std::invalid_argument&) {
    return 0;
  }
  const std::string once = perm::groom::to_json(s);
  if (perm::groom::to_json(perm::groom::style_from_json(once)) != once) {
    std::fprintf(stderr, "fuzz invariant failed: style JSON does not round-trip\n");
    std::abort();
  }
  return 0;
}
