// Private: the dispatched GEMM (cpu/kernels.h) split over fixed column blocks of the output (deterministic for
// any thread count; each block runs the serial kernel inside the OpenMP region, so nothing nests threads).
#pragma once

#include <algorithm>
#include <cstdint>

#include "kernels.h"

namespace perm::cpu {

// C [M,N] (+)= alpha * op(A) * op(B), row-major, with the layout of SgemmFn.
inline void parallel_sgemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, float alpha, const float* A,
                     int64_t lda, const float* B, int64_t ldb, float* C, int64_t ldc, bool accumulate) {
  const auto sgemm = kernels().sgemm;
  const int64_t blk = 64, nb = (N + blk - 1) / blk;
#pragma omp parallel for schedule(static) if (M * N * K >= (int64_t(1) << 18))
  for (int64_t t = 0; t < nb; ++t) {
    const int64_t j = t * blk, w = std::min(blk, N - j);
    sgemm(trans_a, trans_b, M, w, K, alpha, A, lda, trans_b ? B + j * ldb : B + j, ldb, C + j, ldc, accumulate);
  }
}

}  // namespace perm::cpu
