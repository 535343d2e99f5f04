// The θ prior (PermModel::set_theta_prior): a Gaussian in G's W+, W or Z space fitted to inversions of
// training styles. Each inversion optimises θ (or z through the mapping) so that G's guide texture and mask
// match a style's ground-truth guides (the batch layout the GAN trains on); G's weights stay as they are.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "perm/model/perm_networks.h"
#include "perm/nn/optim.h"
#include "perm/nn/tensor.h"
#include "perm/train/trainers.h"
#include "trainer_detail.h"

namespace perm::train {

ThetaStartCandidates theta_start_candidates(model::PermModel& model, int count) {
  if (count < 0) throw std::invalid_argument("theta start candidates: count must be >= 0");
  const int zd = model.config().guide.z_dim;
  ThetaStartCandidates out;
  out.z = nn::Tensor({count, zd});
  for (int c = 0; c < count; ++c) {
    nn::Rng rng(0x73746172ull + uint64_t(c));
    nn::Tensor zc({zd});
    rng.fill_normal(zc);
    std::copy(zc.data(), zc.data() + zd, out.z.data() + int64_t(c) * zd);
  }
  out.ws = count > 0 ? model::PermNetworks::guide(model).map(out.z) : nn::Tensor({0, model.config().theta_ws(), model.config().guide.w_dim});
  return out;
}

ThetaPriorFit fit_theta_prior(model::PermModel& model, const TrainingPool& pool, const ThetaPriorOptions& o,
                              const Head* head) {
  if (pool.size() == 0) throw std::invalid_argument("theta prior: the pool is empty");
  if (o.styles < 2) throw std::invalid_argument("theta prior: needs at least 2 styles (got " + std::to_string(o.styles) + ")");
  if (o.steps < 1) throw std::invalid_argument("theta prior: steps must be >= 1");
  if (o.batch < 1) throw std::invalid_argument("theta prior: batch must be >= 1");
  if (o.starts < 1 || o.starts > kMaxThetaStarts)
    throw std::invalid_argument("theta prior: starts must be in [1, " + std::to_string(kMaxThetaStarts) + "] (got " + std::to_string(o.starts) + ")");
  if (!(o.lr > 0 && std::isfinite(o.lr))) throw std::invalid_argument("theta prior: lr must be a finite number > 0");
  if (!(o.kernel_bandwidth >= 0 && std::isfinite(o.kernel_bandwidth)))
    throw std::invalid_argument("theta prior: the kernel bandwidth must be a finite number >= 0");
  detail::require_weight("theta prior: mask_weight", o.mask_weight);
  detail::require_weight("theta prior: penetration_weight", o.penetration_weight);
  detail::require_weight("theta prior: penetration_margin", o.penetration_margin);
  const SdfGrid* sdf = nullptr;
  if (head && o.penetration_weight > 0) {
    model.set_head(*head);
    sdf = &head->sdf_grid();
  }
  const model::PermConfig& cfg = model.config();
  const int g = cfg.guide_resolution(), nws = cfg.theta_ws(), wd = cfg.guide.w_dim;
  const bool in_z = o.space == ThetaPriorSpace::Z;
  // Optimised per style: one w repeated (W), all of W+, or z through the mapping (Z).
  const int pws = o.space == ThetaPriorSpace::WPlus ? nws : 1;
  const int width = in_z ? cfg.guide.z_dim : wd;
  const int64_t D = int64_t(pws) * width;
  const size_t n = std::min(o.styles, pool.size());
  if (n < 2) throw std::invalid_argument("theta prior: needs at least 2 styles; the pool has " + std::to_string(pool.size()));
  model::GuideGenerator& G = model::PermNetworks::guide(model);

  // Per-channel scale of the guide coefficients, so every channel counts alike in the L1 (as D sees them).
  const ChannelStats st = channel_stats(pool);
  std::vector<float> inv(kGuideCoeffs);
  for (int c = 0; c < kGuideCoeffs; ++c) inv[size_t(c)] = st.std[size_t(c)] > 0 ? 1.f / st.std[size_t(c)] : 1.f;
  const nn::Tensor avg = model.theta_avg();  // [nws, wd]

  const int64_t plane = int64_t(g) * g;
  // The inversion loss of style k of batch b for one G output (image: its [10, g, g] plane, mask: its [g, g]):
  // mean L1 of the normalised guide coefficients over the style's hair texels + mask_weight · mean mask L1.
  auto style_loss = [&](const TextureBatch& b, const std::vector<int32_t>& texels, int64_t k, const float* image,
                        const float* mask) {
    double l1 = 0, lm = 0;
    for (int c = 0; c < kGuideCoeffs; ++c)
      for (int32_t t : texels) l1 += inv[size_t(c)] * std::abs(image[c * plane + t] - b.guide.data()[(k * kGuideCoeffs + c) * plane + t]);
    for (int64_t t = 0; t < plane; ++t) lm += std::abs(mask[t] - b.guide_mask.data()[k * plane + t]);
    return l1 / std::max(1.0, double(texels.size()) * kGuideCoeffs) + o.mask_weight * lm / double(plane);
  };

  // The shared candidate starts (ThetaPriorOptions::starts): mapping draws from a fixed seed, their parameters
  // in the optimised space ([S, D]) and G's outputs for them, computed once.
  const int S = o.starts - 1;
  std::vector<float> cand_param(size_t(S) * size_t(D)), cand_image, cand_mask;
  if (S > 0) {
    const ThetaStartCandidates cand = theta_start_candidates(model, S);
    for (int c = 0; c < S; ++c) {
      const float* src = in_z ? cand.z.data() + int64_t(c) * width : cand.ws.data() + int64_t(c) * nws * wd;
      std::copy(src, src + D, cand_param.data() + size_t(c) * size_t(D));  // W: layer 0's w (all alike)
    }
    for (int c0 = 0; c0 < S; c0 += o.batch) {
      const int cb = std::min(o.batch, S - c0);
      nn::Tensor wp({cb, nws, wd});
      std::copy(cand.ws.data() + int64_t(c0) * nws * wd, cand.ws.data() + int64_t(c0 + cb) * nws * wd, wp.data());
      const model::TextureOutput out = G.synthesize(wp);
      cand_image.insert(cand_image.end(), out.image.data(), out.image.data() + out.image.numel());
      cand_mask.insert(cand_mask.end(), out.mask.data(), out.mask.data() + out.mask.numel());
    }
  }

  Eigen::MatrixXd theta(Eigen::Index(n), D);
  double err_start = 0, err_end = 0, texels_total = 0, pen_sum = 0, pen_batches = 0;
  double loss_default = 0, loss_chosen = 0;
  size_t other_starts = 0;
  for (size_t s = 0; s < n; s += size_t(o.batch)) {
    std::vector<size_t> idx;
    for (size_t i = s; i < std::min(n, s + size_t(o.batch)); ++i) idx.push_back(i * pool.size() / n);
    const TextureBatch b = make_batch(pool, idx, g);
    const int64_t B = int64_t(idx.size());
    // Each style's hair texels (guide mask >= 0.5), for the loss and the guide error.
    std::vector<std::vector<int32_t>> texels(static_cast<size_t>(B));
    double hair_texels = 0;
    for (int64_t k = 0; k < B; ++k)
      for (int32_t t = 0; t < g * g; ++t)
        if (b.guide_mask.data()[k * g * g + t] > 0.5f) texels[size_t(k)].push_back(t), ++hair_texels;
    // Σ over the batch's hair texels of the guide-strand position error (codec units) of G(θ).
    auto guide_error = [&](const model::TextureOutput& out) {
      return hair_texels * detail::geo_term(model.guide_codec(), kGuideCoeffs, out.image, b.guide, texels, 1.f, 0.f,
                                            nullptr)
                               .pos_error;
    };
    nn::Parameter ws({B, pws, width});
    if (in_z) {
      // z starts at a fixed N(0, I) draw per style (z = 0 is the mapping's singular point: it normalises z).
      for (int64_t k = 0; k < B; ++k) {
        nn::Rng rng(0x7a696e76ull + s + size_t(k));
        nn::Tensor z({width});
        rng.fill_normal(z);
        std::copy(z.data(), z.data() + width, ws.value.data() + k * width);
      }
    } else {
      for (int64_t k = 0; k < B; ++k) std::copy(avg.data(), avg.data() + D, ws.value.data() + k * D);
    }
    // W+ input of G: ws itself, its one w repeated over the nws layers, or mapping(z).
    auto wplus = [&] {
      if (in_z) return G.map(ws.value.reshape({B, width}));
      if (pws == nws) return ws.value.clone();
      return detail::broadcast_ws(ws.value.reshape({B, wd}), nws);
    };
    if (S > 0) {
      // Each style starts at the lowest-loss candidate: its default start or one of the shared draws.
      const model::TextureOutput out0 = G.synthesize(wplus());
      for (int64_t k = 0; k < B; ++k) {
        const auto& tx = texels[size_t(k)];
        const double l0 = style_loss(b, tx, k, out0.image.data() + k * kGuideCoeffs * plane, out0.mask.data() + k * plane);
        double best = l0;
        int pick = -1;
        for (int c = 0; c < S; ++c) {
          const double l = style_loss(b, tx, k, cand_image.data() + int64_t(c) * kGuideCoeffs * plane,
                                      cand_mask.data() + int64_t(c) * plane);
          if (l < best) best = l, pick = c;
        }
        loss_default += l0, loss_chosen += best;
        if (pick >= 0) {
          std::copy(cand_param.data() + size_t(pick) * size_t(D), cand_param.data() + size_t(pick + 1) * size_t(D),
                    ws.value.data() + k * D);
          ++other_starts;
        }
      }
    }
    nn::AdamOptions ao;
    ao.lr = o.lr;
    ao.beta1 = 0.9f;
    ao.beta2 = 0.999f;
    nn::Adam adam(std::vector<nn::Parameter*>{&ws}, ao);
    for (int step = 0; step <= o.steps; ++step) {
      model::TextureOutput out = G.synthesize(wplus());
      if (step == 0 || step == o.steps) (step == 0 ? err_start : err_end) += guide_error(out);
      if (step == 0) texels_total += hair_texels;
      if (step == o.steps) break;
      // L1 of the normalised coefficients over the style's hair texels + mask_weight · L1 of the mask.
      nn::Tensor gi(out.image.shape()), gm(out.mask.shape());
      for (int64_t k = 0; k < B; ++k) {
        const float wt = float(1.0 / std::max(1.0, double(texels[size_t(k)].size()) * kGuideCoeffs));
        for (int c = 0; c < kGuideCoeffs; ++c)
          for (int64_t t = 0; t < plane; ++t) {
            const int64_t i = (k * kGuideCoeffs + c) * plane + t;
            const float d = out.image.data()[i] - b.guide.data()[i];
            gi.data()[i] = b.guide_mask.data()[k * plane + t] > 0.5f ? wt * inv[size_t(c)] * float((d > 0) - (d < 0)) : 0.f;
          }
        for (int64_t t = 0; t < plane; ++t) {
          const float d = out.mask.data()[k * plane + t] - b.guide_mask.data()[k * plane + t];
          gm.data()[k * plane + t] = o.mask_weight / float(plane) * float((d > 0) - (d < 0));
        }
      }
      if (sdf) {
        const double pen = guide_penetration(out.image, out.mask, model.guide_codec(), model.guide_roots(), *sdf,
                                             o.penetration_weight, o.penetration_margin, gi);
        if (step == o.steps - 1) pen_sum += pen, ++pen_batches;
      }
      ws.zero_grad();
      nn::NoParamGrads latents_only;  // d loss / d ws only: G is not trained here
      nn::Tensor gw = G.synthesize_backward(gi, gm);
      if (in_z) {
        const nn::Tensor gz = G.map_backward(gw);
        std::copy(gz.data(), gz.data() + gz.numel(), ws.grad.data());
      } else if (pws == nws) {
        std::copy(gw.data(), gw.data() + gw.numel(), ws.grad.data());
      } else {
        const nn::Tensor g1 = detail::sum_ws(gw);  // [B, wd]: the one w's gradient
        std::copy(g1.data(), g1.data() + g1.numel(), ws.grad.data());
      }
      adam.step();
    }
    for (int64_t k = 0; k < B; ++k)
      for (int64_t j = 0; j < D; ++j) theta(Eigen::Index(s + size_t(k)), Eigen::Index(j)) = ws.value.data()[k * D + j];
  }
  // The inversion computed no parameter gradient (NoParamGrads); any G held from before are cleared as they
  // used to be, and none is allocated.
  for (auto& p : G.parameters())
    if (p.param->has_grad()) p.param->zero_grad();

  ThetaPriorFit fit;
  fit.styles = n;
  fit.guide_error_start = err_start / std::max(1.0, texels_total);
  fit.guide_error = err_end / std::max(1.0, texels_total);
  fit.penetration = pen_batches > 0 ? pen_sum / pen_batches : 0.0;
  fit.start_loss_default = S > 0 ? loss_default / double(n) : 0.0;
  fit.start_loss = S > 0 ? loss_chosen / double(n) : 0.0;
  fit.other_starts = other_starts;
  const Eigen::RowVectorXd mean = theta.colwise().mean();
  const Eigen::MatrixXd xc = theta.rowwise() - mean;
  // Principal axes from the n x n Gram matrix (n << D): Cov = Xcᵀ Xc / (n-1); for Gram eigenpair (σ², u),
  // √λ · v = Xcᵀ u / √(n-1). At most n - 1 axes (and z_dim, the draws sample_theta has), λ > 1e-9 λ_max.
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(xc * xc.transpose());
  if (es.info() != Eigen::Success) throw std::runtime_error("theta prior: the eigen decomposition failed");
  const double scale = 1.0 / std::sqrt(double(n - 1));
  const double top = std::max(0.0, es.eigenvalues()[Eigen::Index(n) - 1]);
  fit.mean.assign(mean.data(), mean.data() + D);
  fit.inversions.resize(size_t(n) * size_t(D));
  for (size_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < D; ++j) fit.inversions[i * size_t(D) + size_t(j)] = float(theta(Eigen::Index(i), Eigen::Index(j)));
  for (Eigen::Index c = Eigen::Index(n) - 1; c >= 0; --c) {
    const double sigma2 = es.eigenvalues()[c];
    if (!(sigma2 > 1e-9 * top) || int(fit.variances.size()) >= std::min<int>(int(n) - 1, cfg.guide.z_dim)) break;
    fit.variances.push_back(sigma2 * scale * scale);
    const Eigen::VectorXd axis = xc.transpose() * es.eigenvectors().col(c) * scale;
    for (int64_t j = 0; j < D; ++j) fit.axes.push_back(float(axis[Eigen::Index(j)]));
  }
  fit.in_z = in_z;
  if (fit.variances.empty()) throw std::invalid_argument("theta prior: the inverted styles are all the same");
  fit.total_variance = 0;
  for (double v : fit.variances) fit.total_variance += v;
  return fit;
}

std::string refit_theta_prior(model::PermModel& model, const TrainingPool& pool, const ThetaPriorOptions& options,
                              const Head* head) {
  const ThetaPriorFit fit = fit_theta_prior(model, pool, options, head);
  const bool kernel = options.kernel_bandwidth > 0;
  model.priors().set_theta_prior(fit.mean, fit.axes, options.space == ThetaPriorSpace::Z,
                        kernel ? fit.inversions : std::vector<float>{}, kernel ? options.kernel_bandwidth : 1.f);
  const size_t k90 = detail::components_for_share(fit.variances, fit.total_variance, 0.9);
  return nlohmann::json{{"styles", fit.styles},
                        {"steps", options.steps},
                        {"lr", options.lr},
                        {"starts", options.starts},
                        {"styles_at_other_starts", fit.other_starts},
                        {"space", options.space == ThetaPriorSpace::Z ? "z" : options.space == ThetaPriorSpace::W ? "w" : "w+"},
                        {"axes", fit.variances.size()},
                        {"total_variance", fit.total_variance},
                        {"components_for_90_percent", k90},
                        {"guide_error_start", fit.guide_error_start},
                        {"guide_error", fit.guide_error},
                        {"penetration_weight", head ? options.penetration_weight : 0.f},
                        {"penetration", fit.penetration},
                        {"kernel_bandwidth", kernel ? options.kernel_bandwidth : 0.f}}
      .dump();
}

void validate_theta_sampling(const ThetaSampling& s) {
  const ThetaPriorOptions& p = s.prior;
  auto bad = [](const std::string& what) { throw std::invalid_argument("theta sampling: " + what); };
  if (p.styles == 1) bad("a theta prior needs >= 2 styles (0: none)");
  if (p.styles > 0) {
    if (p.steps < 1) bad("theta prior steps must be >= 1");
    if (p.batch < 1) bad("theta prior batch must be >= 1");
    if (p.starts < 1 || p.starts > kMaxThetaStarts) bad("theta prior starts must be in [1, " + std::to_string(kMaxThetaStarts) + "]");
    if (!(p.lr > 0 && std::isfinite(p.lr))) bad("theta prior lr must be a finite number > 0");
    if (!(p.penetration_weight >= 0 && std::isfinite(p.penetration_weight)))
      bad("theta prior penetration weight must be a finite number >= 0");
    if (!(p.kernel_bandwidth >= 0 && std::isfinite(p.kernel_bandwidth)))
      bad("theta prior bandwidth must be a finite number >= 0");
  }
  if (s.reject) s.rejection.validate();
}

std::string apply_theta_sampling(model::PermModel& model, const TrainingPool& pool, const ThetaSampling& s,
                                 const Head& head) {
  validate_theta_sampling(s);
  nlohmann::json out{{"theta_prior", nullptr}, {"theta_rejection", nullptr}};
  if (s.prior.styles > 0)
    out["theta_prior"] = nlohmann::json::parse(refit_theta_prior(model, pool, s.prior, &head));
  else
    model.priors().set_theta_prior({}, {});
  if (s.reject) model.priors().set_theta_rejection(&s.rejection);
  if (model.priors().has_theta_rejection())  // the new rule, or the one the model had
    out["theta_rejection"] = nlohmann::json::parse(theta_rejection_record(model.priors().theta_rejection()));
  return out.dump();
}

std::string theta_rejection_record(const model::ThetaRejection& r) {
  return nlohmann::json{{"max_share", r.max_share}, {"margin", r.margin}, {"max_tries", r.max_tries},
                        {"centre_tries", r.centre_tries}, {"shrink", r.shrink}}
      .dump();
}

}  // namespace perm::train
