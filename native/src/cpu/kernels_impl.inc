// The kernels of kernels.h, compiled once per instruction set: kernels_<isa>.cpp defines PERM_KERNEL_NS
// (the namespace of that set) and includes this file with its own -march flag.
//
// One-definition-rule firewall: Eigen is renamed to a namespace of this set (the same device TFLite uses), so
// none of its out-of-line template instantiations can be merged by the linker with the baseline copies built
// for another instruction set. The build checks that this object defines no other external symbols
// (cmake/check_kernel_symbols.cmake); do not include headers here that instantiate std:: templates out of line.
#ifndef PERM_KERNEL_NS
#error "define PERM_KERNEL_NS before including kernels_impl.inc"
#endif

#define PERM_KERNEL_CAT2(a, b) a##b
#define PERM_KERNEL_CAT(a, b) PERM_KERNEL_CAT2(a, b)
#define Eigen PERM_KERNEL_CAT(perm_eigen_, PERM_KERNEL_NS)
#define EIGEN_DONT_PARALLELIZE  // serial: the callers tile the work over threads
#include <Eigen/Core>

#include "kernels.h"

namespace perm::cpu::PERM_KERNEL_NS {
namespace {

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using CMap = Eigen::Map<const RowMat, Eigen::Unaligned, Eigen::OuterStride<>>;
using MMap = Eigen::Map<RowMat, Eigen::Unaligned, Eigen::OuterStride<>>;

template <bool TA, bool TB>
void gemm(int64_t M, int64_t N, int64_t K, float alpha, const float* A, int64_t lda, const float* B,
          int64_t ldb, float* C, int64_t ldc, bool accumulate) {
  MMap c(C, M, N, Eigen::OuterStride<>(ldc));
  if (K == 0) {
    if (!accumulate) c.setZero();
    return;
  }
  // A stored as op(A) or as its transpose; Eigen folds the transposes and alpha into one GEBP call.
  CMap a(A, TA ? K : M, TA ? M : K, Eigen::OuterStride<>(lda));
  CMap b(B, TB ? N : K, TB ? K : N, Eigen::OuterStride<>(ldb));
  auto run = [&](const auto& x, const auto& y) {
    if (accumulate)
      c.noalias() += alpha * (x * y);
    else
      c.noalias() = alpha * (x * y);
  };
  if constexpr (TA && TB)
    run(a.transpose(), b.transpose());
  else if constexpr (TA)
    run(a.transpose(), b);
  else if constexpr (TB)
    run(a, b.transpose());
  else
    run(a, b);
}

void sgemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, float alpha, const float* A,
           int64_t lda, const float* B, int64_t ldb, float* C, int64_t ldc, bool accumulate) {
  if (M <= 0 || N <= 0) return;
  if (trans_a)
    trans_b ? gemm<true, true>(M, N, K, alpha, A, lda, B, ldb, C, ldc, accumulate)
            : gemm<true, false>(M, N, K, alpha, A, lda, B, ldb, C, ldc, accumulate);
  else
    trans_b ? gemm<false, true>(M, N, K, alpha, A, lda, B, ldb, C, ldc, accumulate)
            : gemm<false, false>(M, N, K, alpha, A, lda, B, ldb, C, ldc, accumulate);
}

void softplus(const float* x, float* y, int64_t n, float gain) {
  using Arr = Eigen::Array<float, Eigen::Dynamic, 1>;
  Eigen::Map<const Arr> v(x, n);
  Eigen::Map<Arr>(y, n) = (v.max(0.f) + (-v.abs()).exp().log1p()) * gain;
}

#include "direct_conv_impl.inc"

}  // namespace

extern const KernelTable table;
const KernelTable table = {PERM_KERNEL_ISA_NAME, &sgemm,           &softplus,         kDirectConv,
                           kDirectConvRows,      kDirectConvLanes, kDirectConvWeight};

}  // namespace perm::cpu::PERM_KERNEL_NS
