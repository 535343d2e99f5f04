// libFuzzer target: the OBJ triangle-mesh reader (perm::parse_mesh_obj, scalp area).
#include <string>

#include "fuzz_common.h"
#include "perm/mesh.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm::Mesh m;
  try {
    m = perm::parse_mesh_obj(std::string(reinterpret_cast<const char*>(data), size), "fuzz.obj");
  } catch (const std::runtime_error&) {
    return 0;
  } catch (const std::invalid_argument&) {
    return 0;
  }
  m.validate("fuzz mesh");  // an accepted mesh must be consistent (throws -> reported as a crash)
  return 0;
}
