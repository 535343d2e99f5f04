#include "perm/memory.h"

#include <sys/mman.h>

#include <cstdint>

namespace perm {
namespace {
constexpr uintptr_t kHugePage = uintptr_t(2) << 20;
}  // namespace

void advise_huge(void* p, size_t bytes) {
  if (bytes < kHugeThreshold || p == nullptr) return;
#ifdef MADV_HUGEPAGE
  const uintptr_t b = (uintptr_t(p) + kHugePage - 1) & ~(kHugePage - 1);
  const uintptr_t e = (uintptr_t(p) + bytes) & ~(kHugePage - 1);
  if (e > b) ::madvise(reinterpret_cast<void*>(b), e - b, MADV_HUGEPAGE);  // failure is harmless
#else
  (void)p, (void)bytes;
#endif
}

}  // namespace perm
