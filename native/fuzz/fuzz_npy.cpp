// libFuzzer target: the .npy hair reader (perm::parse_hair with HairFormat::Npy).
#include "fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Npy);
  // Again with a points-per-strand count from the last byte (vertex-only / (M, 3) files).
  perm::ReadOptions o;
  o.points_per_strand = size ? 1 + data[size - 1] % 8 : 1;
  perm_fuzz::fuzz_hair_format(data, size, perm::HairFormat::Npy, o);
  return 0;
}
