// Texture fitting from strands (PERM_REFERENCE §5.7): nearest root per texel, encode, Adam on L_geo.
#include "perm/texture_fit.h"

#include <Eigen/Core>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "perm/codec.h"
#include "perm/scalp.h"

namespace perm {

std::vector<int32_t> nearest_root_per_texel(const float* uv, size_t n, int R, float radius, std::vector<float>* dist2) {
  if (R < 2 || R > 4096) throw std::invalid_argument("nearest_root_per_texel: resolution must be in [2, 4096]");
  if (!(radius > 0.0f) || radius > 1.0f) throw std::invalid_argument("nearest_root_per_texel: radius must be in (0, 1]");
  // Bucket grid with cells of `radius`: the nearest root within radius lies in the 3x3 cells around a texel.
  const int G = std::max(1, int(std::ceil(1.0f / radius)));
  std::vector<int32_t> start(size_t(G) * G + 1, 0), order(n);
  auto cell_of = [&](float x) { return std::min(G - 1, std::max(0, int(x * float(G)))); };
  for (size_t i = 0; i < n; ++i) ++start[size_t(cell_of(uv[2 * i + 1])) * G + cell_of(uv[2 * i]) + 1];
  for (size_t c = 0; c < size_t(G) * G; ++c) start[c + 1] += start[c];
  std::vector<int32_t> fill(start.begin(), start.end() - 1);
  for (size_t i = 0; i < n; ++i) order[size_t(fill[size_t(cell_of(uv[2 * i + 1])) * G + cell_of(uv[2 * i])]++)] = int32_t(i);
  // Within a cell roots are in increasing index order, so strict < keeps the lowest index on ties.
  std::vector<int32_t> out(size_t(R) * R, -1);
  if (dist2) dist2->assign(size_t(R) * R, std::numeric_limits<float>::infinity());
  const float r2 = radius * radius;
#pragma omp parallel for schedule(static)
  for (int row = 0; row < R; ++row) {
    const float v = texel_to_uv(row, R);
    const int cy = cell_of(v);
    for (int col = 0; col < R; ++col) {
      const float u = texel_to_uv(col, R);
      const int cx = cell_of(u);
      float best = r2;
      int32_t arg = -1;
      for (int y = std::max(0, cy - 1); y <= std::min(G - 1, cy + 1); ++y)
        for (int x = std::max(0, cx - 1); x <= std::min(G - 1, cx + 1); ++x) {
          const size_t c = size_t(y) * G + x;
          for (int32_t k = start[c]; k < start[c + 1]; ++k) {
            const int32_t i = order[size_t(k)];
            const float du = uv[2 * size_t(i)] - u, dv = uv[2 * size_t(i) + 1] - v;
            const float d2 = du * du + dv * dv;
            if (d2 < best || (d2 == best && (arg < 0 || i < arg))) best = d2, arg = i;
          }
        }
      out[size_t(row) * R + col] = arg;
      if (dist2 && arg >= 0) (*dist2)[size_t(row) * R + col] = best;
    }
  }
  return out;
}

namespace {

// Root positions #N*3 of strands with a uniform point count.
std::vector<float> strand_roots(const Strands& s) {
  std::vector<float> r(3 * s.num_strands());
  for (size_t i = 0; i < s.num_strands(); ++i) std::copy(s.strand(i), s.strand(i) + 3, &r[3 * i]);
  return r;
}

}  // namespace

TextureFit fit_texture(const Strands& strands, const Head& head, const StrandCodec& codec,
                       const TextureFitOptions& o, const FitCallback& callback) {
  const auto t0 = std::chrono::steady_clock::now();
  if (codec.num_coeffs() == 0) throw std::invalid_argument("fit_texture: the codec is empty");
  if (o.resolution < 2 || o.resolution > 4096)
    throw std::invalid_argument("fit_texture: resolution must be in [2, 4096], got " + std::to_string(o.resolution));
  if (!(o.mask_radius > 0.0f && o.mask_radius <= 1.0f))
    throw std::invalid_argument("fit_texture: mask_radius must be in (0, 1] (normalised uv)");
  if (o.iterations < 0) throw std::invalid_argument("fit_texture: iterations must be >= 0");
  if (!(o.learning_rate > 0.0f) || !std::isfinite(o.learning_rate))
    throw std::invalid_argument("fit_texture: learning_rate must be positive");
  strands.validate("fit_texture: strands");
  const size_t N = strands.num_strands();
  if (N == 0) throw std::invalid_argument("fit_texture: no strands");
  if (strands.uniform_size() != size_t(kStrandSamples))
    throw std::invalid_argument("fit_texture: every strand needs exactly 100 points (resample first)");
  for (float x : strands.points)
    if (!std::isfinite(x)) throw std::invalid_argument("fit_texture: strands have non-finite points (sanitize first)");

  const int K = codec.num_coeffs(), R = o.resolution;
  const size_t RR = size_t(R) * R;
  TextureFit fit;
  // 1. Roots to normalised uv.
  const std::vector<float> roots = strand_roots(strands);
  fit.roots_uvw.resize(3 * N);
  cartesian_to_spherical(roots.data(), N, head.centroid(), fit.roots_uvw.data());
  std::vector<float> uv(2 * N), uv_hat(2 * N);
  for (size_t i = 0; i < N; ++i) uv[2 * i] = fit.roots_uvw[3 * i], uv[2 * i + 1] = fit.roots_uvw[3 * i + 1];
  rescale_uv(uv.data(), N, head.scalp_bounds(), uv_hat.data());
  fit.root_texels.resize(N);
  for (size_t i = 0; i < N; ++i)
    fit.root_texels[i] = uv_to_texel(uv_hat[2 * i + 1], R) * R + uv_to_texel(uv_hat[2 * i], R);

  // 2.-3. Nearest root per texel, mask, initial codes. The search reaches half a texel diagonal at least,
  // so that every root's own texel finds a root (low resolutions).
  const float half_diagonal = 0.5f * std::sqrt(2.0f) / float(R - 1) * 1.0001f;
  std::vector<float> d2;
  std::vector<int32_t> nearest = nearest_root_per_texel(uv_hat.data(), N, R, std::max(o.mask_radius, half_diagonal), &d2);
  {
    std::vector<uint8_t> own(RR, 0);
    for (int32_t p : fit.root_texels) own[size_t(p)] = 1;
    const float r2 = o.mask_radius * o.mask_radius;
    for (size_t p = 0; p < RR; ++p)
      if (!(d2[p] <= r2) && !own[p]) nearest[p] = -1;
  }
  const RowMatrixXf codes = codec.encode(strands);  // #N by K
  GeometryTexture& t = fit.texture;
  t.channels = K, t.height = R, t.width = R;
  t.coeffs.resize(size_t(K) * RR);
  t.mask.assign(RR, 0);
  const Eigen::VectorXf& zero_code = codec.encode_offset();
  for (size_t p = 0; p < RR; ++p) {
    const int32_t r = nearest[p];
    t.mask[p] = r >= 0;
    for (int k = 0; k < K; ++k) t.coeffs[size_t(k) * RR + p] = r >= 0 ? codes(r, k) : zero_code[k];
  }

  // 4. Parameters: the distinct nearest texels of the roots (sorted), each root pointing at its row.
  std::vector<int32_t> texels(fit.root_texels);
  std::sort(texels.begin(), texels.end());
  texels.erase(std::unique(texels.begin(), texels.end()), texels.end());
  fit.refined_texels = texels.size();
  std::vector<int32_t> param_of_root(N);
  for (size_t i = 0; i < N; ++i)
    param_of_root[i] = int32_t(std::lower_bound(texels.begin(), texels.end(), fit.root_texels[i]) - texels.begin());
  const size_t T = texels.size();
  RowMatrixXf P(Eigen::Index(T), K), M = RowMatrixXf::Zero(Eigen::Index(T), K), V = M, gP(Eigen::Index(T), K);
  for (size_t j = 0; j < T; ++j)
    for (int k = 0; k < K; ++k) P(Eigen::Index(j), k) = t.coeffs[size_t(k) * RR + size_t(texels[j])];

  // L_geo in centimetres (see TextureFitOptions::loss_scale): pred and target scaled, gradient scaled back.
  float scale = o.loss_scale;
  if (scale == 0.0f) {
    const std::string& u = codec.info().units;
    scale = u == "m" ? 100.0f : u == "cm" ? 1.0f : u == "mm" ? 0.1f : 0.0f;
    if (scale == 0.0f) throw std::invalid_argument("fit_texture: codec units '" + u + "' unknown (m, cm or mm)");
  }
  if (!(scale > 0.0f) || !std::isfinite(scale)) throw std::invalid_argument("fit_texture: loss_scale must be positive");
  Strands target = strands;
  for (float& x : target.points) x *= scale;
  std::vector<float> roots_scaled(roots);
  for (float& x : roots_scaled) x *= scale;
  Strands pred = Strands::uniform(N, kStrandSamples);
  std::vector<float> grad(pred.points.size());
  RowMatrixXf C(Eigen::Index(N), K), gC(Eigen::Index(N), K);
  const RowMatrixXf& D = codec.decode_basis();  // K x 297
  auto forward = [&](bool with_grad) {
    for (size_t i = 0; i < N; ++i) C.row(Eigen::Index(i)) = P.row(param_of_root[i]);
    // scale·decode(c) + scale·root = decode(scale·c) - d0 + scale·d0 + scale·root: decode the scaled code.
    C *= scale;
    codec.decode_into(C.data(), size_t(K), N, K, roots_scaled.data(), pred.points.data());
    const Eigen::VectorXf& d0 = codec.decode_offset();
#pragma omp parallel for schedule(static)
    for (long long i = 0; i < (long long)N; ++i) {
      float* p = pred.points.data() + size_t(i) * 3 * kStrandSamples + 3;
      for (int j = 0; j < kSpatialSize; ++j) p[j] += (scale - 1.0f) * d0[j];
    }
    return geo_loss(pred, target, with_grad ? grad.data() : nullptr);
  };
  fit.loss_initial = forward(false);
  fit.position_error_initial = position_error(pred, target) / scale;
  double b1t = 1.0, b2t = 1.0;
  for (int step = 1; step <= o.iterations; ++step) {
    const GeoLoss l = forward(true);
    // dL/dc = dL/d(points 1..99) · Dᵀ; the root rows (columns 0..2) do not depend on the code.
    Eigen::Map<const RowMatrixXf, 0, Eigen::OuterStride<>> G(grad.data() + 3, Eigen::Index(N), kSpatialSize,
                                                             Eigen::OuterStride<>(3 * kStrandSamples));
    gC.noalias() = scale * (G * D.transpose());  // d(scaled points)/dc = scale·Dᵀ
    gP.setZero();
    for (size_t i = 0; i < N; ++i) gP.row(param_of_root[i]) += gC.row(Eigen::Index(i));  // fixed order: deterministic
    b1t *= o.beta1, b2t *= o.beta2;
    const float c1 = float(1.0 / (1.0 - b1t)), c2 = float(1.0 / (1.0 - b2t));
    M = o.beta1 * M + (1.0f - o.beta1) * gP;
    V = o.beta2 * V + (1.0f - o.beta2) * gP.cwiseAbs2();
    P.array() -= o.learning_rate * (M.array() * c1) / ((V.array() * c2).sqrt() + o.eps);
    if (callback && !callback(step, l)) break;
  }
  fit.loss_final = forward(false);
  fit.position_error_final = position_error(pred, target) / scale;
  for (size_t j = 0; j < T; ++j)
    for (int k = 0; k < K; ++k) t.coeffs[size_t(k) * RR + size_t(texels[j])] = P(Eigen::Index(j), k);
  fit.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return fit;
}

}  // namespace perm
