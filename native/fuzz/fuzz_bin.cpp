// libFuzzer target: the CT2Hair .bin hair reader (perm::parse_hair with HairFormat::Bin).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Bin);
  return 0;
}
