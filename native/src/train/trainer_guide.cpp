// G, the guide StyleGAN2 (PERM_REFERENCE §4.2, §4.3, §8 `raw-tex`): non-saturating logistic GAN on (guide
// texture, mask), lazy R1 on the real inputs by a finite-difference estimate (no double backward), Adam
// (β1 0, β2 0.99), G EMA, mapping w_avg tracking.
#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <utility>
#include <vector>

#include "perm/model/perm_networks.h"
#include "perm/bvh.h"
#include "perm/codec.h"
#include "perm/head.h"
#include "perm/image.h"
#include "perm/nn/loss.h"
#include "trainer_detail.h"

namespace perm::train {

namespace {

std::vector<nn::Tensor> save_grads(const std::vector<nn::NamedParameter>& ps) {
  std::vector<nn::Tensor> g;
  for (const auto& p : ps) g.push_back(p.param->grad_buffer().clone());  // zeros when none yet
  return g;
}
void restore_grads(const std::vector<nn::NamedParameter>& ps, const std::vector<nn::Tensor>& g) {
  for (size_t i = 0; i < ps.size(); ++i) std::copy(g[i].begin(), g[i].end(), ps[i].param->grad.begin());
}

struct InputGrad {
  nn::Tensor texture, mask;
};
// ∇_x Σ_n D(x)_n (adds to D's parameter gradients).
InputGrad input_grad(model::GuideDiscriminator& D, const nn::Tensor& t, const nn::Tensor& m) {
  nn::Tensor logits = D.forward(t, m);
  auto [gt, gm] = D.backward(nn::Tensor::full(logits.shape(), 1.f));
  return {gt.clone(), gm.clone()};  // own storage: the next pass through D may reuse its buffers
}

double penalty_of(const InputGrad& v, float gt, float gm, int64_t n) {
  double a = 0, b = 0;
  for (int64_t i = 0; i < v.texture.numel(); ++i) a += double(v.texture[i]) * v.texture[i];
  for (int64_t i = 0; i < v.mask.numel(); ++i) b += double(v.mask[i]) * v.mask[i];
  return (0.5 * gt * a + 0.5 * gm * b) / double(n);
}

// Per-channel normalisation of the guide channels for D (training only): (x - mean_c) / std_c.
nn::Tensor normalise(const nn::Tensor& x, const std::vector<float>& mean, const std::vector<float>& inv_std) {
  nn::Tensor y(x.shape());
  const int64_t N = x.dim(0), C = x.dim(1), HW = x.dim(2) * x.dim(3);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t i = 0; i < HW; ++i) y[(n * C + c) * HW + i] = (x[(n * C + c) * HW + i] - mean[c]) * inv_std[c];
  return y;
}
void scale_channels(nn::Tensor& g, const std::vector<float>& inv_std) {
  const int64_t N = g.dim(0), C = g.dim(1), HW = g.dim(2) * g.dim(3);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t i = 0; i < HW; ++i) g[(n * C + c) * HW + i] *= inv_std[c];
}

}  // namespace

float d_blur_sigma(const GanOptions& gan, double kimg, int g) {
  if (!(gan.blur_sigma > 0) || !(gan.blur_kimg > 0) || kimg >= gan.blur_kimg) return 0.f;
  return float(gan.blur_sigma * (1.0 - kimg / gan.blur_kimg) * double(g) / 32.0);
}

