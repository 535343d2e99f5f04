// Private: the hot numeric kernels, compiled once per instruction set (kernels_<isa>.cpp) and chosen at run
// time from the CPU (dispatch.cpp). Everything else in the library is built for the baseline (x86-64-v2), so
// a module built here runs on any x86-64 CPU of the last fifteen years, and the GEMMs still use AVX2+FMA or
// AVX-512 where the CPU has them.
//
// The kernels are serial: callers split the work over OpenMP threads in fixed tiles (determinism: the same
// kernel set gives the same bits for any thread count).
#pragma once

#include <cstdint>

namespace perm::cpu {

// Row-major single-precision GEMM:  C = alpha * op(A) * op(B)  (+ C when accumulate).
//   op(A) is M by K: A stored M by K (lda >= K), or K by M when trans_a (lda >= M).
//   op(B) is K by N: B stored K by N (ldb >= N), or N by K when trans_b (ldb >= K).
//   C is M by N with row stride ldc >= N; it must not alias A or B.
using SgemmFn = void (*)(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, float alpha,
                         const float* A, int64_t lda, const float* B, int64_t ldb, float* C, int64_t ldc,
                         bool accumulate);

// y[i] = gain * softplus(x[i]) = gain * (max(x, 0) + log1p(exp(-|x|))), n elements (x may equal y).
using SoftplusFn = void (*)(const float* x, float* y, int64_t n, float gain);

struct KernelTable {
  const char* isa;  // "x86-64-v4" (AVX-512), "x86-64-v3" (AVX2+FMA), "x86-64-v2" (SSE4.2) or "generic"
  SgemmFn sgemm;
  SoftplusFn softplus;
};

// The table in use: the best one the CPU (and its operating system) supports, or the one PERM_ISA names
// (x86-64-v2 / v3 / v4 / generic; a set the CPU cannot run is refused with an error on first use).
const KernelTable& kernels();

}  // namespace perm::cpu
