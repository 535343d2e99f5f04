// The residual VAE (PERM_REFERENCE §4.5, §8 `res-tex`): encoder E + residual decoder D on the normalised
// residual channels 10..63; loss = 10·(L1 + L1 mask) + L_geo (K = 64, GT low + predicted residual) + 1e-4·KL.
// Ours, each defaulting to §8: coeff_l1_weight (the coefficients' 10), curvature_weight (L_geo's curvature term,
// 1), spectral_weight (our phase-free spectral term, 0) and kl_weight (the KL's 1e-4).
#include <cmath>

#include "perm/model/perm_networks.h"
#include "perm/image.h"
#include "perm/nn/loss.h"
#include "perm/nn/ops.h"
#include "trainer_detail.h"

namespace perm::train {

TrainResult train_vae(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& o) {
  detail::check_options("vae", o, pool, model);
  const model::PermConfig& cfg = model.config();
  model::ResidualDecoder& D = model::PermNetworks::residual(model);
  model::Encoder& E = model::PermNetworks::encoder(model);
  const int g = cfg.guide_resolution(), ws = cfg.beta_ws(), wd = cfg.residual.w_dim;
  const float s = detail::unit_scale(o, model.codec());
  const StrandCodec& codec = model.codec();

  std::vector<nn::NamedParameter> dp = D.parameters(), ep = E.parameters("encoder.");
  std::vector<nn::NamedBuffer> db = D.buffers(), eb = E.buffers("encoder.");
  std::vector<nn::NamedParameter> all = dp;
  all.insert(all.end(), ep.begin(), ep.end());
  nn::AdamOptions ao;
  ao.lr = o.lr;
  ao.beta1 = o.adam_beta1;
  ao.beta2 = 0.99f;
  nn::Adam adam(all, ao);

  detail::require_weight("train vae: curvature_weight", o.curvature_weight);
  detail::require_weight("train vae: coeff_l1_weight", o.coeff_l1_weight);
  detail::require_weight("train vae: spectral_weight", o.spectral_weight);
  detail::require_weight("train vae: kl_weight", o.kl_weight);
  GeoWeights geo_w;
  geo_w.cur = o.curvature_weight;
  geo_w.spec = o.spectral_weight;
  // "geo" is L_geo unweighted (§7.1), "cur" its curvature term, "spec" the spectral term (0 when its weight
  // is 0: not computed); "loss" has the weighted sum.
  detail::Run run("vae", o, {"loss", "l1", "l1_mask", "geo", "kl", "pos_mm", "cur", "spec"});
  Checkpoint ck;
  std::string file;
  uint64_t start = 0;
  if (run.find_checkpoint(ck, file)) {
    // D and E share one optimiser: its moments are saved under "VAE." by parameter, the weights per network.
    detail::load_state(ck, file, "VAE.", all, {}, &adam);
    detail::load_state(ck, file, "D.", {}, db, nullptr);
    detail::load_state(ck, file, "E.", {}, eb, nullptr);
    start = ck.step;
  } else {
    // Normalisation of the residual channels: the pool's per-channel statistics (§3.5) into D's buffers.
    const ChannelStats st = channel_stats(pool);
    for (int c = 0; c < kResidualCoeffs; ++c) {
      D.mean[c] = st.mean[kResidualBegin + c];
      D.std_dev[c] = st.std[kResidualBegin + c];
    }
  }
  run.begin(start);
  E.set_training(true);
  const int64_t RR = int64_t(cfg.texture_resolution()) * cfg.texture_resolution();
  for (uint64_t step = start + 1; step <= run.end(); ++step) {
    TextureBatch b = make_batch(pool, batch_indices(o.seed, step, size_t(o.batch), pool.size()), g);
    const int64_t B = b.residual.dim(0);
    nn::Rng rng = detail::step_rng(o.seed, step, 2);
    const auto texels = detail::sample_hair_texels(b, o.geo_strands, rng);
    nn::Tensor eps({B, wd});
    rng.fill_normal(eps);

    D.zero_grad();
    E.zero_grad();
    model::EncoderOutput enc = E.forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev), eps);
    model::TextureOutput out = D.synthesize(detail::broadcast_ws(enc.w, ws));

