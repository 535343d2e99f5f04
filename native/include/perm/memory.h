// Large buffers. On the machines we target, the first touch of freshly mapped memory costs about 1 s per
// 100 MB (page faults), more than most computations on it; glibc maps every allocation above 32 MB
// afresh. Advising transparent huge pages before the first touch cuts that ~500-fold.
#pragma once

#include <cstddef>
#include <vector>

namespace perm {

// Buffers at least this large are worth huge pages (smaller ones come from the reused heap).
constexpr size_t kHugeThreshold = size_t(8) << 20;

// Advise transparent huge pages for [p, p + bytes) if it is large (>= kHugeThreshold). Advice only.
void advise_huge(void* p, size_t bytes);

// Reserve n elements of v and advise huge pages for that block before it is first touched.
template <typename T>
void reserve_huge(std::vector<T>& v, size_t n) {
  v.reserve(n);
  advise_huge(v.data(), n * sizeof(T));
}

// Room for n elements in v, on huge pages advised before the first touch when v must grow. The old values are
// dropped rather than copied: for scratch and output buffers whose every value is written before it is read.
template <typename T>
void grow_huge(std::vector<T>& v, size_t n) {
  if (v.capacity() >= n) return;
  v.clear();
  reserve_huge(v, n);
}

}  // namespace perm
