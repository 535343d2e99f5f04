// PermModel's staged evaluation (perm/model/perm.h): the networks built from the configuration, the guide roots
// on the head, M(θ, β, R) with its per-stage caches, and the gradients through it.
#include "perm/model/perm.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <exception>
#include <stdexcept>

#ifdef _OPENMP  // the fuzzers build without OpenMP
#include <omp.h>
#endif

#include "../cpu/parallel_gemm.h"
#include "model_detail.h"
#include "perm/bvh.h"
#include "perm/memory.h"
#include "perm/hair.h"
#include "perm/model/encoder.h"
#include "perm/model/stylegan.h"
#include "perm/model/unet.h"
#include "perm/nn/module.h"
#include "perm/scalp.h"
#include "perm/texture.h"

namespace perm::model {
namespace {

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

// Run G→F and D side by side, one thread each? Only with 2–3 threads outside any parallel region: with 4 or
// more, each network gets every thread in turn (nesting is off by default, so sections would idle the rest).
bool concurrent_branches() {
#ifdef _OPENMP
  return !omp_in_parallel() && omp_get_max_threads() >= 2 && omp_get_max_threads() <= 3;
#else
  return false;
#endif
}

bool same_bits(const nn::Tensor& a, const nn::Tensor& b) {
  return a.shape() == b.shape() && (a.numel() == 0 || std::memcmp(a.data(), b.data(), sizeof(float) * a.numel()) == 0);
}

}  // namespace

// ---- construction -------------------------------------------------------------------------------------------

PermModel::PermModel(const PermConfig& cfg) : cfg_(cfg) {
  cfg_.validate();
  priors_ = LatentPriors(cfg_);
  build();
}
PermModel::~PermModel() = default;
PermModel::PermModel(PermModel&&) noexcept = default;
PermModel& PermModel::operator=(PermModel&&) noexcept = default;

void PermModel::build() {
  guide_ = std::make_unique<GuideGenerator>(cfg_.guide);
  superres_ = std::make_unique<Upsampler>(cfg_.superres);
  superres_->set_training(false);
  residual_ = std::make_unique<ResidualDecoder>(cfg_.residual);
  encoder_ = std::make_unique<Encoder>(cfg_.encoder);
  encoder_->set_training(false);
  invalidate();
}

void PermModel::invalidate() {
  have_theta_ = have_beta_ = have_roots_ = false;
  out_ = PermOutput{};
}

void PermModel::set_codec(const StrandCodec& codec) {
  if (codec.num_coeffs() != kMaxCoeffs)
    throw std::invalid_argument("PermModel: the codec has " + std::to_string(codec.num_coeffs()) +
                                " coefficients, expected " + std::to_string(kMaxCoeffs));
  codec_ = codec;
  guide_codec_ = codec.truncate(kGuideCoeffs);
  superres_codec_ = guide_codec_;
}

// ---- scalp --------------------------------------------------------------------------------------------------

void PermModel::set_head(const Head& head) {
  const int g = cfg_.guide_resolution(), r = cfg_.texture_resolution();
  const size_t n = size_t(g) * g;
  // Guide texel (h', w') sits where nearest-downsampling puts it: texel (floor(h' r/g), floor(w' r/g)) of the
  // r-grid (§5.5: 8k/255 for 32 -> 256).
  std::vector<float> uv_hat(2 * n), uv(2 * n);
  for (int h = 0; h < g; ++h)
    for (int w = 0; w < g; ++w) {
      const size_t i = size_t(h) * g + w;
      uv_hat[2 * i] = texel_to_uv(int(int64_t(w) * r / g), r);
      uv_hat[2 * i + 1] = texel_to_uv(int(int64_t(h) * r / g), r);
    }
  unrescale_uv(uv_hat.data(), n, cfg_.bounds, uv.data());
  guide_roots_.assign(3 * n, 0.f);
  rule_roots_.clear();
  size_t misses = 0;
  for (size_t i = 0; i < n; ++i) {
    float d[3];
    const float u = uv[2 * i], v = uv[2 * i + 1];
    RayHit hit;
    if (u > 0 && u < 1 && v > 0 && v < 1) {
      spherical_direction(u, v, d);
      hit = head.bvh().raycast(cfg_.centroid.data(), d);
    }
    for (int k = 0; k < 3; ++k) guide_roots_[3 * i + k] = cfg_.centroid[k] + (hit.hit() ? hit.t * d[k] : 0.f);
    if (!hit.hit())
      ++misses;
    else
      rule_roots_.insert(rule_roots_.end(), guide_roots_.begin() + 3 * i, guide_roots_.begin() + 3 * i + 3);
  }
  guide_misses_ = misses;
  head_sdf_ = head.sdf_grid_on_demand();  // built by the first rejection lookup, not here
  if (have_theta_) compute_guide_strands();
}

void PermModel::compute_guide_strands() {
  const int g = cfg_.guide_resolution();
  const size_t n = size_t(g) * g;
  if (guide_roots_.size() != 3 * n) return;
  out_.guide_strands = Strands::uniform(n, kStrandSamples);
  guide_codec_.decode_planes_into(out_.guide_texture.data(), n, kGuideCoeffs, guide_roots_.data(),
                                  out_.guide_strands.points.data());
}

// ---- M(θ, β, R) ---------------------------------------------------------------------------------------------

const PermOutput& PermModel::generate(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                                      const FilterOptions& filter) {
  if (codec_.num_coeffs() == 0) throw std::logic_error("PermModel::generate: the model has no weights (init or load it)");
  if (guide_roots_.empty()) throw std::logic_error("PermModel::generate: call set_head() first");
  if (n > 4000000) throw std::invalid_argument("generate: " + std::to_string(n) + " roots (at most 4,000,000)");
  if (n && !roots) throw std::invalid_argument("generate: roots is null");
  for (size_t i = 0; i < 3 * n; ++i)
    if (!std::isfinite(roots[i])) throw std::invalid_argument("generate: root " + std::to_string(i / 3) + " is not finite");
  nn::Tensor th = theta_wplus(theta), be = beta_wplus(beta);
  out_.timings_ms.clear();
  out_.branches_concurrent = false;
  const int R = cfg_.texture_resolution();
  const int64_t RR = int64_t(R) * R;

  const bool run_theta = !have_theta_ || !same_bits(th, theta_), run_beta = !have_beta_ || !same_bits(be, beta_);
  double ms_guide = 0, ms_superres = 0, ms_residual = 0;
  TextureOutput gt;
  // θ's branch (G then F) and β's (D) are independent until the decode.
  // Grad mode is per thread: each branch sets it where it runs (a concurrent branch runs on a worker thread).
  auto theta_branch = [&] {
    nn::GradMode grad(grad_enabled_);
    auto t0 = Clock::now();
    gt = guide_->synthesize(th.reshape({1, cfg_.theta_ws(), cfg_.guide.w_dim}));
    ms_guide = ms_since(t0);
    t0 = Clock::now();
    low_ = superres_->forward(gt.image, gt.mask);
    ms_superres = ms_since(t0);
  };
  auto beta_branch = [&] {
    nn::GradMode grad(grad_enabled_);
    nn::Bf16Convolutions bf16(residual_bf16_);  // used only where grad mode is off
    auto t0 = Clock::now();
    high_ = residual_->synthesize(be.reshape({1, cfg_.beta_ws(), cfg_.residual.w_dim})).image;
    ms_residual = ms_since(t0);
  };
  const bool concurrent = run_theta && run_beta && concurrent_branches();
  if (concurrent) {
    // Two or three threads: one branch each, their layers serial inside. The compact networks' narrow
    // layers split poorly over threads, and the kernels give the same floats for any thread count.
    std::exception_ptr err[2];
#pragma omp parallel sections num_threads(2)
    {
#pragma omp section
      {
#ifdef _OPENMP
        omp_set_num_threads(1);  // this thread's nested regions only, should nesting be enabled
#endif
        try {
          theta_branch();
        } catch (...) {
          err[0] = std::current_exception();
        }
      }
#pragma omp section
      {
#ifdef _OPENMP
        omp_set_num_threads(1);
#endif
        try {
          beta_branch();
        } catch (...) {
          err[1] = std::current_exception();
        }
      }
    }
    // A failed branch leaves this model's caches invalid rather than half-updated.
    if (err[0] || err[1]) have_theta_ = have_beta_ = false;
    for (auto& e : err)
      if (e) std::rethrow_exception(e);
  }
  auto commit_theta = [&] {
    out_.guide_texture = gt.image;
    out_.mask = gt.mask;
    out_.timings_ms["guide"] = ms_guide;
    out_.timings_ms["superres"] = ms_superres;
    theta_ = th;
    have_theta_ = true;
    theta_saved_ = grad_enabled_;
    compute_guide_strands();
  };
  auto commit_beta = [&] {
    out_.timings_ms["residual"] = ms_residual;
    beta_ = be;
    have_beta_ = true;
    beta_saved_ = grad_enabled_;
  };
  if (concurrent) {
    out_.branches_concurrent = true;
    commit_theta();
    commit_beta();
  } else {
    if (run_theta) theta_branch(), commit_theta();
    if (run_beta) beta_branch(), commit_beta();
  }
  if (!have_roots_ || roots_.size() != 3 * n || (n && std::memcmp(roots_.data(), roots, sizeof(float) * 3 * n) != 0)) {
    auto t0 = Clock::now();
    roots_.assign(roots, roots + 3 * n);
    texels_ = nearest_texels(cfg_.centroid.data(), cfg_.bounds, roots, n, R);
    guide_texel_of_root_.resize(n);
    const auto& knn = superres_->knn_index();
    const int k = cfg_.superres.knn;
    for (size_t i = 0; i < n; ++i)
      guide_texel_of_root_[i] = int32_t(knn[size_t(texels_[i]) * k]);  // nearest guide texel (sorted knn)
    have_roots_ = true;
    out_.timings_ms["roots"] = ms_since(t0);
  }
  // The decode below always reruns: it is cheap and filter options may differ.

  auto t0 = Clock::now();
  // Full texture [1,64,R,R] = [low | high].
  out_.texture = nn::Tensor({1, kMaxCoeffs, R, R});
  std::memcpy(out_.texture.data(), low_.data(), sizeof(float) * kGuideCoeffs * RR);
  std::memcpy(out_.texture.data() + kGuideCoeffs * RR, high_.data(), sizeof(float) * kResidualCoeffs * RR);

  // Bald roots are dropped before decoding; short strands after.
  std::vector<int32_t> cand;
  cand.reserve(n);
  out_.report = FilterReport{};
  out_.report.roots = n;
  const float* mask = out_.mask.data();
  for (size_t i = 0; i < n; ++i) {
    if (filter.enabled && mask[guide_texel_of_root_[i]] < filter.mask_threshold) {
      ++out_.report.bald;
      continue;
    }
    cand.push_back(int32_t(i));
  }
  const size_t m = cand.size();
  // Scratch and output buffers keep their capacity from call to call: a slider drag reuses the same pages
  // (fresh pages cost a page fault each; every value below is written before it is read).
  grow_huge(coeffs_, m * kMaxCoeffs);
  coeffs_.resize(m * kMaxCoeffs);
  croots_.resize(3 * m);
  float* coeffs = coeffs_.data();
  float* croots = croots_.data();
  const float* tex = out_.texture.data();
#pragma omp parallel for schedule(static) if (m > 4096)
  for (long long j = 0; j < (long long)m; ++j) {
    const int32_t i = cand[j], t = texels_[i];
    for (int c = 0; c < kMaxCoeffs; ++c) coeffs[j * kMaxCoeffs + c] = tex[c * RR + t];
    for (int d = 0; d < 3; ++d) croots[3 * j + d] = roots[3 * size_t(i) + d];
  }
  Strands& s = out_.strands;
  if (spare_strands_.points.capacity() > s.points.capacity()) {  // storage handed back by take_strands()
    s = std::move(spare_strands_);
    spare_strands_ = Strands{};
  }
  grow_huge(s.points, m * kStrandSamples * 3);
  s.points.resize(m * kStrandSamples * 3);
  s.offsets.resize(m + 1);
  for (size_t i = 0; i <= m; ++i) s.offsets[i] = int32_t(i * kStrandSamples);
  codec_.decode_into(coeffs, kMaxCoeffs, m, kMaxCoeffs, croots, s.points.data());
  std::vector<uint8_t> keep(m, 1);
  if (filter.enabled && filter.min_length > 0) {
#pragma omp parallel for schedule(static) if (m > 4096)
    for (long long j = 0; j < (long long)m; ++j) {
      keep[j] = polyline_length(s.points.data() + j * kStrandSamples * 3, kStrandSamples) >= filter.min_length;
    }
  }
  out_.kept.clear();
  size_t w = 0;
  for (size_t j = 0; j < m; ++j) {
    if (!keep[j]) {
      ++out_.report.short_strands;
      continue;
    }
    if (w != j)
      std::memmove(s.points.data() + w * kStrandSamples * 3, s.points.data() + j * kStrandSamples * 3,
                   sizeof(float) * kStrandSamples * 3);
    out_.kept.push_back(cand[j]);
    ++w;
  }
  if (w != m) {
    s.points.resize(w * kStrandSamples * 3);
    s.offsets.resize(w + 1);
  }
  out_.report.kept = w;
  out_.timings_ms["decode"] = ms_since(t0);
  return out_;
}

void PermModel::set_residual_bf16(bool on) {
  if (on != residual_bf16_) have_beta_ = false;
  residual_bf16_ = on;
}

Strands PermModel::take_strands() {
  Strands s = std::move(out_.strands);
  out_.strands = Strands{};
  return s;
}

Strands PermModel::reuse_strands(Strands storage) {
  if (storage.points.capacity() > std::max(spare_strands_.points.capacity(), out_.strands.points.capacity()))
    std::swap(spare_strands_, storage);
  return storage;
}

FilterReport PermModel::generate_points(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                                       int points, float* out, const FilterOptions& filter, int coeffs) {
  if (points < 2 || points > 1000)
    throw std::invalid_argument("generate_points: points per strand must be in [2, 1000], got " + std::to_string(points));
  if (coeffs < 1 || coeffs > kMaxCoeffs)
    throw std::invalid_argument("generate_points: coeffs must be in [1, 64], got " + std::to_string(coeffs));
  if (n && !out) throw std::invalid_argument("generate_points: out is null");
  const PermOutput& o = generate(theta, beta, roots, n, filter);
  const auto t0 = Clock::now();
  const size_t m = o.kept.size(), S = kStrandSamples;
  const float* src = o.strands.points.data();
  // Scratch kept from call to call (warm pages), every value written before it is read.
  if (coeffs < kMaxCoeffs && m) {  // decode the kept strands again from their first `coeffs` coefficients
    const int R = cfg_.texture_resolution();
    const int64_t RR = int64_t(R) * R;
    smooth_coeffs_.resize(m * size_t(coeffs));
    smooth_roots_.resize(3 * m);
    float* c = smooth_coeffs_.data();
    float* r = smooth_roots_.data();
    for (size_t j = 0; j < m; ++j) {
      const int32_t t = texels_[size_t(o.kept[j])];
      for (int k = 0; k < coeffs; ++k) c[j * size_t(coeffs) + size_t(k)] = o.texture.data()[k * RR + t];
      for (int d = 0; d < 3; ++d) r[3 * j + size_t(d)] = roots[3 * size_t(o.kept[j]) + size_t(d)];
    }
    grow_huge(smoothed_, m * S * 3);
    smoothed_.resize(m * S * 3);
    codec_.decode_into(c, size_t(coeffs), m, coeffs, r, smoothed_.data());
    src = smoothed_.data();
  }
  std::vector<int32_t>& strand_of = strand_of_;  // root -> its kept strand
  strand_of.assign(n, -1);
  for (size_t j = 0; j < m; ++j) strand_of[size_t(o.kept[j])] = int32_t(j);
  const size_t P = size_t(points);
#pragma omp parallel for schedule(static) if (n > 4096)
  for (long long ii = 0; ii < (long long)n; ++ii) {
    const size_t i = size_t(ii);
    float* q = out + i * P * 3;
    const int32_t j = strand_of[i];
    const float* p = j >= 0 ? src + size_t(j) * S * 3 : nullptr;
    if (p && P == S) {
      std::memcpy(q, p, sizeof(float) * S * 3);
    } else if (!p || !resample_polyline(p, S, P, q)) {  // dropped (or of zero length): onto its root
      for (size_t k = 0; k < P; ++k)
        for (int d = 0; d < 3; ++d) q[3 * k + size_t(d)] = roots[3 * i + size_t(d)];
    }
  }
  out_.timings_ms["points"] = ms_since(t0);  // smoothing, resampling and the copy into `out`
  return o.report;
}

std::pair<nn::Tensor, nn::Tensor> PermModel::backward(const float* grad_points, const nn::Tensor& grad_texture) {
  if (!have_theta_ || !have_beta_ || !have_roots_) throw std::logic_error("PermModel::backward: call generate() first");
  const int R = cfg_.texture_resolution();
  const int64_t RR = int64_t(R) * R;
  if (!grad_texture.empty()) grad_texture.expect_shape({1, kMaxCoeffs, R, R}, "backward: grad_texture");
  const size_t k = out_.kept.size();
  if (k && !grad_points) throw std::invalid_argument("backward: grad_points is null");
  {
    // Stages the last generate() ran for inference kept no activations: rerun them in grad mode on the cached
    // inputs. The kernels are deterministic, so the activations (and low_, high_) are the bits generate() used.
    nn::GradMode grad(true);
    if (!theta_saved_) {
      const TextureOutput gt = guide_->synthesize(theta_.reshape({1, cfg_.theta_ws(), cfg_.guide.w_dim}));
      superres_->forward(gt.image, gt.mask);
      theta_saved_ = true;
    }
    if (!beta_saved_) {
      residual_->synthesize(beta_.reshape({1, cfg_.beta_ws(), cfg_.residual.w_dim}));
      beta_saved_ = true;
    }
  }

  // d rel / d c: rel(297) = d0 + c·D (D: 64×297) -> dL/dc = D · g_rel, for all kept strands at once.
  // gc [k, K] = g_rel [k, 297] (points 1..99, row stride 300) * D^T, D [K, 297] (K = 64: checked at load)
  const int K = int(codec_.decode_basis().rows());
  std::vector<float> gc_rows(k * size_t(K));
  cpu::parallel_sgemm(false, true, int64_t(k), K, kSpatialSize, 1.f, grad_points + 3, kStrandSamples * 3,
                      codec_.decode_basis().data(), kSpatialSize, gc_rows.data(), K, false);

  nn::Tensor gtex = grad_texture.empty() ? nn::Tensor::zeros({1, kMaxCoeffs, R, R}) : grad_texture.clone();
  float* g = gtex.data();
  for (size_t j = 0; j < k; ++j) {  // serial scatter: several roots may share a texel
    const int32_t t = texels_[out_.kept[j]];
    for (int c = 0; c < K; ++c) g[c * RR + t] += gc_rows[j * size_t(K) + c];
  }
  nn::Tensor g_low({1, kGuideCoeffs, R, R}), g_high({1, kResidualCoeffs, R, R});
  std::memcpy(g_low.data(), g, sizeof(float) * kGuideCoeffs * RR);
  std::memcpy(g_high.data(), g + kGuideCoeffs * RR, sizeof(float) * kResidualCoeffs * RR);

  // d loss / d latents only: the networks' own parameter gradients are neither computed nor allocated.
  nn::NoParamGrads latents_only;
  nn::Tensor g_mask;
  nn::Tensor g_guide = superres_->backward(g_low, &g_mask);
  nn::Tensor g_theta = guide_->synthesize_backward(g_guide, g_mask);
  nn::Tensor g_beta = residual_->synthesize_backward(g_high, {});
  return {g_theta.reshape({cfg_.theta_ws(), cfg_.guide.w_dim}), g_beta.reshape({cfg_.beta_ws(), cfg_.residual.w_dim})};
}

}  // namespace perm::model
