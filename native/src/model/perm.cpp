// PermModel: assembly of G, F, D (+E) into M(θ, β, R) with per-stage caches, gradients, model files.
#include "perm/model/perm.h"

#include <Eigen/Core>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <exception>
#include <set>
#include <stdexcept>

#ifdef _OPENMP  // the fuzzers build without OpenMP
#include <omp.h>
#endif

#include "perm/bvh.h"
#include "perm/hair.h"
#include "../cpu/parallel_gemm.h"
#include "perm/model/weights.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"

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

uint64_t splitmix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
// Independent random streams per latent: the seed mixed with a stream tag.
constexpr uint64_t kThetaStream = 0x7468657461ull;  // "theta"
constexpr uint64_t kBetaStream = 0x62657461ull;     // "beta"

bool same_bits(const nn::Tensor& a, const nn::Tensor& b) {
  return a.shape() == b.shape() && (a.numel() == 0 || std::memcmp(a.data(), b.data(), sizeof(float) * a.numel()) == 0);
}

void check_finite(const nn::Tensor& t, const std::string& what) {
  for (int64_t i = 0; i < t.numel(); ++i)
    if (!std::isfinite(t[i]))
      throw std::invalid_argument(what + ": value " + std::to_string(i) + " is not finite");
}

// W [w_dim] / [1,w_dim] or W+ [ws,w_dim] / [1,ws,w_dim] -> W+ [ws,w_dim] (a copy).
nn::Tensor to_wplus(const nn::Tensor& t, int ws, int w_dim, const std::string& what) {
  const auto& s = t.shape();
  nn::Tensor out({ws, w_dim});
  const bool w = (s.size() == 1 && s[0] == w_dim) || (s.size() == 2 && s[0] == 1 && s[1] == w_dim && ws != 1);
  const bool wp = (s.size() == 2 && s[0] == ws && s[1] == w_dim) || (s.size() == 3 && s[0] == 1 && s[1] == ws && s[2] == w_dim);
  if (w) {
    for (int i = 0; i < ws; ++i) std::memcpy(out.data() + size_t(i) * w_dim, t.data(), sizeof(float) * w_dim);
  } else if (wp) {
    std::memcpy(out.data(), t.data(), sizeof(float) * out.numel());
  } else {
    throw std::invalid_argument(what + ": expected shape [" + std::to_string(w_dim) + "] (W) or [" +
                                std::to_string(ws) + "," + std::to_string(w_dim) + "] (W+), got " +
                                nn::shape_str(s));
  }
  check_finite(out, what);
  return out;
}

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
    }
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


// ---- construction -------------------------------------------------------------------------------------------