void gaussian_blur(nn::Tensor& x, float sigma) {
  if (!(sigma > 0)) return;
  if (x.ndim() != 4) throw std::invalid_argument("gaussian_blur: expected [N, C, H, W]");
  const int64_t H = x.dim(2), W = x.dim(3), planes = x.dim(0) * x.dim(1);
  const int r = std::min<int>(int(std::ceil(3.f * sigma)), int(std::max(H, W)));
  std::vector<float> k(2 * r + 1);
  double sum = 0;
  for (int i = -r; i <= r; ++i) sum += k[i + r] = std::exp(-0.5f * float(i * i) / (sigma * sigma));
  for (float& v : k) v = float(v / sum);
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < planes; ++p) {
    float* a = x.data() + p * H * W;
    std::vector<float> tmp(size_t(H * W), 0.f);
    for (int64_t y = 0; y < H; ++y)  // rows
      for (int64_t c = 0; c < W; ++c) {
        float acc = 0;
        for (int i = -r; i <= r; ++i)
          if (c + i >= 0 && c + i < W) acc += k[i + r] * a[y * W + c + i];
        tmp[y * W + c] = acc;
      }
    for (int64_t y = 0; y < H; ++y)  // columns
      for (int64_t c = 0; c < W; ++c) {
        float acc = 0;
        for (int i = -r; i <= r; ++i)
          if (y + i >= 0 && y + i < H) acc += k[i + r] * tmp[(y + i) * W + c];
        a[y * W + c] = acc;
      }
  }
}

double r1_value(model::GuideDiscriminator& D, const nn::Tensor& texture, const nn::Tensor& mask, float gamma_texture,
                float gamma_mask) {
  const auto ps = D.parameters();
  const auto saved = save_grads(ps);
  const InputGrad v = input_grad(D, texture, mask);
  restore_grads(ps, saved);
  return penalty_of(v, gamma_texture, gamma_mask, texture.dim(0));
}

double r1_accumulate(model::GuideDiscriminator& D, const nn::Tensor& texture, const nn::Tensor& mask,
                     float gamma_texture, float gamma_mask, float weight, float rel_step) {
  const auto ps = D.parameters();
  const auto saved = save_grads(ps);
  const InputGrad v = input_grad(D, texture, mask);
  restore_grads(ps, saved);
  const int64_t N = texture.dim(0);
  const double r1 = penalty_of(v, gamma_texture, gamma_mask, N);
  // u = weight · (γ/N) · v per element (= weight · d R1 / d v): weight·∇_θ R1 = ∇_θ (u·∇_x f)
  // ≈ (∇_θ f(x + h u) − ∇_θ f(x − h u)) / (2h).
  const float ct = weight * gamma_texture / float(N), cm = weight * gamma_mask / float(N);
  double xx = 0, uu = 0;
  for (int64_t i = 0; i < texture.numel(); ++i) {
    xx += double(texture[i]) * texture[i];
    uu += double(ct * v.texture[i]) * (ct * v.texture[i]);
  }
  for (int64_t i = 0; i < mask.numel(); ++i) {
    xx += double(mask[i]) * mask[i];
    uu += double(cm * v.mask[i]) * (cm * v.mask[i]);
  }
  if (!(uu > 0) || !std::isfinite(uu)) return r1;
  // h·|u| = rel_step·|x| (|x| at least the RMS of unit-scale inputs).
  const double xn = std::max(std::sqrt(xx), std::sqrt(double(texture.numel() + mask.numel())) * 1e-3);
  const float h = float(rel_step * xn / std::sqrt(uu));
  for (int sign : {+1, -1}) {
    nn::Tensor t = texture.clone(), m = mask.clone();
    for (int64_t i = 0; i < t.numel(); ++i) t[i] += float(sign) * h * ct * v.texture[i];
    for (int64_t i = 0; i < m.numel(); ++i) m[i] += float(sign) * h * cm * v.mask[i];
    nn::Tensor logits = D.forward(t, m);
    D.backward(nn::Tensor::full(logits.shape(), float(sign) / (2.f * h)));
  }
  return r1;
}

