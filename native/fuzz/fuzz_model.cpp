// libFuzzer target: perm::model::PermModel::load_memory (model files). Bad input may throw
// std::invalid_argument only (never crash, leak, or allocate past the file's own size); whatever loads must
// save and load again to the same configuration and weights.
#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <unistd.h>

#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/safetensors.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  std::unique_ptr<perm::model::PermModel> m;
  try {
    m = std::make_unique<perm::model::PermModel>(perm::model::PermModel::load_memory(data, size, "fuzz"));
  } catch (const std::invalid_argument&) {
    return 0;
  }
  char path[] = "/tmp/perm_fuzz_model_XXXXXX";
  const int fd = mkstemp(path);
  if (fd < 0) return 0;
  close(fd);
  m->save(path);
  auto again = perm::model::PermModel::load(path);
  std::remove(path);
  if (again.config().to_json() != m->config().to_json() || perm::model::PermNetworks::superres(again).knn_index() != perm::model::PermNetworks::superres(*m).knn_index()) {
    std::fprintf(stderr, "fuzz invariant failed: save -> load changed the model\n");
    std::abort();
  }
  return 0;
}
