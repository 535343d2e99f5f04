// F, the U-Net upsampler, supervised (PERM_REFERENCE §8 `super-res`): GT guide texture + GT mask in, GT
// low-rank texture out; loss = L1 + L_geo (K = 10) + 0.1·mean(δ²), all in centimetres.
#include <cmath>

#include "perm/model/perm_networks.h"
#include "perm/image.h"
#include "perm/nn/loss.h"
#include "perm/nn/ops.h"
#include "trainer_detail.h"

namespace perm::train {

TrainResult train_superres(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& o) {
  detail::check_options("superres", o, pool, model);
  const model::PermConfig& cfg = model.config();
  model::Upsampler& F = model::PermNetworks::superres(model);
  const int g = cfg.guide_resolution();
  const float s = detail::unit_scale(o, model.codec());
  const StrandCodec& codec = model.guide_codec();

  std::vector<nn::NamedParameter> params = F.parameters();
  std::vector<nn::NamedBuffer> buffers = F.buffers();
  nn::AdamOptions ao;
  ao.lr = o.lr;
  ao.beta1 = o.adam_beta1;
  ao.beta2 = 0.99f;
  nn::Adam adam(params, ao);

  detail::Run run("superres", o, {"loss", "l1", "geo", "reg", "pos_mm"});
  Checkpoint ck;
  std::string file;
  uint64_t start = 0;
  if (run.find_checkpoint(ck, file)) {
    detail::load_state(ck, file, "F.", params, buffers, &adam);
    start = ck.step;
  }
  run.begin(start);
  F.set_training(true);
  for (uint64_t step = start + 1; step <= run.end(); ++step) {
    TextureBatch b = make_batch(pool, batch_indices(o.seed, step, size_t(o.batch), pool.size()), g);
    nn::Rng rng = detail::step_rng(o.seed, step, 2);
    const auto texels = detail::sample_hair_texels(b, o.geo_strands, rng);

    F.zero_grad();
    nn::Tensor pred = F.forward(b.guide, b.guide_mask);
    // L1 in centimetres: s·mean|pred - gt|, gradient s·sign/numel.
    nn::Loss l1 = nn::l1_loss(pred, b.low);
    nn::Tensor gy = l1.grad.clone().mul_(s);
    detail::GeoTerm geo = detail::geo_term(codec, kGuideCoeffs, pred, b.low, texels, s, 1.f, &gy);
    // 0.1·mean((s δ)²) on the correction channels: gradient 0.2 s² δ / numel.
    const nn::Tensor& delta = F.image_reg();
    double reg = 0;
    nn::Tensor gdelta = gy.clone();
    const float cr = 0.2f * s * s / float(delta.numel());
    for (int64_t i = 0; i < delta.numel(); ++i) {
      reg += double(delta[i]) * delta[i];
      gdelta[i] += cr * delta[i];
    }
    reg = 0.1 * s * s * reg / double(delta.numel());
    // Backward by hand (Upsampler::backward would feed the same gradient to weights and correction):
    // blend -> weight gradient; correction gets gy + the regulariser's gradient.
    auto gw = model::knn_blend_backward(gy, b.guide, F.image_weight(), F.knn_index()).second;
    F.backbone.backward(nn::concat_channels(gw, gdelta));
    adam.step();

    const double total = s * l1.value + geo.loss.total() + reg;
    if (!std::isfinite(total))
      throw std::runtime_error("train superres: the loss is not finite at step " + std::to_string(step) +
                               " (lower the learning rate)");
    run.record(step, {total, s * l1.value, geo.loss.total(), reg, 1e3 * geo.pos_error}, double((step - start) * o.batch));
    if (run.snapshot_due(step)) {
      std::vector<GeometryTexture> ts;
      for (int64_t n = 0; n < std::min<int64_t>(2, pred.dim(0)); ++n) {
        ts.push_back(detail::to_texture(b.low, b.mask, int(n)));
        ts.push_back(detail::to_texture(pred, b.mask, int(n)));
      }
      write_png(run.snapshot_path(step), texture_contact_sheet(ts, {0, 1, 2}, 96));
    }
    if (run.checkpoint_due(step)) {
      Checkpoint out;
      detail::save_state(out, "F.", params, buffers, &adam);
      run.write(step, std::move(out));
    }
  }
  F.set_training(false);
  model.invalidate();
  return run.finish();
}

}  // namespace perm::train
