// PermModel's model file (perm/model/perm.h): construction of the networks, random init, save and load with
// every tensor validated before anything changes.
#include <cmath>
#include <cstring>
#include <exception>
#include <set>
#include <stdexcept>

#include "perm/model/encoder.h"
#include "perm/model/perm.h"
#include "perm/model/stylegan.h"
#include "perm/model/unet.h"
#include "perm/model/weights.h"
#include "perm/safetensors.h"

namespace perm::model {
namespace {

std::vector<int64_t> codec_shape(int k) { return {k, kFreqBins, kFeatureCols}; }

void add_codec(TensorFile& f, const std::string& prefix, const StrandCodec& c) {
  f.tensors[prefix + "strand_codec.mean_shape"] = perm::Tensor::from<float>(c.mean_shape(), {1, kFreqBins, kFeatureCols});
  f.tensors[prefix + "strand_codec.blend_shapes"] = perm::Tensor::from<float>(c.blend_shapes(), codec_shape(c.num_coeffs()));
}

StrandCodec read_codec(const TensorFile& f, const std::string& prefix, int k) {
  const auto& m = f.expect(prefix + "strand_codec.mean_shape", DType::F32, {1, kFreqBins, kFeatureCols});
  const auto& b = f.expect(prefix + "strand_codec.blend_shapes", DType::F32, codec_shape(k));
  try {
    return StrandCodec(m.as<float>(), b.as<float>(), {}, CodecInfo{}, 1e-3);
  } catch (const std::exception& e) {
    throw std::invalid_argument(f.source + ": " + prefix + "strand_codec: " + e.what());
  }
}

}  // namespace

// A lower bound of the parameter count of a configuration (3x3 conv weights and the encoder FC only), cheap
// to evaluate without building anything.
double min_parameter_count(const PermConfig& c) {
  auto synth = [](const StyleGanConfig& s) {
    double n = 0;
    for (int r = 4; r <= s.img_resolution; r *= 2) {
      const double co = s.channels_at(r);
      n += co * co * 9;
      if (r > 4) n += double(s.channels_at(r / 2)) * co * 9;
      n += double(s.w_dim) * co * 2;  // the style affines of the block's convolutions (and its toRGB)
    }
    // The mapping network: z_dim -> w_dim, then w_dim -> w_dim (a z_dim = w_dim = 65 536 config asked for
    // 17 GB here and was killed for memory before this term).
    if (s.mapping_layers > 0)
      n += double(s.z_dim) * s.w_dim + double(s.mapping_layers - 1) * s.w_dim * s.w_dim;
    return n;
  };
  const double b = c.superres.base_channels;
  auto dc = [](double in, double mid, double out) { return 9 * (in * mid + mid * out); };
  double unet = dc(11, b, b) + dc(b, 2 * b, 2 * b) + dc(2 * b, 4 * b, 4 * b) + dc(4 * b, 8 * b, 8 * b) +
                dc(8 * b, 8 * b, 8 * b) + dc(16 * b, 8 * b, 4 * b) + dc(8 * b, 4 * b, 2 * b) + dc(4 * b, 2 * b, b) +
                dc(2 * b, b, b);
  double enc = 9.0 * c.encoder.in_channels * c.encoder.embed_channels;
  double prev = c.encoder.embed_channels;
  for (int ch : c.encoder.channels) {
    enc += 9.0 * (prev * ch + double(ch) * ch);
    prev = ch;
  }
  enc += 2.0 * c.encoder.w_dim * prev * c.encoder.pool * c.encoder.pool;
  return synth(c.guide) + synth(c.residual) + unet + enc;
}


void PermModel::init(uint64_t seed, const StrandCodec& codec) {
  set_codec(codec);
  nn::Rng rng(seed);
  guide_->init(rng);
  superres_->init(rng);
  residual_->init(rng);
  encoder_->init(rng);
  // Start near the codec's mean strand: the coefficient outputs (G's and D's PCA heads, F's correction
  // channels) are scaled down, so an untrained model grows plausible average hair instead of metre-long
  // noise (with the networks' own initialisers the coefficients come out O(100) m), and training starts
  // from a sane point. Mask logits and blend weights keep their initialisation.
  constexpr float kOutputScale = 1e-3f;
  auto scale_rows = [&](nn::Parameter& w, nn::Parameter* b, int64_t first, int64_t last) {
    const int64_t cols = w.value.numel() / w.value.dim(0);
    for (int64_t r = first; r < last; ++r) {
      for (int64_t c = 0; c < cols; ++c) w.value[r * cols + c] *= kOutputScale;
      if (b && b->value.numel()) b->value[r] *= kOutputScale;
    }
  };
  scale_rows(guide_->decoder.fc2.weight, &guide_->decoder.fc2.bias, 1, guide_->decoder.fc2.weight.value.dim(0));
  scale_rows(residual_->decoder.fc2.weight, &residual_->decoder.fc2.bias, 1, residual_->decoder.fc2.weight.value.dim(0));
  auto& outc = superres_->backbone.outc;
  scale_rows(outc.weight, &outc.bias, cfg_.superres.knn, outc.weight.value.dim(0));
  invalidate();
}

std::array<int64_t, 3> PermModel::parameter_counts() const {
  auto* self = const_cast<PermModel*>(this);  // parameters() hands out mutable pointers; nothing is written
  return {count_parameters(self->guide_->parameters()), count_parameters(self->superres_->parameters()),
          count_parameters(self->residual_->parameters()) + self->encoder_->num_trainable()};
}

// ---- model files --------------------------------------------------------------------------------------------

void PermModel::save(const std::string& path, const std::map<std::string, std::string>& metadata,
                     DType weights) const {
  if (codec_.num_coeffs() == 0) throw std::logic_error("PermModel::save: the model has no weights (init or load it)");
  auto* self = const_cast<PermModel*>(this);  // parameters() hands out mutable pointers; nothing is written
  TensorFile f;
  add_weights(f, self->guide_->parameters(), self->guide_->buffers(), "guide.", weights);
  add_weights(f, self->superres_->parameters(), self->superres_->buffers(), "superres.", weights);
  add_weights(f, self->residual_->parameters(), self->residual_->buffers(), "residual.", weights);
  add_weights(f, self->encoder_->parameters("encoder."), self->encoder_->buffers("encoder."), "residual.", weights);
  f.tensors["superres.knn_index"] = perm::Tensor::from<int64_t>(superres_->knn_index(), {int64_t(superres_->knn_index().size())});
  priors_.write(f);
  add_codec(f, "guide.", guide_codec_);
  add_codec(f, "superres.", superres_codec_);
  add_codec(f, "residual.", codec_);
  f.metadata = {{"format", "perm-model"}, {"version", "1"},   {"frame", "blender"}, {"units", "m"},
                {"licence", "unspecified"}, {"source", "unspecified"}, {"metrics", "{}"}};
  for (const auto& [k, v] : metadata_) f.metadata[k] = v;
  for (const auto& [k, v] : metadata) f.metadata[k] = v;
  f.metadata["format"] = "perm-model";
  f.metadata["version"] = "1";
  f.metadata["frame"] = "blender";
  f.metadata["units"] = "m";
  f.metadata["config"] = cfg_.to_json();
  f.metadata["weights_dtype"] = dtype_name(weights);
  write_safetensors(path, f);
}

PermModel PermModel::load(const std::string& path) {
  TensorFile f = read_safetensors(path);
  PermModel m;
  m.load_file(f);
  return m;
}

PermModel PermModel::load_memory(const uint8_t* bytes, size_t size, const std::string& source) {
  TensorFile f = parse_safetensors(bytes, size, source);
  PermModel m;
  m.load_file(f);
  return m;
}

void PermModel::load_file(const TensorFile& f) {
  const std::string& src = f.source;
  auto meta = [&](const std::string& key) -> const std::string& {
    auto it = f.metadata.find(key);
    if (it == f.metadata.end())
      throw std::invalid_argument(src + ": not a Perm model file (metadata has no '" + key + "')");
    return it->second;
  };
  if (meta("format") != "perm-model")
    throw std::invalid_argument(src + ": metadata format is '" + meta("format") + "', expected 'perm-model'");
  if (meta("version") != "1")
    throw std::invalid_argument(src + ": model file version '" + meta("version") + "' is not supported (expected 1)");
  if (meta("frame") != "blender")
    throw std::invalid_argument(src + ": model frame '" + meta("frame") +
                                "' (only 'blender' models load; convert with python3 -m perm.convert)");
  cfg_ = PermConfig::from_json(meta("config"), src + ": config");
  // Refuse configurations the file cannot possibly hold before allocating them (a corrupt or hostile
  // config could ask for gigabytes).
  size_t float_values = 0;  // F32 or F16 (weights may be stored as half floats)
  for (const auto& [name, t] : f.tensors)
    if (t.dtype == DType::F32 || t.dtype == DType::F16) float_values += t.data.size() / dtype_size(t.dtype);
  const double need = double(min_parameter_count(cfg_)) * sizeof(float);
  const double f32_bytes = double(float_values) * sizeof(float);
  if (need > f32_bytes)
    throw std::invalid_argument(src + ": configuration '" + cfg_.name + "' needs at least " +
                                std::to_string(int64_t(need / 1e6)) + " MB of weights, the file holds " +
                                std::to_string(int64_t(f32_bytes / 1e6)) + " MB (as F32)");
  build();

  // Every tensor the configuration has, with its dtype and shape; anything else is an error.
  struct Want {
    DType dtype;
    std::vector<int64_t> shape;
    bool half_ok = false;  // network parameters may be stored as F16 (save(..., DType::F16))
  };
  std::map<std::string, Want> want;
  auto expect_net = [&](const std::vector<nn::NamedParameter>& ps, const std::vector<nn::NamedBuffer>& bs,
                        const std::string& prefix) {
    for (const auto& p : ps)
      want[prefix + p.name] = {DType::F32, {p.param->value.shape().begin(), p.param->value.shape().end()}, true};
    for (const auto& b : bs) want[prefix + b.name] = {DType::F32, {b.buffer->shape().begin(), b.buffer->shape().end()}};
  };
  expect_net(guide_->parameters(), guide_->buffers(), "guide.");
  expect_net(superres_->parameters(), superres_->buffers(), "superres.");
  expect_net(residual_->parameters(), residual_->buffers(), "residual.");
  expect_net(encoder_->parameters("encoder."), encoder_->buffers("encoder."), "residual.");
  const int64_t r = cfg_.superres.resolution;
  want["superres.knn_index"] = {DType::I64, {r * r * cfg_.superres.knn}};
  for (const auto& [net, k] : {std::pair<std::string, int>{"guide.", kGuideCoeffs}, {"superres.", kGuideCoeffs}, {"residual.", kMaxCoeffs}}) {
    want[net + "strand_codec.mean_shape"] = {DType::F32, {1, kFreqBins, kFeatureCols}};
    want[net + "strand_codec.blend_shapes"] = {DType::F32, codec_shape(k)};
  }
  for (const auto& [name, w] : want) {
    if (!f.has(name))
      throw std::invalid_argument(src + ": missing tensor '" + name + "' (configuration '" + cfg_.name + "')");
    const bool half = w.half_ok && f.at(name).dtype == DType::F16;
    f.expect(name, half ? DType::F16 : w.dtype, w.shape);
  }
  // The priors and rules (perm/model/latent_priors.h), checked now, kept once the weights have loaded.
  LatentPriors priors = LatentPriors::read(f, cfg_);
  // Anything beyond the configuration's weights and the priors' tensors is an error.
  for (const auto& [name, t] : f.tensors)
    if (!want.count(name) && !LatentPriors::is_prior_tensor(name))
      throw std::invalid_argument(src + ": unexpected tensor '" + name + "' (not part of configuration '" +
                                  cfg_.name + "')");

  load_weights(f, guide_->parameters(), guide_->buffers(), "guide.", false);
  load_weights(f, superres_->parameters(), superres_->buffers(), "superres.", false);
  load_weights(f, residual_->parameters(), residual_->buffers(), "residual.", false);
  load_weights(f, encoder_->parameters("encoder."), encoder_->buffers("encoder."), "residual.", false);
  superres_->set_knn_index(f.at("superres.knn_index").as<int64_t>("superres.knn_index"), src + ": superres.knn_index");
  codec_ = read_codec(f, "residual.", kMaxCoeffs);
  guide_codec_ = read_codec(f, "guide.", kGuideCoeffs);
  superres_codec_ = read_codec(f, "superres.", kGuideCoeffs);
  // Non-finite weights would only surface as NaN hair much later: reject them here.
  for (const auto& [name, w] : want) {
    const perm::Tensor& t = f.at(name);
    for (size_t i = 0; i < t.numel(); ++i) {
      bool finite = true;
      if (t.dtype == DType::F32) {
        float v;
        std::memcpy(&v, t.data.data() + 4 * i, 4);
        finite = std::isfinite(v);
      } else if (t.dtype == DType::F16) {
        uint16_t h;
        std::memcpy(&h, t.data.data() + 2 * i, 2);
        finite = (h & 0x7c00u) != 0x7c00u;
      }
      if (!finite)
        throw std::invalid_argument(src + ": tensor '" + name + "' has a non-finite value at " + std::to_string(i));
    }
  }
  const float* std_dev = residual_->std_dev.data();
  for (int64_t i = 0; i < residual_->std_dev.numel(); ++i)
    if (!(std_dev[i] > 0)) throw std::invalid_argument(src + ": residual.std must be positive");
  priors_ = std::move(priors);
  metadata_ = f.metadata;
  invalidate();
}

}  // namespace perm::model
