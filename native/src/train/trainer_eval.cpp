// Held-out errors of F and the VAE (position error in codec units, L_geo on centimetre strands).
#include "perm/model/perm_networks.h"
#include "perm/nn/ops.h"
#include "trainer_detail.h"

namespace perm::train {

namespace {

std::vector<std::vector<int32_t>> all_hair_texels(const TextureBatch& b) {
  std::vector<std::vector<int32_t>> out(b.items.size());
  for (size_t n = 0; n < b.items.size(); ++n)
    for (size_t i = 0; i < b.items[n].mask.size(); ++i)
      if (b.items[n].mask[i]) out[n].push_back(int32_t(i));
  return out;
}

void accumulate(HeldOutError& e, const detail::GeoTerm& g, size_t strands) {
  const double w = double(strands), tot = double(e.strands) + w;
  if (tot == 0) return;
  e.position_error = (e.position_error * double(e.strands) + g.pos_error * w) / tot;
  e.loss.pos = (e.loss.pos * double(e.strands) + g.loss.pos * w) / tot;
  e.loss.rot = (e.loss.rot * double(e.strands) + g.loss.rot * w) / tot;
  e.loss.cur = (e.loss.cur * double(e.strands) + g.loss.cur * w) / tot;
  e.strands += strands;
  ++e.items;
}

}  // namespace

HeldOutError eval_superres(model::PermModel& model, const TrainingPool& pool) {
  HeldOutError e;
  TrainerOptions o;
  const float s = detail::unit_scale(o, model.codec());
  model::PermNetworks::superres(model).set_training(false);
  for (size_t i = 0; i < pool.size(); ++i) {
    TextureBatch b = make_batch(pool, {i}, model.config().guide_resolution());
    const auto texels = all_hair_texels(b);
    nn::Tensor pred = model::PermNetworks::superres(model).forward(b.guide, b.guide_mask);
    accumulate(e, detail::geo_term(model.guide_codec(), kGuideCoeffs, pred, b.low, texels, s, 1.f, nullptr),
               texels[0].size());
  }
  model.invalidate();
  return e;
}

HeldOutError eval_vae(model::PermModel& model, const TrainingPool& pool) {
  HeldOutError e;
  TrainerOptions o;
  const float s = detail::unit_scale(o, model.codec());
  model::ResidualDecoder& D = model::PermNetworks::residual(model);
  model::Encoder& E = model::PermNetworks::encoder(model);
  E.set_training(false);
  for (size_t i = 0; i < pool.size(); ++i) {
    TextureBatch b = make_batch(pool, {i}, model.config().guide_resolution());
    const auto texels = all_hair_texels(b);
    model::EncoderOutput enc = E.forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    model::TextureOutput out = D.synthesize(detail::broadcast_ws(enc.mu, model.config().beta_ws()));
    nn::Tensor pred = nn::concat_channels(b.low, out.image), gt = nn::concat_channels(b.low, b.residual);
    accumulate(e, detail::geo_term(model.codec(), kMaxCoeffs, pred, gt, texels, s, 1.f, nullptr), texels[0].size());
  }
  model.invalidate();
  return e;
}

}  // namespace perm::train
