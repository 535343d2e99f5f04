// libFuzzer target: the .ply hair reader (perm::parse_hair with HairFormat::Ply).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Ply);
  return 0;
}