    // 10·L1 on normalised coefficients: pred_n = (pred - mean)/std.
    nn::Tensor pn(out.image.shape()), gn(out.image.shape());
    for (int64_t n = 0; n < B; ++n)
      for (int c = 0; c < kResidualCoeffs; ++c) {
        const float m = D.mean[c], inv = 1.f / D.std_dev[c];
        const int64_t o0 = (n * kResidualCoeffs + c) * RR;
        for (int64_t i = 0; i < RR; ++i) {
          pn[o0 + i] = (out.image[o0 + i] - m) * inv;
          gn[o0 + i] = (b.residual[o0 + i] - m) * inv;
        }
      }
    nn::Loss l1 = nn::l1_loss(pn, gn);
    nn::Loss l1m = nn::l1_loss(out.mask, b.mask);
    nn::Tensor gimg(out.image.shape());
    for (int64_t n = 0; n < B; ++n)
      for (int c = 0; c < kResidualCoeffs; ++c) {
        const float f = o.coeff_l1_weight / D.std_dev[c];
        const int64_t o0 = (n * kResidualCoeffs + c) * RR;
        for (int64_t i = 0; i < RR; ++i) gimg[o0 + i] = f * l1.grad[o0 + i];
      }
    nn::Tensor gmask = l1m.grad.clone().mul_(10.f);
    // L_geo on the full 64-channel strands: GT low + predicted residual vs GT.
    nn::Tensor full_pred = nn::concat_channels(b.low, out.image), full_gt = nn::concat_channels(b.low, b.residual);
    nn::Tensor gfull = nn::Tensor::zeros(full_pred.shape());
    detail::GeoTerm geo = detail::geo_term(codec, kMaxCoeffs, full_pred, full_gt, texels, s, 1.f, &gfull, geo_w);
    gimg.add_(nn::slice_channels(gfull, kResidualBegin, kMaxCoeffs));
    model::KlDivergence kl = model::kl_divergence(enc.mu, enc.logvar);

    nn::Tensor gw = detail::sum_ws(D.synthesize_backward(gimg, gmask));
    E.backward(gw, kl.grad_mu.clone().mul_(o.kl_weight), kl.grad_logvar.clone().mul_(o.kl_weight));
    adam.step();
    E.update_w_avg(enc.mu);

    const double total = double(o.coeff_l1_weight) * l1.value + 10.0 * l1m.value + geo.loss.total(geo_w) + double(o.kl_weight) * kl.value;
    if (!std::isfinite(total))
      throw std::runtime_error("train vae: the loss is not finite at step " + std::to_string(step) +
                               " (lower the learning rate)");
    run.record(step, {total, l1.value, l1m.value, geo.loss.total(), kl.value, 1e3 * geo.pos_error, geo.loss.cur,
                      geo.loss.spec},
               double((step - start) * o.batch));
    if (run.snapshot_due(step)) {
      std::vector<GeometryTexture> ts;
      nn::Tensor gt54 = b.residual, pr54 = out.image;
      for (int64_t n = 0; n < std::min<int64_t>(2, B); ++n) {
        ts.push_back(detail::to_texture(gt54, b.mask, int(n)));
        ts.push_back(detail::to_texture(pr54, b.mask, int(n)));
      }
      write_png(run.snapshot_path(step), texture_contact_sheet(ts, {0, 1, 2}, 96));
    }
    if (run.checkpoint_due(step)) {
      Checkpoint c;
      detail::save_state(c, "VAE.", all, {}, &adam);
      detail::save_state(c, "D.", {}, db, nullptr);
      detail::save_state(c, "E.", {}, eb, nullptr);
      run.write(step, std::move(c));
    }
  }
  E.set_training(false);
  model.invalidate();
  return run.finish();
}

}  // namespace perm::train
