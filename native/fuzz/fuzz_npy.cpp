// libFuzzer target: the .npy hair reader (perm::parse_hair with HairFormat::Npy).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Npy);
  return 0;
}
