// libFuzzer target: the USD text (.usda) BasisCurves reader (perm::parse_hair with HairFormat::Usda).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Usda);
  return 0;
}