double guide_penetration(const nn::Tensor& texture, const nn::Tensor& mask, const StrandCodec& gc,
                         const std::vector<float>& roots, const SdfGrid& sdf, float weight, float margin,
                         nn::Tensor& grad_texture) {
  if (texture.ndim() != 4 || texture.shape()[1] != kGuideCoeffs || mask.ndim() != 4 || mask.shape()[1] != 1 ||
      mask.shape()[0] != texture.shape()[0] || mask.shape()[2] != texture.shape()[2] ||
      mask.shape()[3] != texture.shape()[3] || grad_texture.shape() != texture.shape())
    throw std::invalid_argument("guide_penetration: expected texture [B,10,g,g], mask [B,1,g,g], grad like texture");
  const int64_t B = texture.shape()[0];
  const size_t n = size_t(texture.shape()[2] * texture.shape()[3]);
  if (roots.size() != 3 * n) throw std::invalid_argument("guide_penetration: roots are not #g^2*3 (call set_head)");
  if (gc.num_coeffs() < kGuideCoeffs) throw std::invalid_argument("guide_penetration: codec has < 10 coefficients");
  if (weight == 0) return 0;
  const RowMatrixXf& D = gc.decode_basis();  // K × 297: root-relative points 1..99
  constexpr double kInvL2 = 1.0 / (0.01 * 0.01);  // (1 cm)^-2
  const double norm = weight * kInvL2 / (double(B) * double(n) * double(kStrandSamples - 1));
  double L = 0;
  std::vector<float> pts(n * 3 * kStrandSamples);
  for (int64_t b = 0; b < B; ++b) {
    const float* t = texture.data() + b * kGuideCoeffs * int64_t(n);
    const float* m = mask.data() + b * int64_t(n);
    float* gt = grad_texture.data() + b * kGuideCoeffs * int64_t(n);
    gc.decode_planes_into(t, n, kGuideCoeffs, roots.data(), pts.data());
    for (size_t i = 0; i < n; ++i) {
      const float w = std::clamp(m[i], 0.f, 1.f);
      if (w <= 0) continue;
      float dc[kGuideCoeffs] = {};
      bool any = false;
      for (int q = 1; q < kStrandSamples; ++q) {
        float g3[3];
        const float d = sdf.sample(&pts[(i * kStrandSamples + q) * 3], g3);
        const float e = margin - d;
        if (e <= 0) continue;
        any = true;
        L += double(w) * e * e;
        // d(w e²)/dp = −2 w e ∇sdf; p = root + d0 + Σ_k c_k D_k.
        const float s = float(-2.0 * w * e * norm);
        for (int k = 0; k < kGuideCoeffs; ++k) {
          const float* Dk = D.row(k).data() + 3 * (q - 1);
          dc[k] += s * (g3[0] * Dk[0] + g3[1] * Dk[1] + g3[2] * Dk[2]);
        }
      }
      if (any)
        for (int k = 0; k < kGuideCoeffs; ++k) gt[k * n + i] += dc[k];
    }
  }
  return L * norm;
}

