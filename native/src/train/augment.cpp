// Mirror augmentation through x = 0 for strands and geometry textures.
#include "perm/train/augment.h"

#include <Eigen/Core>
#include <cmath>
#include <stdexcept>
#include <string>

#include "perm/codec.h"

namespace perm::train {

void mirror_points(float* xyz, size_t n) {
  for (size_t i = 0; i < n; ++i) xyz[3 * i] = -xyz[3 * i];
}

Strands mirror_strands(const Strands& strands) {
  Strands out = strands;
  mirror_points(out.points.data(), out.num_points());
  return out;
}

GeometryTexture mirror_texture(const GeometryTexture& t, const StrandCodec& codec, const ScalpBounds& b) {
  const int K = t.channels, H = t.height, W = t.width;
  const size_t HW = size_t(H) * size_t(W);
  if (K < 1 || H < 2 || W < 2 || t.coeffs.size() != size_t(K) * HW || t.mask.size() != HW)
    throw std::invalid_argument("mirror_texture: texture sizes are inconsistent");
  if (K > codec.num_coeffs())
    throw std::invalid_argument("mirror_texture: the texture has " + std::to_string(K) + " channels, the codec only " +
                                std::to_string(codec.num_coeffs()));
  if (!(b.u_max > b.u_min)) throw std::invalid_argument("mirror_texture: scalp bounds need u_max > u_min");
  // c' = E M (d0 + Dᵀ c) + e0 = A c + a with A = E M Dᵀ (K x K), a = E M d0 + e0.
  const RowMatrixXf D = codec.decode_basis().topRows(K), E = codec.encode_basis().topRows(K);
  RowMatrixXf MD = D;  // rows: M applied to each decode basis strand
  Eigen::VectorXf md0 = codec.decode_offset();
  for (int j = 0; j < kFreqLength; ++j) {
    MD.col(3 * j) *= -1.0f;
    md0[3 * j] = -md0[3 * j];
  }
  const RowMatrixXf A = E * MD.transpose();  // K x K: c'ᵀ = A cᵀ
  const Eigen::VectorXf a = E * md0 + codec.encode_offset().head(K);
  // Source column of every output column: the texel at 1 - u.
  std::vector<int> src(static_cast<size_t>(W));
  const float range = b.u_max - b.u_min;
  for (int j = 0; j < W; ++j) {
    const float u = b.u_min + texel_to_uv(j, W) * range;
    const float us = ((1.0f - u) - b.u_min) / range;
    const float tol = 0.5f / float(W - 1);  // half a texel outside the box still rounds onto the border
    src[size_t(j)] = (us < -tol || us > 1.0f + tol) ? -1 : uv_to_texel(std::min(1.0f, std::max(0.0f, us)), W);
  }
  GeometryTexture out;
  out.channels = K, out.height = H, out.width = W;
  out.coeffs.resize(t.coeffs.size());
  out.mask.assign(HW, 0);
  const Eigen::VectorXf& zero = codec.encode_offset();
#pragma omp parallel for schedule(static)
  for (int row = 0; row < H; ++row) {
    Eigen::VectorXf c(K), m(K);
    for (int col = 0; col < W; ++col) {
      const size_t p = size_t(row) * W + col;
      const int s = src[size_t(col)];
      const bool hair = s >= 0 && t.mask[size_t(row) * W + s];
      if (hair) {
        const size_t q = size_t(row) * W + size_t(s);
        for (int k = 0; k < K; ++k) c[k] = t.coeffs[size_t(k) * HW + q];
        m.noalias() = A * c + a;
      }
      out.mask[p] = hair;
      for (int k = 0; k < K; ++k) out.coeffs[size_t(k) * HW + p] = hair ? m[k] : zero[k];
    }
  }
  return out;
}

}  // namespace perm::train
