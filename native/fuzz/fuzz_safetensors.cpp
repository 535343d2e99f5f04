// libFuzzer target: perm::parse_safetensors. It may throw std::invalid_argument only; whatever it accepts must
// survive serialize -> parse with equal tensors and metadata.
#include <cstdio>
#include <cstdlib>
#include <stdexcept>

#include "perm/safetensors.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm::TensorFile f;
  try {
    f = perm::parse_safetensors(data, size, "fuzz");
  } catch (const std::invalid_argument&) {
    return 0;
  }
  const std::vector<uint8_t> again = perm::serialize_safetensors(f);
  const perm::TensorFile g = perm::parse_safetensors(again.data(), again.size(), "fuzz round trip");
  bool same = f.metadata == g.metadata && f.tensors.size() == g.tensors.size();
  for (const auto& [name, t] : f.tensors) {
    auto it = g.tensors.find(name);
    same = same && it != g.tensors.end() && it->second.dtype == t.dtype && it->second.shape == t.shape &&
           it->second.data == t.data;
  }
  if (!same) {
    std::fprintf(stderr, "fuzz invariant failed: serialize -> parse changed the file\n");
    std::abort();
  }
  return 0;
}