TrainResult train_guide(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& o,
                        const GanOptions& gan, const Head* head) {
  detail::check_options("guide", o, pool, model);
  if (o.batch > 4 && o.batch % 4 != 0)
    throw std::invalid_argument("train guide: batch " + std::to_string(o.batch) +
                                " must be <= 4 or a multiple of 4 (the minibatch-stddev group)");
  if (gan.r1_interval < 1) throw std::invalid_argument("train guide: r1_interval must be >= 1");
  if (!(gan.d_lr > 0)) throw std::invalid_argument("train guide: d_lr must be > 0");
  const model::PermConfig& cfg = model.config();
  const int g = cfg.guide_resolution();
  const float scale = float(g) / 32.f;
  const float gt = gan.r1_gamma >= 0 ? gan.r1_gamma : 5.f * scale * scale;
  const float gm = gan.r1_gamma_mask >= 0 ? gan.r1_gamma_mask : 1.f * scale * scale;

  model::GuideGenerator& G = model::PermNetworks::guide(model);
  model::GuideGenerator G_ema(cfg.guide);
  model::DiscriminatorConfig dcfg = discriminator_config(cfg);
  dcfg.mbstd_group = std::min(4, o.batch);
  model::GuideDiscriminator D(dcfg);
  {
    nn::Rng r = detail::step_rng(o.seed, 0, 99);
    D.init(r);
  }
  std::vector<nn::NamedParameter> gp = G.parameters(), ep = G_ema.parameters(), dp = D.parameters();
  std::vector<nn::NamedBuffer> gb = G.buffers(), eb = G_ema.buffers(), db = D.buffers();
  nn::AdamOptions ga;
  ga.lr = o.lr;
  ga.beta1 = 0.f;
  ga.beta2 = 0.99f;
  nn::Adam g_adam(gp, ga);
  const float ratio = float(gan.r1_interval) / float(gan.r1_interval + 1);  // lazy regularisation
  nn::AdamOptions da;
  da.lr = gan.d_lr * ratio;
  da.beta1 = 0.f;
  da.beta2 = std::pow(0.99f, ratio);
  nn::Adam d_adam(dp, da);
  nn::Ema ema(ep, gp, eb, gb);
  ema.copy_from_source();

  // D's input normalisation (pool statistics of the guide channels).
  const ChannelStats st = channel_stats(pool);
  std::vector<float> mean(st.mean.begin(), st.mean.begin() + kGuideCoeffs), inv(kGuideCoeffs);
  for (int c = 0; c < kGuideCoeffs; ++c) inv[c] = 1.f / st.std[c];

  if (!(gan.penetration_weight >= 0) || !(gan.penetration_margin >= 0))
    throw std::invalid_argument("train guide: penetration_weight and penetration_margin must be >= 0");
  const SdfGrid* sdf = nullptr;
  if (head && gan.penetration_weight > 0) {
    model.set_head(*head);
    sdf = &head->sdf_grid();
  }

  detail::Run run("guide", o, {"loss_g", "loss_d", "r1", "real", "fake", "pen"});
  Checkpoint ck;
  std::string file;
  uint64_t start = 0;
  if (run.find_checkpoint(ck, file)) {
    detail::load_state(ck, file, "G.", gp, gb, &g_adam);
    detail::load_state(ck, file, "G_ema.", ep, eb, nullptr);
    detail::load_state(ck, file, "D.", dp, db, &d_adam);
    start = ck.step;
  }
  const detail::GuideCache guides = detail::guide_cache(pool, g);
  run.begin(start);
  const int64_t B = o.batch, zd = cfg.guide.z_dim;
  double last_r1 = 0;
  if (!(gan.blur_sigma >= 0) || !(gan.blur_kimg >= 0))
    throw std::invalid_argument("train guide: blur_sigma and blur_kimg must be >= 0");
  for (uint64_t step = start + 1; step <= run.end(); ++step) {
    const float sigma = d_blur_sigma(gan, double((step - 1) * B) / 1000.0, g);
    // D's view of a texture: normalised channels and the mask, blurred (the blur is linear and self-adjoint).
    auto d_view = [&](const model::TextureOutput& t) {
      std::pair<nn::Tensor, nn::Tensor> v{normalise(t.image, mean, inv), t.mask.clone()};
      gaussian_blur(v.first, sigma);
      gaussian_blur(v.second, sigma);
      return v;
    };
    TextureBatch b = detail::guide_batch(guides, batch_indices(o.seed, step, size_t(B), pool.size()));
    nn::Rng rng = detail::step_rng(o.seed, step, 3);
    nn::Tensor zg({B, zd}), zf({B, zd});
    rng.fill_normal(zg);
    rng.fill_normal(zf);

    // G: softplus(-D(G(z))); during D's warm-up only its value (G, the EMA and w_avg stay).
    const bool g_learns = step > gan.d_warmup_steps;
    G.zero_grad();
    model::TextureOutput fake = G.synthesize(G.map(zg));
    if (g_learns) G.mapping.update_w_avg(gan.w_avg_beta);
    auto [fv_t, fv_m] = d_view(fake);
    nn::Tensor lf = D.forward(fv_t, fv_m);
    nn::Loss lg = nn::softplus_loss(lf, -1.f);
    double pen = 0;
    if (g_learns) {
      auto [gtex_d, gmask_d] = D.backward(lg.grad);
      nn::Tensor gtex = gtex_d.clone(), gmask = gmask_d.clone();
      gaussian_blur(gtex, sigma);
      gaussian_blur(gmask, sigma);
      scale_channels(gtex, inv);
      if (sdf)
        pen = guide_penetration(fake.image, fake.mask, model.guide_codec(), model.guide_roots(), *sdf,
                                gan.penetration_weight, gan.penetration_margin, gtex);
      G.map_backward(G.synthesize_backward(gtex, gmask));
      g_adam.step();
      ema.update(double(step * B), int(B), gan.ema_kimg, gan.ema_rampup);
    }

    // D: softplus(D(fake)) + softplus(-D(real)).
    D.zero_grad();
    model::TextureOutput f2 = G.synthesize(G.map(zf));
    auto [f2_t, f2_m] = d_view(f2);
    nn::Tensor lfake = D.forward(f2_t, f2_m);
    nn::Loss ldf = nn::softplus_loss(lfake, 1.f);
    D.backward(ldf.grad);
    nn::Tensor real = normalise(b.guide, mean, inv), real_mask = b.guide_mask.clone();
    gaussian_blur(real, sigma);
    gaussian_blur(real_mask, sigma);
    nn::Tensor lreal = D.forward(real, real_mask);
    nn::Loss ldr = nn::softplus_loss(lreal, -1.f);
    D.backward(ldr.grad);
    d_adam.step();
    // Lazy R1 every r1_interval steps, weighted by the interval.
    if (step % uint64_t(gan.r1_interval) == 0) {
      D.zero_grad();
      // R1 at D's actual (blurred) real inputs.
      last_r1 = r1_accumulate(D, real, real_mask, gt, gm, float(gan.r1_interval), gan.r1_step);
      d_adam.step();
    }
    const double loss_d = ldf.value + ldr.value;
    if (!std::isfinite(lg.value) || !std::isfinite(loss_d))
      throw std::runtime_error("train guide: the loss is not finite at step " + std::to_string(step) +
                               " (lower the learning rates)");
    run.record(step, {lg.value, loss_d, last_r1, lreal.sum() / double(B), lfake.sum() / double(B), pen},
               double((step - start) * B));
    if (run.snapshot_due(step)) {
      nn::Rng zr(o.seed + 12345);
      nn::Tensor z({4, zd});
      zr.fill_normal(z);
      model::TextureOutput smp = G_ema.synthesize(G_ema.map(z));
      std::vector<GeometryTexture> ts;
      for (int n = 0; n < 2 && n < B; ++n) ts.push_back(detail::to_texture(b.guide, b.guide_mask, n));
      for (int n = 0; n < 4; ++n) ts.push_back(detail::to_texture(smp.image, smp.mask, n));
      write_png(run.snapshot_path(step), texture_contact_sheet(ts, {0, 1, 2}, 64));
    }
    if (run.checkpoint_due(step)) {
      Checkpoint c;
      detail::save_state(c, "G.", gp, gb, &g_adam);
      detail::save_state(c, "G_ema.", ep, eb, nullptr);
      detail::save_state(c, "D.", dp, db, &d_adam);
      run.write(step, std::move(c));
    }
  }
  // The model file gets the EMA generator.
  for (size_t i = 0; i < gp.size(); ++i) std::copy(ep[i].param->value.begin(), ep[i].param->value.end(), gp[i].param->value.begin());
  for (size_t i = 0; i < gb.size(); ++i) std::copy(eb[i].buffer->begin(), eb[i].buffer->end(), gb[i].buffer->begin());
  model.invalidate();
  return run.finish();
}

uint64_t load_guide_checkpoint(model::PermModel& model, const std::string& checkpoint) {
  model::GuideGenerator& G = model::PermNetworks::guide(model);
  const Checkpoint ck = read_checkpoint(checkpoint);
  detail::load_state(ck, checkpoint, "G_ema.", G.parameters(), G.buffers(), nullptr);
  model.invalidate();
  return ck.step;
}

}  // namespace perm::train
