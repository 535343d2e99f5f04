// libFuzzer target: the .data hair reader (perm::parse_hair with HairFormat::Data).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Data);
  return 0;
}
