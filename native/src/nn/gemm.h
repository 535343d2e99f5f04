// Private: Eigen GEMM split over fixed column blocks of the output (deterministic for any thread count;
// each block runs Eigen serially inside the OpenMP region, so Eigen never nests its own threads).
#pragma once

#include <Eigen/Core>
#include <algorithm>

namespace perm::nn::detail {

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using CMap = Eigen::Map<const RowMat, Eigen::Unaligned, Eigen::OuterStride<>>;
using MMap = Eigen::Map<RowMat, Eigen::Unaligned, Eigen::OuterStride<>>;

inline CMap cmap(const float* p, Eigen::Index rows, Eigen::Index cols) {
  return CMap(p, rows, cols, Eigen::OuterStride<>(cols));
}
inline MMap mmap(float* p, Eigen::Index rows, Eigen::Index cols) {
  return MMap(p, rows, cols, Eigen::OuterStride<>(cols));
}

// c (+)= a * b, c [M,N]; a and b any Eigen expressions (e.g. transposed maps).
template <class A, class B>
void par_gemm(const A& a, const B& b, MMap c, bool accumulate) {
  const Eigen::Index n = c.cols(), blk = 64;
  const Eigen::Index nb = (n + blk - 1) / blk;
#pragma omp parallel for schedule(static) if (c.rows() * c.cols() * a.cols() >= (Eigen::Index(1) << 18))
  for (Eigen::Index t = 0; t < nb; ++t) {
    Eigen::Index j = t * blk, w = std::min(blk, n - j);
    if (accumulate)
      c.middleCols(j, w).noalias() += a * b.middleCols(j, w);
    else
      c.middleCols(j, w).noalias() = a * b.middleCols(j, w);
  }
}

}  // namespace perm::nn::detail