PermModel::PermModel(const PermConfig& cfg) : cfg_(cfg) {
  cfg_.validate();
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

std::array<int64_t, 3> PermModel::parameter_counts() {
  return {count_parameters(guide_->parameters()), count_parameters(superres_->parameters()),
          count_parameters(residual_->parameters()) + encoder_->num_trainable()};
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
  if (has_beta_prior()) {
    const int64_t wd = cfg_.residual.w_dim;
    const int64_t K = beta_prior_mixture_size(), k = beta_prior_components();
    if (K == 1) {
      f.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(beta_prior_mean_, {wd});
      f.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(beta_prior_axes_, {k, wd});
    } else {
      f.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(beta_prior_mean_, {K, wd});
      f.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(beta_prior_axes_, {K, k, wd});
      f.tensors["residual.beta_prior.weights"] = perm::Tensor::from<float>(beta_prior_weights_, {K});
    }
  }
  if (has_theta_prior()) {
    const int64_t wd = cfg_.guide.w_dim, k = theta_prior_components();
    const int64_t width = theta_prior_z_ ? int64_t(cfg_.guide.z_dim) : wd;
    const nn::Shape ms = theta_prior_in_wplus() ? nn::Shape{cfg_.theta_ws(), wd} : nn::Shape{width};
    nn::Shape as = ms;
    as.insert(as.begin(), k);
    const std::string pre = theta_prior_z_ ? "guide.theta_prior.z_" : "guide.theta_prior.";
    f.tensors[pre + "mean"] = perm::Tensor::from<float>(theta_prior_mean_, ms);
    f.tensors[pre + "axes"] = perm::Tensor::from<float>(theta_prior_axes_, as);
    if (has_theta_prior_centres()) {
      nn::Shape cs = ms;
      cs.insert(cs.begin(), theta_prior_kernels());
      f.tensors[pre + "centres"] = perm::Tensor::from<float>(theta_prior_centres_, cs);
      f.tensors["guide.theta_prior.bandwidth"] = perm::Tensor::from<float>({theta_prior_bandwidth_}, {1});
    }
  }
  if (theta_rejection_on_)
    f.tensors["guide.theta_rejection"] = perm::Tensor::from<float>(
        {theta_rejection_.max_share, theta_rejection_.margin, float(theta_rejection_.max_tries),
         float(theta_rejection_.centre_tries), theta_rejection_.shrink},
        {5});
  if (beta_rejection_on_) {
    std::vector<float> v = {beta_rejection_.max_share, beta_rejection_.margin, beta_rejection_.min_length,
                            float(beta_rejection_.max_tries)};
    if (beta_rejection_.max_curvature > 0 || beta_rejection_.kink_min_reach > 0) v.push_back(beta_rejection_.max_curvature);
    if (beta_rejection_.kink_min_reach > 0) v.push_back(beta_rejection_.kink_min_reach);
    const int64_t n = int64_t(v.size());
    f.tensors["residual.beta_rejection"] = perm::Tensor::from<float>(std::move(v), {n});
  }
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
  // The optional β prior: mean and axes or neither, F32. One Gaussian: mean [w_dim], axes [k, w_dim]; a
  // mixture: mean [K, w_dim], axes [K, k, w_dim], weights [K].
  const bool prior_mean = f.has("residual.beta_prior.mean"), prior_axes = f.has("residual.beta_prior.axes");
  const bool prior_weights = f.has("residual.beta_prior.weights");
  if (prior_mean != prior_axes)
    throw std::invalid_argument(src + ": the beta prior needs both 'residual.beta_prior.mean' and "
                                "'residual.beta_prior.axes' (the file has only one)");
  if (prior_weights && !prior_mean)
    throw std::invalid_argument(src + ": 'residual.beta_prior.weights' without the prior's mean and axes");
  if (prior_mean) {
    const int64_t wd = cfg_.residual.w_dim;
    const std::string w = std::to_string(wd);
    const perm::Tensor& mt = f.at("residual.beta_prior.mean");
    const perm::Tensor& ax = f.at("residual.beta_prior.axes");
    if (mt.shape.size() == 2) {
      const int64_t K = mt.shape[0];
      if (K < 2 || K > kMaxBetaPriorMixture || mt.shape[1] != wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.mean' must be [" + w + "] or [K, " + w +
                                    "] with 2 <= K <= " + std::to_string(kMaxBetaPriorMixture));
      if (!prior_weights)
        throw std::invalid_argument(src + ": a mixture beta prior (mean [K, " + w +
                                    "]) needs 'residual.beta_prior.weights' [K]");
      f.expect("residual.beta_prior.mean", DType::F32, mt.shape);
      f.expect("residual.beta_prior.weights", DType::F32, {K});
      if (ax.shape.size() != 3 || ax.shape[0] != K || ax.shape[2] != wd || ax.shape[1] < 1 || ax.shape[1] > wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.axes' must be [" + std::to_string(K) + ", k, " + w +
                                    "] with 1 <= k <= " + w + " (the mean is [K, w_dim])");
    } else {
      f.expect("residual.beta_prior.mean", DType::F32, {wd});
      if (prior_weights)
        throw std::invalid_argument(src + ": 'residual.beta_prior.weights' belongs to a mixture prior, whose mean is "
                                    "[K, " + w + "]; this mean is [" + w + "]");
      if (ax.shape.size() != 2 || ax.shape[1] != wd || ax.shape[0] < 1 || ax.shape[0] > wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.axes' must be [k, " + w + "] with 1 <= k <= " + w);
    }
    f.expect("residual.beta_prior.axes", DType::F32, ax.shape);
  }
  // The optional θ prior, F32, 1 <= k <= z_dim: in W mean [w_dim] with axes [k, w_dim], in W+ mean
  // [theta_ws, w_dim] with axes [k, theta_ws, w_dim], in Z z_mean [z_dim] with z_axes [k, z_dim]; at most one.
  const bool theta_z = f.has("guide.theta_prior.z_mean") || f.has("guide.theta_prior.z_axes");
  if (theta_z && (f.has("guide.theta_prior.mean") || f.has("guide.theta_prior.axes")))
    throw std::invalid_argument(src + ": two theta priors (in W and in Z); a model has at most one");
  if (theta_z && f.has("guide.theta_prior.z_mean") != f.has("guide.theta_prior.z_axes"))
    throw std::invalid_argument(src + ": the theta prior needs both 'guide.theta_prior.z_mean' and "
                                "'guide.theta_prior.z_axes' (the file has only one)");
  if (theta_z) {
    const int64_t zd = cfg_.guide.z_dim;
    const std::string zs = std::to_string(zd);
    f.expect("guide.theta_prior.z_mean", DType::F32, {zd});
    const perm::Tensor& ax = f.at("guide.theta_prior.z_axes");
    if (ax.shape.size() != 2 || ax.shape[1] != zd || ax.shape[0] < 1 || ax.shape[0] > zd)
      throw std::invalid_argument(src + ": 'guide.theta_prior.z_axes' must be [k, " + zs + "] with 1 <= k <= " + zs);
    f.expect("guide.theta_prior.z_axes", DType::F32, ax.shape);
  }
  const bool theta_mean = f.has("guide.theta_prior.mean"), theta_axes = f.has("guide.theta_prior.axes");
  if (theta_mean != theta_axes)
    throw std::invalid_argument(src + ": the theta prior needs both 'guide.theta_prior.mean' and "
                                "'guide.theta_prior.axes' (the file has only one)");
  if (theta_mean) {
    const int64_t wd = cfg_.guide.w_dim, nws = cfg_.theta_ws(), zd = cfg_.guide.z_dim;
    const perm::Tensor& mt = f.at("guide.theta_prior.mean");
    const perm::Tensor& ax = f.at("guide.theta_prior.axes");
    const std::string w = std::to_string(wd), l = std::to_string(nws);
    const bool wplus = mt.shape.size() == 2;
    if (!(mt.shape == std::vector<int64_t>{wd} || mt.shape == std::vector<int64_t>{nws, wd}))
      throw std::invalid_argument(src + ": 'guide.theta_prior.mean' must be [" + w + "] or [" + l + ", " + w + "]");
    f.expect("guide.theta_prior.mean", DType::F32, mt.shape);
    std::vector<int64_t> rest(mt.shape);
    if (ax.shape.size() != rest.size() + 1 || !std::equal(rest.begin(), rest.end(), ax.shape.begin() + 1) ||
        ax.shape[0] < 1 || ax.shape[0] > zd)
      throw std::invalid_argument(src + ": 'guide.theta_prior.axes' must be [k, " + (wplus ? l + ", " : "") + w +
                                  "] with 1 <= k <= " + std::to_string(zd));
    f.expect("guide.theta_prior.axes", DType::F32, ax.shape);
  }
  // A kernel θ prior's centres [K, mean shape] and bandwidth [1], both or neither (values: set_theta_prior).
  const std::string centres_name = theta_z ? "guide.theta_prior.z_centres" : "guide.theta_prior.centres";
  const std::string other_centres = theta_z ? "guide.theta_prior.centres" : "guide.theta_prior.z_centres";
  if (f.has(other_centres))
    throw std::invalid_argument(src + ": '" + other_centres + "' does not belong to " +
                                (theta_z ? "a theta prior in Z" : theta_mean ? "a theta prior in W" : "a model without a theta prior"));
  const bool theta_centres = f.has(centres_name);
  if (theta_centres != f.has("guide.theta_prior.bandwidth"))
    throw std::invalid_argument(src + ": a kernel theta prior needs both '" + centres_name +
                                "' and 'guide.theta_prior.bandwidth' (the file has only one)");
  if (theta_centres && !(theta_mean || theta_z))
    throw std::invalid_argument(src + ": '" + centres_name + "' without a theta prior (mean and axes)");
  if (theta_centres) {
    const std::vector<int64_t>& ms = f.at(theta_z ? "guide.theta_prior.z_mean" : "guide.theta_prior.mean").shape;
    const perm::Tensor& ct = f.at(centres_name);
    if (ct.shape.size() != ms.size() + 1 || !std::equal(ms.begin(), ms.end(), ct.shape.begin() + 1))
      throw std::invalid_argument(src + ": '" + centres_name + "' must be [K] + the mean's shape");
    f.expect(centres_name, DType::F32, ct.shape);
    f.expect("guide.theta_prior.bandwidth", DType::F32, {1});
  }
  // The optional θ rejection rule, F32 [5] = {max_share, margin, max_tries, centre_tries, shrink} or the
  // session-11 [3] without the last two; checked by set_theta_rejection.
  const bool theta_rej = f.has("guide.theta_rejection");
  ThetaRejection rej;
  if (theta_rej) {
    const auto& shape = f.at("guide.theta_rejection").shape;
    f.expect("guide.theta_rejection", DType::F32, {shape.size() == 1 && shape[0] == 3 ? 3 : 5});
    const std::vector<float> v = f.at("guide.theta_rejection").as<float>("guide.theta_rejection");
    auto whole = [&](float x, const char* what) {
      if (!(x >= 1 && x <= 1000 && x == std::floor(x)))
        throw std::invalid_argument(src + ": 'guide.theta_rejection' " + what + " must be a whole number in [1, 1000]");
      return int(x);
    };
    rej = ThetaRejection{v[0], v[1], whole(v[2], "max_tries")};
    if (v.size() == 5) rej.centre_tries = whole(v[3], "centre_tries"), rej.shrink = v[4];
    try {
      PermModel::validate_theta_rejection(rej);
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  }
  // The optional β rejection rule, F32 [4] = {max_share, margin, min_length, max_tries}, [5] (+ max_curvature)
  // or [6] (+ kink_min_reach).
  const bool beta_rej = f.has("residual.beta_rejection");
  BetaRejection brej;
  if (beta_rej) {
    const auto& t = f.at("residual.beta_rejection");
    const bool longer = t.shape.size() == 1 && (t.shape[0] == 5 || t.shape[0] == 6);
    f.expect("residual.beta_rejection", DType::F32, {longer ? t.shape[0] : int64_t(4)});
    const std::vector<float> v = t.as<float>("residual.beta_rejection");
    if (!(v[3] >= 1 && v[3] <= 1000 && v[3] == std::floor(v[3])))
      throw std::invalid_argument(src + ": 'residual.beta_rejection' max_tries must be a whole number in [1, 1000]");
    brej = BetaRejection{v[0], v[1], v[2], int(v[3]), v.size() >= 5 ? v[4] : 0.f, v.size() >= 6 ? v[5] : 0.f};
    try {
      PermModel::validate_beta_rejection(brej);
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  }
  // Tensors a model file may hold beyond the configuration's weights (each checked above where present).
  static const std::set<std::string> kOptional = {
      "guide.theta_prior.mean",    "guide.theta_prior.axes",      "guide.theta_prior.z_mean",
      "guide.theta_prior.z_axes",  "guide.theta_prior.centres",   "guide.theta_prior.z_centres",
      "guide.theta_prior.bandwidth", "guide.theta_rejection",     "residual.beta_prior.mean",
      "residual.beta_prior.axes",  "residual.beta_prior.weights", "residual.beta_rejection"};
  for (const auto& [name, t] : f.tensors)
    if (!want.count(name) && !kOptional.count(name))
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
  if (prior_mean) {
    try {
      set_beta_prior_mixture(prior_weights ? f.at("residual.beta_prior.weights").as<float>("residual.beta_prior.weights")
                                           : std::vector<float>{1.f},
                             f.at("residual.beta_prior.mean").as<float>("residual.beta_prior.mean"),
                             f.at("residual.beta_prior.axes").as<float>("residual.beta_prior.axes"));
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  } else {
    set_beta_prior({}, {});
  }
  if (theta_mean || theta_z) {
    const std::string pre = theta_z ? "guide.theta_prior.z_" : "guide.theta_prior.";
    try {
      set_theta_prior(f.at(pre + "mean").as<float>(pre + "mean"), f.at(pre + "axes").as<float>(pre + "axes"), theta_z,
                      theta_centres ? f.at(centres_name).as<float>(centres_name) : std::vector<float>{},
                      theta_centres ? f.at("guide.theta_prior.bandwidth").as<float>("guide.theta_prior.bandwidth")[0] : 1.f);
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  } else {
    set_theta_prior({}, {});
  }
  set_theta_rejection(theta_rej ? &rej : nullptr);
  set_beta_rejection(beta_rej ? &brej : nullptr);
  metadata_ = f.metadata;
  invalidate();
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

// ---- latents ------------------------------------------------------------------------------------------------

nn::Tensor PermModel::map(const nn::Tensor& z) {
  z.expect_shape({-1, cfg_.guide.z_dim}, "map: z");
  check_finite(z, "map: z");
  nn::Tensor ws = guide_->map(z, 1.f, -1);  // [n, num_ws, w_dim], every ws equal
  const int64_t n = z.dim(0), w = cfg_.guide.w_dim, k = cfg_.theta_ws();
  nn::Tensor out({n, w});
  for (int64_t i = 0; i < n; ++i) std::memcpy(out.data() + i * w, ws.data() + i * k * w, sizeof(float) * w);
  return out;
}

nn::Tensor PermModel::theta_avg() const {
  const nn::Tensor& a = guide_->mapping.w_avg;
  return to_wplus(a, cfg_.theta_ws(), cfg_.guide.w_dim, "theta_avg");
}

nn::Tensor PermModel::beta_avg() const {
  return to_wplus(encoder_->w_avg, cfg_.beta_ws(), cfg_.residual.w_dim, "beta_avg");
}

nn::Tensor PermModel::sample_theta(uint64_t seed, float psi) {
  if (!std::isfinite(psi)) throw std::invalid_argument("sample_theta: truncation psi must be finite");
  nn::Rng rng(splitmix(seed ^ kThetaStream));
  int centre = -1;  // kernel priors: the centre of the last draw
  nn::Tensor theta = draw_theta(rng, psi, &centre);
  last_theta_draws_ = 1;
  if (!theta_rejection_on_) return theta;
  if (!head_sdf_ || guide_roots_.empty())
    throw std::logic_error("sample_theta: this model rejects theta draws whose guides enter the head; call set_head() first");
  // Later draws continue the same stream, so a seed still names one θ (for a given head). Draw t keeps the
  // centre for j = t mod centre_tries > 0, at bandwidth × shrink^j.
  const int per_centre = theta_rejection_.centre_tries;
  double best = guide_penetration_share(theta, theta_rejection_.margin);
  for (int t = 1; t < theta_rejection_.max_tries && best > double(theta_rejection_.max_share); ++t) {
    const int j = t % per_centre;
    if (j == 0) centre = -1;
    nn::Tensor next = draw_theta(rng, psi, &centre, std::pow(double(theta_rejection_.shrink), j));
    last_theta_draws_ = t + 1;
    const double share = guide_penetration_share(next, theta_rejection_.margin);
    if (share < best) best = share, theta = std::move(next);
  }
  return theta;
}

double PermModel::guide_penetration_share(const nn::Tensor& theta, float margin) {
  if (!head_sdf_ || guide_roots_.empty()) throw std::logic_error("guide_penetration_share: call set_head() first");
  if (!(margin >= 0) || !std::isfinite(margin)) throw std::invalid_argument("guide_penetration_share: margin must be >= 0");
  const nn::Tensor th = theta_wplus(theta);
  const TextureOutput gt = guide_->synthesize(th.reshape({1, cfg_.theta_ws(), cfg_.guide.w_dim}));
  have_theta_ = false;  // G's activations now belong to this θ: generate() must rerun it before backward()
  const int g = cfg_.guide_resolution();
  const size_t n = size_t(g) * g;
  std::vector<float> pts(n * 3 * kStrandSamples);
  guide_codec_.decode_planes_into(gt.image.data(), n, kGuideCoeffs, guide_roots_.data(), pts.data());
  const SdfGrid& sdf = head_sdf_->grid();
  const float* mask = gt.mask.data();
  size_t hair = 0, inside = 0;
  for (size_t i = 0; i < n; ++i) {
    if (mask[i] < 0.5f) continue;
    ++hair;
    const float* p = pts.data() + i * 3 * kStrandSamples;
    for (int q = 1; q < kStrandSamples; ++q)
      if (sdf.sample(p + 3 * q) < -margin) {
        ++inside;
        break;
      }
  }
  return hair ? double(inside) / double(hair) : 0.0;
}

void PermModel::validate_theta_rejection(const ThetaRejection& r) {
  if (!(r.max_share >= 0 && r.max_share < 1))
    throw std::invalid_argument("theta rejection: max_share must be in [0, 1) (got " + std::to_string(r.max_share) + ")");
  if (!(r.margin >= 0 && r.margin <= 0.05f))
    throw std::invalid_argument("theta rejection: margin must be in [0, 0.05] m (got " + std::to_string(r.margin) + ")");
  if (r.max_tries < 1 || r.max_tries > 1000)
    throw std::invalid_argument("theta rejection: max_tries must be in [1, 1000] (got " + std::to_string(r.max_tries) + ")");
  if (r.centre_tries < 1 || r.centre_tries > r.max_tries)
    throw std::invalid_argument("theta rejection: centre_tries must be in [1, max_tries = " + std::to_string(r.max_tries) +
                                "] (got " + std::to_string(r.centre_tries) + ")");
  if (!(r.shrink > 0 && r.shrink <= 1))
    throw std::invalid_argument("theta rejection: shrink must be in (0, 1] (got " + std::to_string(r.shrink) + ")");
}

void PermModel::set_theta_rejection(const ThetaRejection* rule) {
  if (!rule) {
    theta_rejection_on_ = false;
    theta_rejection_ = ThetaRejection{};
    return;
  }
  validate_theta_rejection(*rule);
  theta_rejection_ = *rule;
  theta_rejection_on_ = true;
}

// One θ from the next z_dim values of rng (+ one for a kernel prior's centre): the mapping (truncated), or the
// θ prior.
nn::Tensor PermModel::draw_theta(nn::Rng& rng, float psi, int* centre_io, double h_scale) {
  nn::Tensor z({1, cfg_.guide.z_dim});
  rng.fill_normal(z);
  if (!has_theta_prior())
    return guide_->map(z, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  const size_t d = theta_prior_mean_.size();
  const int k = theta_prior_components();
  // Centre: the mean (one Gaussian) or a uniformly picked kernel centre, whose spread is h times the axes.
  const float* centre = theta_prior_mean_.data();
  double h = 1.0;
  if (has_theta_prior_centres()) {
    const size_t K = size_t(theta_prior_kernels());
    size_t ci = std::min(K - 1, size_t(double(rng.uniform()) * double(K)));
    if (centre_io && *centre_io >= 0 && size_t(*centre_io) < K) ci = size_t(*centre_io);
    if (centre_io) *centre_io = int(ci);
    centre = theta_prior_centres_.data() + ci * d;
    h = theta_prior_bandwidth_ * h_scale;
  }
  std::vector<double> acc(centre, centre + d);  // centre + h·Σ_i z_i axes_i
  for (int i = 0; i < k; ++i) {
    const double zi = h * z[i];
    const float* a = theta_prior_axes_.data() + size_t(i) * d;
    for (size_t j = 0; j < d; ++j) acc[j] += zi * a[j];
  }
  if (theta_prior_z_) {
    // z' = that, then the mapping and its truncation as published.
    nn::Tensor zp({1, int64_t(d)});
    for (size_t j = 0; j < d; ++j) zp[int64_t(j)] = float(acc[j]);
    return guide_->map(zp, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  }
  // θ = mean + ψ·(that − mean) on the truncated ws (that elsewhere), with the same draw z.
  const int64_t wd = cfg_.guide.w_dim, nws = cfg_.theta_ws();
  const int64_t cutoff = cfg_.truncation_cutoff < 0 ? nws : std::min<int64_t>(nws, cfg_.truncation_cutoff);
  nn::Tensor theta({nws, wd});
  for (int64_t l = 0; l < nws; ++l) {
    const size_t off = theta_prior_in_wplus() ? size_t(l * wd) : 0;
    const double s = l < cutoff ? double(psi) : 1.0;
    for (int64_t j = 0; j < wd; ++j) {
      const double m = theta_prior_mean_[off + size_t(j)];
      theta[l * wd + j] = float(m + s * (acc[off + size_t(j)] - m));
    }
  }
  return theta;
}

int PermModel::theta_prior_kernels() const {
  return theta_prior_mean_.empty() ? 0 : int(theta_prior_centres_.size() / theta_prior_mean_.size());
}

int PermModel::theta_prior_components() const {
  return theta_prior_mean_.empty() ? 0 : int(theta_prior_axes_.size() / theta_prior_mean_.size());
}

bool PermModel::theta_prior_in_wplus() const {
  return !theta_prior_z_ && theta_prior_mean_.size() == size_t(cfg_.theta_ws()) * size_t(cfg_.guide.w_dim) &&
         cfg_.theta_ws() > 1;
}

void PermModel::set_theta_prior(const std::vector<float>& mean, const std::vector<float>& axes, bool in_z,
                                const std::vector<float>& centres, float bandwidth) {
  if (mean.empty() && axes.empty()) {
    if (!centres.empty()) throw std::invalid_argument("theta prior: centres need a mean and axes");
    theta_prior_mean_.clear();
    theta_prior_axes_.clear();
    theta_prior_centres_.clear();
    theta_prior_bandwidth_ = 1.f;
    theta_prior_z_ = false;
    return;
  }
  const size_t wd = size_t(cfg_.guide.w_dim), nws = size_t(cfg_.theta_ws()), zd = size_t(cfg_.guide.z_dim);
  const std::string w = std::to_string(wd);
  if (in_z && mean.size() != zd)
    throw std::invalid_argument("theta prior: a prior in Z needs a mean of z_dim = " + std::to_string(zd) +
                                " values (got " + std::to_string(mean.size()) + ")");
  if (!in_z && mean.size() != wd && mean.size() != nws * wd)
    throw std::invalid_argument("theta prior: mean has " + std::to_string(mean.size()) + " values, expected w_dim = " +
                                w + " (W) or theta_ws x w_dim = " + std::to_string(nws * wd) + " (W+)");
  if (axes.empty() || axes.size() % mean.size() != 0 || axes.size() / mean.size() > zd)
    throw std::invalid_argument("theta prior: axes must be [k, " + std::to_string(mean.size()) + "] with 1 <= k <= z_dim = " +
                                std::to_string(zd) + " (got " + std::to_string(axes.size()) + " values)");
  for (float v : mean)
    if (!std::isfinite(v)) throw std::invalid_argument("theta prior: mean has a non-finite value");
  for (float v : axes)
    if (!std::isfinite(v)) throw std::invalid_argument("theta prior: axes have a non-finite value");
  if (!centres.empty()) {
    const size_t K = centres.size() / mean.size();
    if (centres.size() % mean.size() != 0 || K < 2 || K > size_t(kMaxThetaPriorCentres))
      throw std::invalid_argument("theta prior: centres must be [K, " + std::to_string(mean.size()) + "] with 2 <= K <= " +
                                  std::to_string(kMaxThetaPriorCentres) + " (got " + std::to_string(centres.size()) +
                                  " values)");
    for (float v : centres)
      if (!std::isfinite(v)) throw std::invalid_argument("theta prior: centres have a non-finite value");
    if (!(bandwidth > 0 && std::isfinite(bandwidth)))
      throw std::invalid_argument("theta prior: the kernel bandwidth must be a finite number > 0 (got " +
                                  std::to_string(bandwidth) + ")");
  }
  theta_prior_mean_ = mean;
  theta_prior_axes_ = axes;
  theta_prior_centres_ = centres;
  theta_prior_bandwidth_ = centres.empty() ? 1.f : bandwidth;
  theta_prior_z_ = in_z;
}

nn::Tensor PermModel::sample_beta(uint64_t seed) {
  nn::Rng rng(splitmix(seed ^ kBetaStream));
  last_beta_draws_ = 1;
  return draw_beta(rng);
}

nn::Tensor PermModel::sample_beta(uint64_t seed, const nn::Tensor& theta) {
  nn::Rng rng(splitmix(seed ^ kBetaStream));
  nn::Tensor beta = draw_beta(rng);
  last_beta_draws_ = 1;
  if (!beta_rejection_on_) return beta;
  if (!head_sdf_ || rule_roots_.empty())
    throw std::logic_error("sample_beta: this model rejects beta draws that spoil the haircut; call set_head() first");
  // Later draws continue the same stream, so a seed still names one β (for a given θ and head).
  double best = hair_artefact_share(theta, beta, beta_rejection_);
  for (int t = 1; t < beta_rejection_.max_tries && best > double(beta_rejection_.max_share); ++t) {
    nn::Tensor next = draw_beta(rng);
    last_beta_draws_ = t + 1;
    const double share = hair_artefact_share(theta, next, beta_rejection_);
    if (share < best) best = share, beta = std::move(next);
  }
  return beta;
}

namespace {
double reach(const float* a, const float* b) {  // m: root to tip
  const double dx = double(b[0]) - a[0], dy = double(b[1]) - a[1], dz = double(b[2]) - a[2];
  return std::sqrt(dx * dx + dy * dy + dz * dz);
}
}  // namespace

double PermModel::hair_artefact_share(const nn::Tensor& theta, const nn::Tensor& beta, const BetaRejection& rule) {
  if (!head_sdf_ || rule_roots_.empty()) throw std::logic_error("hair_artefact_share: call set_head() first");
  validate_beta_rejection(rule);
  FilterOptions bald_only;  // every strand with hair, short ones included: they are what is counted
  bald_only.min_length = 0.f;
  const PermOutput& o = generate(theta, beta, rule_roots_.data(), rule_roots_.size() / 3, bald_only);
  const SdfGrid& sdf = head_sdf_->grid();
  const Strands& st = o.strands;
  size_t bad = 0;
  for (size_t i = 0; i < st.num_strands(); ++i) {
    const float* p = st.strand(i);
    const size_t n = st.strand_size(i);
    double length = 0, longest = 0, curv = 0;
    bool inside = false;
    if (rule.max_curvature > 0)
      for (size_t q = 1; q + 1 < n; ++q) curv += curvature(p + 3 * (q - 1), p + 3 * q, p + 3 * (q + 1));
    const bool kinked = rule.max_curvature > 0 && n >= 3 && curv / double(n - 2) > double(rule.max_curvature) &&
                        (rule.kink_min_reach <= 0 || reach(p, p + 3 * (n - 1)) >= double(rule.kink_min_reach));
    for (size_t q = 1; q < n; ++q) {
      const float dx = p[3 * q] - p[3 * q - 3], dy = p[3 * q + 1] - p[3 * q - 2], dz = p[3 * q + 2] - p[3 * q - 1];
      const double seg = std::sqrt(double(dx) * dx + double(dy) * dy + double(dz) * dz);
      length += seg;
      longest = std::max(longest, seg);
      if (!inside && sdf.sample(p + 3 * q) < -rule.margin) inside = true;
    }
    const bool jump = n > 1 && longest > 5.0 * length / double(n - 1) && longest > 0.002;
    const bool finite = std::isfinite(length);
    if (!finite || inside || jump || kinked || length < double(rule.min_length)) ++bad;
  }
  return st.num_strands() ? double(bad) / double(st.num_strands()) : 0.0;
}

void PermModel::validate_beta_rejection(const BetaRejection& r) {
  if (!(r.max_share >= 0 && r.max_share < 1))
    throw std::invalid_argument("beta rejection: max_share must be in [0, 1) (got " + std::to_string(r.max_share) + ")");
  if (!(r.margin >= 0 && r.margin <= 0.05f))
    throw std::invalid_argument("beta rejection: margin must be in [0, 0.05] m (got " + std::to_string(r.margin) + ")");
  if (!(r.min_length >= 0 && r.min_length <= 0.5f))
    throw std::invalid_argument("beta rejection: min_length must be in [0, 0.5] m (got " + std::to_string(r.min_length) + ")");
  if (r.max_tries < 1 || r.max_tries > 1000)
    throw std::invalid_argument("beta rejection: max_tries must be in [1, 1000] (got " + std::to_string(r.max_tries) + ")");
  if (!(r.kink_min_reach >= 0 && r.kink_min_reach <= 0.5f))
    throw std::invalid_argument("beta rejection: kink_min_reach must be in [0, 0.5] m (got " +
                                std::to_string(r.kink_min_reach) + ")");
  if (!(r.max_curvature >= 0 && r.max_curvature <= 1e5f))
    throw std::invalid_argument("beta rejection: max_curvature must be in [0, 1e5] 1/m (got " +
                                std::to_string(r.max_curvature) + ")");
}

std::string PermModel::describe_spoilt(const BetaRejection& r) {
  char buf[160];
  std::snprintf(buf, sizeof buf, "shorter than %.1f cm, %.1f mm inside the head", 100 * r.min_length, 1000 * r.margin);
  std::string s = buf;
  if (r.max_curvature > 0) {
    std::snprintf(buf, sizeof buf, ", kinked (mean curvature above %.0f 1/m", r.max_curvature);
    s += buf;
    if (r.kink_min_reach > 0) {
      std::snprintf(buf, sizeof buf, ", reaching %.1f cm or more", 100 * r.kink_min_reach);
      s += buf;
    }
    s += ")";
  }
  return s + " or flung out";
}

void PermModel::set_beta_rejection(const BetaRejection* rule) {
  if (!rule) {
    beta_rejection_on_ = false;
    beta_rejection_ = BetaRejection{};
    return;
  }
  validate_beta_rejection(*rule);
  beta_rejection_ = *rule;
  beta_rejection_on_ = true;
}

nn::Tensor PermModel::draw_beta(nn::Rng& rng) {
  const int64_t wd = cfg_.residual.w_dim;
  nn::Tensor w({wd});
  rng.fill_normal(w);
  if (has_beta_prior()) {
    // w = mean_c + Σ_i z_i axes_c,i with z = the first k values of the same draw; the component c of a mixture
    // from the next value of the stream (one Gaussian draws nothing more, as before mixtures existed).
    const int k = beta_prior_components();
    size_t c = 0;
    if (beta_prior_weights_.size() > 1) {
      const double u = rng.uniform();
      double cum = 0;
      c = beta_prior_weights_.size() - 1;
      for (size_t i = 0; i + 1 < beta_prior_weights_.size(); ++i) {
        cum += beta_prior_weights_[i];
        if (u < cum) {
          c = i;
          break;
        }
      }
    }
    const float* mean = beta_prior_mean_.data() + c * size_t(wd);
    std::vector<double> acc(mean, mean + wd);
    for (int i = 0; i < k; ++i) {
      const double zi = w[i];
      const float* a = beta_prior_axes_.data() + (c * size_t(k) + size_t(i)) * size_t(wd);
      for (int64_t j = 0; j < wd; ++j) acc[size_t(j)] += zi * a[j];
    }
    for (int64_t j = 0; j < wd; ++j) w[j] = float(acc[size_t(j)]);
  }
  return to_wplus(w, cfg_.beta_ws(), cfg_.residual.w_dim, "sample_beta");
}

int PermModel::beta_prior_components() const {
  return beta_prior_mean_.empty() ? 0 : int(beta_prior_axes_.size() / beta_prior_mean_.size());
}

void PermModel::set_beta_prior(const std::vector<float>& mean, const std::vector<float>& axes) {
  set_beta_prior_mixture(mean.empty() && axes.empty() ? std::vector<float>{} : std::vector<float>{1.f}, mean, axes);
}

void PermModel::set_beta_prior_mixture(const std::vector<float>& weights, const std::vector<float>& means,
                                       const std::vector<float>& axes) {
  const size_t wd = size_t(cfg_.residual.w_dim);
  if (weights.empty() && means.empty() && axes.empty()) {
    beta_prior_mean_.clear();
    beta_prior_axes_.clear();
    beta_prior_weights_.clear();
    return;
  }
  const size_t K = weights.size();
  const std::string w = std::to_string(wd);
  if (K < 1 || K > size_t(kMaxBetaPriorMixture))
    throw std::invalid_argument("beta prior: weights must hold one value per component, 1 to " +
                                std::to_string(kMaxBetaPriorMixture) + " (got " + std::to_string(K) + ")");
  double sum = 0;
  for (float v : weights) {
    if (!(std::isfinite(v) && v > 0)) throw std::invalid_argument("beta prior: every component weight must be finite and > 0");
    sum += v;
  }
  if (means.size() != K * wd)
    throw std::invalid_argument("beta prior: mean has " + std::to_string(means.size()) + " values, expected " +
                                (K == 1 ? "w_dim = " + w : std::to_string(K) + " x w_dim = " + std::to_string(K * wd)));
  if (axes.empty() || axes.size() % (K * wd) != 0 || axes.size() / (K * wd) > wd)
    throw std::invalid_argument("beta prior: axes must be [" + (K == 1 ? std::string() : std::to_string(K) + ", ") +
                                "k, " + w + "] with 1 <= k <= " + w + " (got " + std::to_string(axes.size()) +
                                " values)");
  for (float v : means)
    if (!std::isfinite(v)) throw std::invalid_argument("beta prior: mean has a non-finite value");
  for (float v : axes)
    if (!std::isfinite(v)) throw std::invalid_argument("beta prior: axes have a non-finite value");
  beta_prior_mean_ = means;
  beta_prior_axes_ = axes;
  beta_prior_weights_.resize(K);
  for (size_t c = 0; c < K; ++c) beta_prior_weights_[c] = float(double(weights[c]) / sum);
}

std::pair<nn::Tensor, nn::Tensor> PermModel::sample(uint64_t seed, float psi, bool shared_draw) {
  if (!shared_draw) {
    nn::Tensor theta = sample_theta(seed, psi);
    nn::Tensor beta = sample_beta(seed, theta);
    return {std::move(theta), std::move(beta)};
  }
  if (seed > 0xffffffffull) throw std::invalid_argument("sample: shared_draw seeds must be in [0, 2^32) (numpy)");
  if (cfg_.guide.z_dim != cfg_.residual.w_dim)
    throw std::invalid_argument("sample: shared_draw needs z_dim == the residual w_dim");
  if (!std::isfinite(psi)) throw std::invalid_argument("sample: truncation psi must be finite");
  const std::vector<double> r = legacy_randn(uint32_t(seed), size_t(cfg_.guide.z_dim));
  nn::Tensor z({1, cfg_.guide.z_dim});
  for (size_t i = 0; i < r.size(); ++i) z[int64_t(i)] = float(r[i]);
  nn::Tensor theta = guide_->map(z, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  return {theta, to_wplus(z.reshape({cfg_.residual.w_dim}), cfg_.beta_ws(), cfg_.residual.w_dim, "beta")};
}

nn::Tensor PermModel::theta_wplus(const nn::Tensor& theta) const {
  return to_wplus(theta, cfg_.theta_ws(), cfg_.guide.w_dim, "theta");
}
nn::Tensor PermModel::beta_wplus(const nn::Tensor& beta) const {
  return to_wplus(beta, cfg_.beta_ws(), cfg_.residual.w_dim, "beta");
}

nn::Tensor PermModel::encode_beta(const nn::Tensor& residual, const nn::Tensor& mask) {
  const int r = cfg_.texture_resolution();
  residual.expect_shape({1, kResidualCoeffs, r, r}, "encode_beta: residual texture");
  mask.expect_shape({1, 1, r, r}, "encode_beta: mask");
  check_finite(residual, "encode_beta: residual texture");
  check_finite(mask, "encode_beta: mask");
  nn::Tensor x = encoder_input(residual, mask, residual_->mean, residual_->std_dev);
  EncoderOutput o = encoder_->forward(x);  // empty eps: w = μ
  return to_wplus(o.mu.reshape({cfg_.residual.w_dim}), cfg_.beta_ws(), cfg_.residual.w_dim, "beta");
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

  bool changed = false;
  const bool run_theta = !have_theta_ || !same_bits(th, theta_), run_beta = !have_beta_ || !same_bits(be, beta_);
  double ms_guide = 0, ms_superres = 0, ms_residual = 0;
  TextureOutput gt;
  // θ's branch (G then F) and β's (D) are independent until the decode.
  auto theta_branch = [&] {
    auto t0 = Clock::now();
    gt = guide_->synthesize(th.reshape({1, cfg_.theta_ws(), cfg_.guide.w_dim}));
    ms_guide = ms_since(t0);
    t0 = Clock::now();
    low_ = superres_->forward(gt.image, gt.mask);
    ms_superres = ms_since(t0);
  };
  auto beta_branch = [&] {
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
    compute_guide_strands();
    changed = true;
  };
  auto commit_beta = [&] {
    out_.timings_ms["residual"] = ms_residual;
    beta_ = be;
    have_beta_ = true;
    changed = true;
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
    std::vector<float> uvw(3 * n), uv(2 * n), uv_hat(2 * n);
    cartesian_to_spherical(roots, n, cfg_.centroid.data(), uvw.data());
    for (size_t i = 0; i < n; ++i) {
      uv[2 * i] = uvw[3 * i];
      uv[2 * i + 1] = uvw[3 * i + 1];
    }
    rescale_uv(uv.data(), n, cfg_.bounds, uv_hat.data());
    texels_.resize(n);
    guide_texel_of_root_.resize(n);
    const auto& knn = superres_->knn_index();
    const int k = cfg_.superres.knn;
    for (size_t i = 0; i < n; ++i) {
      const int col = uv_to_texel(uv_hat[2 * i], R), row = uv_to_texel(uv_hat[2 * i + 1], R);
      texels_[i] = row * R + col;
      guide_texel_of_root_[i] = int32_t(knn[size_t(texels_[i]) * k]);  // nearest guide texel (sorted knn)
    }
    have_roots_ = true;
    out_.timings_ms["roots"] = ms_since(t0);
    changed = true;
  }
  (void)changed;  // the decode below always reruns: it is cheap and filter options may differ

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
  std::vector<float> coeffs(m * kMaxCoeffs), croots(3 * m);
  const float* tex = out_.texture.data();
#pragma omp parallel for schedule(static) if (m > 4096)
  for (long long j = 0; j < (long long)m; ++j) {
    const int32_t i = cand[j], t = texels_[i];
    for (int c = 0; c < kMaxCoeffs; ++c) coeffs[j * kMaxCoeffs + c] = tex[c * RR + t];
    for (int d = 0; d < 3; ++d) croots[3 * j + d] = roots[3 * size_t(i) + d];
  }
  Strands s = Strands::uniform(m, kStrandSamples);
  codec_.decode_into(coeffs.data(), kMaxCoeffs, m, kMaxCoeffs, croots.data(), s.points.data());
  std::vector<uint8_t> keep(m, 1);
  if (filter.enabled && filter.min_length > 0) {
#pragma omp parallel for schedule(static) if (m > 4096)
    for (long long j = 0; j < (long long)m; ++j) {
      const float* p = s.points.data() + j * kStrandSamples * 3;
      double len = 0;
      for (int q = 1; q < kStrandSamples; ++q) {
        const float dx = p[3 * q] - p[3 * q - 3], dy = p[3 * q + 1] - p[3 * q - 2], dz = p[3 * q + 2] - p[3 * q - 1];
        len += std::sqrt(double(dx) * dx + double(dy) * dy + double(dz) * dz);
      }
      keep[j] = len >= filter.min_length;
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
  out_.strands = std::move(s);
  out_.report.kept = w;
  out_.timings_ms["decode"] = ms_since(t0);
  return out_;
}

std::pair<nn::Tensor, nn::Tensor> PermModel::backward(const float* grad_points, const nn::Tensor& grad_texture) {
  if (!have_theta_ || !have_beta_ || !have_roots_) throw std::logic_error("PermModel::backward: call generate() first");
  const int R = cfg_.texture_resolution();
  const int64_t RR = int64_t(R) * R;
  if (!grad_texture.empty()) grad_texture.expect_shape({1, kMaxCoeffs, R, R}, "backward: grad_texture");
  const size_t k = out_.kept.size();
  if (k && !grad_points) throw std::invalid_argument("backward: grad_points is null");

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

  nn::Tensor g_mask;
  nn::Tensor g_guide = superres_->backward(g_low, &g_mask);
  nn::Tensor g_theta = guide_->synthesize_backward(g_guide, g_mask);
  nn::Tensor g_beta = residual_->synthesize_backward(g_high, {});
  return {g_theta.reshape({cfg_.theta_ws(), cfg_.guide.w_dim}), g_beta.reshape({cfg_.beta_ws(), cfg_.residual.w_dim})};
}

// ---- numpy's legacy Gaussian stream --------------------------------------------------------------------------

namespace {
struct MT19937 {
  uint32_t key[624];
  int pos = 624;
  explicit MT19937(uint32_t seed) {
    key[0] = seed;
    for (int i = 1; i < 624; ++i) key[i] = 1812433253u * (key[i - 1] ^ (key[i - 1] >> 30)) + uint32_t(i);
  }
  uint32_t next() {
    if (pos == 624) {
      for (int i = 0; i < 624; ++i) {
        const uint32_t y = (key[i] & 0x80000000u) | (key[(i + 1) % 624] & 0x7fffffffu);
        key[i] = key[(i + 397) % 624] ^ (y >> 1) ^ ((y & 1u) ? 0x9908b0dfu : 0u);
      }
      pos = 0;
    }
    uint32_t y = key[pos++];
    y ^= y >> 11;
    y ^= (y << 7) & 0x9d2c5680u;
    y ^= (y << 15) & 0xefc60000u;
    y ^= y >> 18;
    return y;
  }
  double next_double() {  // 53-bit, as numpy's legacy random_sample
    const uint32_t a = next() >> 5, b = next() >> 6;
    return (a * 67108864.0 + b) / 9007199254740992.0;
  }
};
}  // namespace

std::vector<double> legacy_randn(uint32_t seed, size_t n) {
  MT19937 mt(seed);
  std::vector<double> out(n);
  bool has = false;
  double spare = 0;
  for (size_t i = 0; i < n; ++i) {
    if (has) {
      out[i] = spare;
      has = false;
      continue;
    }
    double x1, x2, r2;
    do {
      x1 = 2.0 * mt.next_double() - 1.0;
      x2 = 2.0 * mt.next_double() - 1.0;
      // Two separately rounded products, as numpy computes them (no fused multiply-add).
      volatile double p1 = x1 * x1, p2 = x2 * x2;
      r2 = p1 + p2;
    } while (r2 >= 1.0 || r2 == 0.0);
    const double f = std::sqrt(-2.0 * std::log(r2) / r2);
    spare = f * x1;
    has = true;
    out[i] = f * x2;
  }
  return out;
}

}  // namespace perm::model
