// Shared pieces of the network trainers: training pools, batches, channel statistics, checkpoints of network
// state, the loss CSV and progress, the L_geo term on texels.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

#include "perm/model/perm_networks.h"
#include "perm/codec.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "trainer_detail.h"

namespace perm::train {

namespace fs = std::filesystem;

// ---- pools ---------------------------------------------------------------------------------------------------

static void check_pool_texture(const GeometryTexture& t, int resolution, const std::string& what) {
  if (t.channels != kMaxCoeffs)
    throw std::invalid_argument(what + ": " + std::to_string(t.channels) + " channels, expected " +
                                std::to_string(kMaxCoeffs) + " (a texture made with a 64-coefficient codec)");
  if (t.height != resolution || t.width != resolution)
    throw std::invalid_argument(what + ": resolution " + std::to_string(t.height) + "x" + std::to_string(t.width) +
                                ", expected " + std::to_string(resolution) + "x" + std::to_string(resolution) +
                                " (the model's texture resolution)");
  if (t.coeffs.size() != size_t(t.channels) * t.height * t.width || t.mask.size() != size_t(t.height) * t.width)
    throw std::invalid_argument(what + ": coefficient or mask array of the wrong size");
  for (float v : t.coeffs)
    if (!std::isfinite(v)) throw std::invalid_argument(what + ": non-finite coefficient");
}

TrainingPool TrainingPool::from_textures(std::vector<GeometryTexture> textures) {
  if (textures.empty()) throw std::invalid_argument("training pool: no textures");
  TrainingPool p;
  p.resolution_ = textures[0].height;
  for (size_t i = 0; i < textures.size(); ++i)
    check_pool_texture(textures[i], p.resolution_, "training pool texture " + std::to_string(i));
  p.textures_ = std::move(textures);
  return p;
}

TrainingPool TrainingPool::from_dir(const std::string& dir, int resolution) {
  TrainingPool p;
  p.files_ = list_texture_files(dir);
  p.resolution_ = resolution;
  for (const auto& f : p.files_) check_pool_texture(read_texture(f), resolution, f);
  return p;
}

GeometryTexture TrainingPool::get(size_t i) const {
  if (i >= size()) throw std::out_of_range("training pool: item " + std::to_string(i) + " of " + std::to_string(size()));
  if (files_.empty()) return textures_[i];
  GeometryTexture t = read_texture(files_[i]);
  check_pool_texture(t, resolution_, files_[i]);
  return t;
}

std::vector<GeometryTexture> groom_textures(const Head& head, const StrandCodec& codec, int resolution, uint64_t first,
                                            size_t count, bool held_out) {
  GroomTextureSource src(head, codec, resolution, held_out);
  std::vector<GeometryTexture> out;
  out.reserve(count);
  for (size_t i = 0; i < count; ++i) out.push_back(src.texture(first + i));
  return out;
}

TrainingPool groom_pool(const std::string& dir, const Head& head, const StrandCodec& codec, int resolution,
                        size_t count, const ItemCallback& callback) {
  if (count == 0) throw std::invalid_argument("groom pool: count must be >= 1");
  fs::create_directories(dir);
  GroomTextureSource src(head, codec, resolution, false);
  build_texture_pool(dir, src, 0, count, callback);
  // Only the files of seeds 0..count-1 (a larger earlier pool in the same folder is ignored).
  TrainingPool p;
  p.resolution_ = resolution;
  std::vector<std::string> all = list_texture_files(dir);
  for (uint64_t i = 0; i < count; ++i) {
    const std::string want = "texture_" + std::to_string(src.seed(i)) + ".safetensors";
    auto it = std::find_if(all.begin(), all.end(), [&](const std::string& f) { return fs::path(f).filename() == want; });
    if (it == all.end()) throw std::runtime_error(dir + ": pool file " + want + " missing after building the pool");
    p.files_.push_back(*it);
  }
  for (const auto& f : p.files_) check_pool_texture(read_texture(f), resolution, f);
  return p;
}

ChannelStats channel_stats(const TrainingPool& pool, size_t max_items) {
  const size_t n = std::min(pool.size(), std::max<size_t>(max_items, 1));
  std::vector<double> s(kMaxCoeffs, 0.0), s2(kMaxCoeffs, 0.0);
  double count = 0;
  for (size_t j = 0; j < n; ++j) {
    const GeometryTexture t = pool.get(j * pool.size() / n);
    const size_t hw = size_t(t.height) * t.width;
    for (int c = 0; c < kMaxCoeffs; ++c) {
      double a = 0, b = 0;
      const float* p = t.coeffs.data() + c * hw;
      for (size_t i = 0; i < hw; ++i) {
        a += p[i];
        b += double(p[i]) * p[i];
      }
      s[c] += a;
      s2[c] += b;
    }
    count += double(hw);
  }
  ChannelStats st;
  st.mean.resize(kMaxCoeffs);
  st.std.resize(kMaxCoeffs);
  for (int c = 0; c < kMaxCoeffs; ++c) {
    const double m = s[c] / count, var = std::max(0.0, s2[c] / count - m * m);
    st.mean[c] = float(m);
    st.std[c] = var > 0 ? float(std::sqrt(var)) : 1.f;
    if (!(st.std[c] > 1e-12f)) st.std[c] = 1.f;
  }
  return st;
}

std::vector<size_t> batch_indices(uint64_t seed, uint64_t step, size_t batch, size_t pool_size) {
  nn::Rng rng = detail::step_rng(seed, step, 1);
  std::vector<size_t> out(batch);
  for (auto& i : out) i = size_t(rng.next_u64() % pool_size);
  return out;
}

TextureBatch make_batch(const TrainingPool& pool, const std::vector<size_t>& indices, int g) {
  const int R = pool.resolution();
  const int64_t B = int64_t(indices.size()), RR = int64_t(R) * R, gg = int64_t(g) * g;
  if (g < 1 || g > R) throw std::invalid_argument("make_batch: guide resolution " + std::to_string(g) + " not in [1, R]");
  TextureBatch b;
  b.guide = nn::Tensor({B, kGuideCoeffs, g, g});
  b.guide_mask = nn::Tensor({B, 1, g, g});
  b.low = nn::Tensor({B, kGuideCoeffs, R, R});
  b.residual = nn::Tensor({B, kResidualCoeffs, R, R});
  b.mask = nn::Tensor({B, 1, R, R});
  for (int64_t n = 0; n < B; ++n) {
    b.items.push_back(pool.get(indices[n]));
    const GeometryTexture& t = b.items.back();
    std::copy(t.coeffs.begin(), t.coeffs.begin() + kGuideCoeffs * RR, b.low.data() + n * kGuideCoeffs * RR);
    std::copy(t.coeffs.begin() + kGuideCoeffs * RR, t.coeffs.end(), b.residual.data() + n * kResidualCoeffs * RR);
    for (int64_t i = 0; i < RR; ++i) b.mask[n * RR + i] = float(t.mask[i]);
    for (int h = 0; h < g; ++h)
      for (int w = 0; w < g; ++w) {
        const int64_t src = int64_t(h * R / g) * R + (w * R / g);  // nearest downsample (§5.7 end)
        for (int c = 0; c < kGuideCoeffs; ++c) b.guide[(n * kGuideCoeffs + c) * gg + h * g + w] = t.coeffs[c * RR + src];
        b.guide_mask[n * gg + h * g + w] = float(t.mask[src]);
      }
  }
  return b;
}

double TrainResult::mean_first(const std::string& name, size_t n) const {
  auto it = std::find(loss_names.begin(), loss_names.end(), name);
  if (it == loss_names.end() || losses.empty()) throw std::invalid_argument("TrainResult: no column '" + name + "'");
  const size_t c = size_t(it - loss_names.begin()), m = std::min(n, losses.size());
  double s = 0;
  for (size_t i = 0; i < m; ++i) s += losses[i][c];
  return s / double(m);
}
double TrainResult::mean_last(const std::string& name, size_t n) const {
  auto it = std::find(loss_names.begin(), loss_names.end(), name);
  if (it == loss_names.end() || losses.empty()) throw std::invalid_argument("TrainResult: no column '" + name + "'");
  const size_t c = size_t(it - loss_names.begin()), m = std::min(n, losses.size());
  double s = 0;
  for (size_t i = losses.size() - m; i < losses.size(); ++i) s += losses[i][c];
  return s / double(m);
}

model::DiscriminatorConfig discriminator_config(const model::PermConfig& config) {
  model::DiscriminatorConfig d;
  d.img_resolution = config.guide_resolution();
  d.texture_channels = kGuideCoeffs;
  d.channel_base = config.guide.channel_base;
  d.channel_max = config.guide.channel_max;
  d.mbstd_group = 4;
  return d;
}

void init_for_training(model::PermModel& model, const ChannelStats& st) {
  if (st.mean.size() != size_t(kMaxCoeffs) || st.std.size() != size_t(kMaxCoeffs))
    throw std::invalid_argument("init_for_training: channel statistics must have 64 entries");
  nn::FullyConnected& fc = model::PermNetworks::guide(model).decoder.fc2;  // [C+1, hidden]: row 0 mask logit, rows 1..C coefficients
  for (int c = 0; c < kGuideCoeffs; ++c) {
    for (int j = 0; j < fc.in_features; ++j) fc.weight.value[(c + 1) * fc.in_features + j] *= st.std[c];
    fc.bias.value[c + 1] = st.mean[c] / fc.lr_mul;
  }
  nn::Conv2d& out = model::PermNetworks::superres(model).backbone.outc;  // [knn + 10, Cin, 1, 1]
  const int knn = model.config().superres.knn;
  for (int o = 0; o < out.out_channels; ++o) {
    for (int i = 0; i < out.in_channels; ++i) out.weight.value[o * out.in_channels + i] *= 0.01f;
    out.bias.value[o] = o < knn ? 1.f / float(knn) : 0.f;
  }
  // The residual decoder starts at the channel means (coefficients = 0·std + mean; mask 0.5): its PCA head's
  // output layer is zero. From torch's init the head emits ~±2 std of noise per texel, the first steps shrink
  // every path to remove it, and the decoder settles on the per-channel median with β cut off (measured on 4
  // textures with fixed distinct β: the output spread between items fell from 2.0 to 5e-4 std in 160 steps,
  // L1 stuck at the median's 0.45; from zero it fell to 0.35 with a spread of 0.3 and still learning).
  nn::FullyConnected& rfc = model::PermNetworks::residual(model).decoder.fc2;
  rfc.weight.value.zero();
  rfc.bias.value.zero();
  model.invalidate();
}

// ---- detail ------------------------------------------------------------------------------------------------

namespace detail {

GuideCache guide_cache(const TrainingPool& pool, int g) {
  GuideCache c;
  c.g = g;
  c.size = pool.size();
  const size_t gg = size_t(g) * g;
  c.guide.resize(c.size * kGuideCoeffs * gg);
  c.mask.resize(c.size * gg);
  for (size_t i = 0; i < c.size; ++i) {
    const TextureBatch b = make_batch(pool, {i}, g);
    std::copy(b.guide.data(), b.guide.data() + kGuideCoeffs * gg, c.guide.begin() + i * kGuideCoeffs * gg);
    std::copy(b.guide_mask.data(), b.guide_mask.data() + gg, c.mask.begin() + i * gg);
  }
  return c;
}

TextureBatch guide_batch(const GuideCache& c, const std::vector<size_t>& indices) {
  const int64_t B = int64_t(indices.size()), gg = int64_t(c.g) * c.g;
  TextureBatch b;
  b.guide = nn::Tensor({B, kGuideCoeffs, c.g, c.g});
  b.guide_mask = nn::Tensor({B, 1, c.g, c.g});
  for (int64_t n = 0; n < B; ++n) {
    const size_t i = indices[size_t(n)];
    if (i >= c.size) throw std::out_of_range("guide_batch: item " + std::to_string(i) + " of a pool of " + std::to_string(c.size));
    std::copy(c.guide.begin() + int64_t(i) * kGuideCoeffs * gg, c.guide.begin() + (int64_t(i) + 1) * kGuideCoeffs * gg,
              b.guide.data() + n * kGuideCoeffs * gg);
    std::copy(c.mask.begin() + int64_t(i) * gg, c.mask.begin() + (int64_t(i) + 1) * gg, b.guide_mask.data() + n * gg);
  }
  return b;
}

nn::Rng step_rng(uint64_t seed, uint64_t step, uint64_t stream) {
  uint64_t z = seed * 0x9E3779B97F4A7C15ull ^ (step + 1) * 0xBF58476D1CE4E5B9ull ^ (stream + 7) * 0x94D049BB133111EBull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return nn::Rng(z ^ (z >> 31));
}

float unit_scale(const TrainerOptions& o, const StrandCodec& codec) {
  if (o.unit_scale > 0) return o.unit_scale;
  const std::string& u = codec.info().units;
  if (u == "cm") return 1.f;
  if (u == "mm") return 0.1f;
  return 100.f;  // metres (ours)
}

static perm::Tensor to_file(const nn::Tensor& t) {
  return perm::Tensor::from<float>(std::vector<float>(t.begin(), t.end()), t.shape());
}
static void from_file(const Checkpoint& ck, const std::string& file, const std::string& name, nn::Tensor& dst) {
  auto it = ck.tensors.find(name);
  if (it == ck.tensors.end()) throw std::invalid_argument(file + ": checkpoint has no tensor '" + name + "'");
  if (it->second.dtype != DType::F32 || it->second.shape != dst.shape())
    throw std::invalid_argument(file + ": tensor '" + name + "' has shape " + nn::shape_str(it->second.shape) +
                                ", the network expects " + nn::shape_str(dst.shape()) +
                                " (a checkpoint of another configuration?)");
  std::vector<float> v = it->second.as<float>(name);
  std::copy(v.begin(), v.end(), dst.begin());
}

void save_state(Checkpoint& ck, const std::string& prefix, const std::vector<nn::NamedParameter>& params,
                const std::vector<nn::NamedBuffer>& buffers, nn::Adam* adam) {
  for (const auto& p : params) ck.tensors[prefix + "p." + p.name] = to_file(p.param->value);
  for (const auto& b : buffers) ck.tensors[prefix + "b." + b.name] = to_file(*b.buffer);
  if (adam) {
    for (size_t i = 0; i < params.size(); ++i) {
      ck.tensors[prefix + "m." + params[i].name] = to_file(adam->exp_avg()[i]);
      ck.tensors[prefix + "v." + params[i].name] = to_file(adam->exp_avg_sq()[i]);
    }
    ck.tensors[prefix + "adam_t"] = perm::Tensor::from<int64_t>({adam->steps()}, {});
  }
}

void load_state(const Checkpoint& ck, const std::string& file, const std::string& prefix,
                const std::vector<nn::NamedParameter>& params, const std::vector<nn::NamedBuffer>& buffers,
                nn::Adam* adam) {
  for (const auto& p : params) from_file(ck, file, prefix + "p." + p.name, p.param->value);
  for (const auto& b : buffers) from_file(ck, file, prefix + "b." + b.name, *b.buffer);
  if (adam) {
    for (size_t i = 0; i < params.size(); ++i) {
      from_file(ck, file, prefix + "m." + params[i].name, adam->exp_avg()[i]);
      from_file(ck, file, prefix + "v." + params[i].name, adam->exp_avg_sq()[i]);
    }
    auto it = ck.tensors.find(prefix + "adam_t");
    if (it == ck.tensors.end()) throw std::invalid_argument(file + ": checkpoint has no tensor '" + prefix + "adam_t'");
    adam->set_steps(it->second.as<int64_t>(prefix + "adam_t").at(0));
  }
}

size_t components_for_share(const std::vector<double>& lambdas, double total, double share) {
  double acc = 0;
  size_t k = 0;
  while (k < lambdas.size() && acc < share * total) acc += lambdas[k++];
  return k;
}

void require_weight(const std::string& what, float value) {
  if (!(value >= 0) || !std::isfinite(value)) throw std::invalid_argument(what + " must be a finite number >= 0");
}

void check_options(const std::string& trainer, const TrainerOptions& o, const TrainingPool& pool,
                   const model::PermModel& model) {
  const std::string w = "train " + trainer + ": ";
  if (o.steps < 1) throw std::invalid_argument(w + "steps must be >= 1 (got 0)");
  if (o.batch < 1 || o.batch > 256) throw std::invalid_argument(w + "batch must be in [1, 256]");
  if (!(o.lr > 0) || !std::isfinite(o.lr)) throw std::invalid_argument(w + "lr must be > 0");
  if (!(o.adam_beta1 >= 0 && o.adam_beta1 < 1)) throw std::invalid_argument(w + "adam_beta1 must be in [0, 1)");
  if (o.geo_strands < 1) throw std::invalid_argument(w + "geo_strands must be >= 1");
  if (pool.size() == 0) throw std::invalid_argument(w + "the training pool is empty");
  if (model.codec().num_coeffs() != kMaxCoeffs)
    throw std::invalid_argument(w + "the model has no codec (init or load it first)");
  if (pool.resolution() != model.config().texture_resolution())
    throw std::invalid_argument(w + "pool textures are " + std::to_string(pool.resolution()) + "², the " +
                                model.config().name + " configuration needs " +
                                std::to_string(model.config().texture_resolution()) + "²");
}

Run::Run(const std::string& trainer, const TrainerOptions& options, std::vector<std::string> names)
    : trainer_(trainer), opt_(options) {
  result_.trainer = trainer;
  result_.loss_names = std::move(names);
  end_ = options.steps;
}

bool Run::find_checkpoint(Checkpoint& ck, std::string& file) {
  if (opt_.dir.empty() || !opt_.resume || !fs::exists(opt_.dir)) return false;
  file = latest_checkpoint(opt_.dir, trainer_);
  if (file.empty()) return false;
  ck = read_checkpoint(file);
  return true;
}

void Run::begin(uint64_t start) {
  start_ = start;
  result_.first_step = result_.last_step = start;
  if (opt_.stop_after) end_ = std::min<uint64_t>(opt_.steps, start + opt_.stop_after);
  if (!opt_.dir.empty()) {
    fs::create_directories(opt_.dir);
    const std::string path = opt_.dir + "/" + trainer_ + "_losses.csv";
    // Keep the rows of steps <= start (a resumed run rewrites what the interrupted one logged after it).
    std::vector<std::string> keep;
    if (start > 0) {
      std::ifstream in(path);
      std::string line;
      std::getline(in, line);
      while (std::getline(in, line)) {
        if (line.empty()) continue;
        if (std::strtoull(line.c_str(), nullptr, 10) <= start) keep.push_back(line);
      }
    }
    csv_.open(path, std::ios::trunc);
    if (!csv_) throw std::runtime_error(path + ": cannot write the loss log");
    csv_ << "step";
    for (const auto& n : result_.loss_names) csv_ << "," << n;
    csv_ << ",seconds\n";
    // Rows logged before a loss column was added get empty fields for it (before the last, "seconds").
    const size_t fields = result_.loss_names.size() + 2;
    for (auto& l : keep) {
      const size_t have = size_t(std::count(l.begin(), l.end(), ',')) + 1;
      if (have < fields) {
        const size_t last = l.rfind(',');
        if (last != std::string::npos) l.insert(last, std::string(fields - have, ','));
      }
      csv_ << l << "\n";
    }
    csv_.flush();
  }
  if (opt_.progress) line_ = std::make_unique<ProgressLine>(end_ - start_, "items");
  t0_ = std::chrono::steady_clock::now();
}

void Run::record(uint64_t step, const std::vector<double>& losses, double items_done) {
  result_.losses.push_back(losses);
  result_.last_step = step;
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  if (csv_.is_open()) {
    char buf[64];
    csv_ << step;
    for (double v : losses) {
      std::snprintf(buf, sizeof(buf), ",%.7g", v);
      csv_ << buf;
    }
    std::snprintf(buf, sizeof(buf), ",%.3f\n", secs);
    csv_ << buf;
  }
  if (line_) {
    std::vector<std::pair<std::string, double>> l;
    for (size_t i = 0; i < losses.size() && i < 4; ++i) l.emplace_back(result_.loss_names[i], losses[i]);
    line_->print(step - start_, l, items_done);
  }
}

bool Run::checkpoint_due(uint64_t step) const {
  if (opt_.dir.empty()) return false;
  return step == end_ || (opt_.checkpoint_every && step % opt_.checkpoint_every == 0);
}

void Run::write(uint64_t step, Checkpoint ck) {
  ck.step = step;
  nlohmann::json st;
  st["trainer"] = trainer_;
  st["step"] = step;
  st["seed"] = opt_.seed;
  st["steps"] = opt_.steps;
  st["batch"] = opt_.batch;
  st["lr"] = opt_.lr;
  ck.state_json = st.dump();
  write_checkpoint(checkpoint_path(opt_.dir, trainer_, step), ck);
  prune_checkpoints(opt_.dir, trainer_, std::max<size_t>(opt_.keep_checkpoints, 1));
  if (csv_.is_open()) csv_.flush();
}

bool Run::snapshot_due(uint64_t step) const {
  return !opt_.dir.empty() && opt_.snapshot_every && (step % opt_.snapshot_every == 0 || step == end_);
}
std::string Run::snapshot_path(uint64_t step) const {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "_%08llu.png", (unsigned long long)step);
  return opt_.dir + "/" + trainer_ + buf;
}

TrainResult Run::finish() {
  result_.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  if (line_) std::fprintf(stderr, "\n");
  if (csv_.is_open()) csv_.close();
  return result_;
}

std::vector<std::vector<int32_t>> sample_hair_texels(const TextureBatch& batch, int per_item, nn::Rng& rng) {
  std::vector<std::vector<int32_t>> out(batch.items.size());
  for (size_t n = 0; n < batch.items.size(); ++n) {
    const auto& m = batch.items[n].mask;
    std::vector<int32_t> hair;
    for (size_t i = 0; i < m.size(); ++i)
      if (m[i]) hair.push_back(int32_t(i));
    // Partial Fisher-Yates: the first per_item entries become a uniform sample without replacement.
    const size_t k = std::min(hair.size(), size_t(per_item));
    for (size_t i = 0; i < k; ++i) std::swap(hair[i], hair[i + size_t(rng.next_u64() % (hair.size() - i))]);
    hair.resize(k);
    std::sort(hair.begin(), hair.end());
    out[n] = std::move(hair);
  }
  return out;
}

GeoTerm geo_term(const StrandCodec& codec, int k, const nn::Tensor& pred, const nn::Tensor& target,
                 const std::vector<std::vector<int32_t>>& texels, float scale, float weight, nn::Tensor* grad_pred,
                 const GeoWeights& terms) {
  const int64_t B = pred.dim(0), RR = pred.dim(2) * pred.dim(3);
  size_t n = 0;
  for (const auto& t : texels) n += t.size();
  GeoTerm out;
  if (n == 0) return out;
  std::vector<float> cp(n * k), ct(n * k);
  {
    size_t j = 0;
    for (int64_t b = 0; b < B; ++b)
      for (int32_t t : texels[b]) {
        for (int c = 0; c < k; ++c) {
          cp[j * k + c] = pred[(b * k + c) * RR + t];
          ct[j * k + c] = target[(b * k + c) * RR + t];
        }
        ++j;
      }
  }
  Strands sp = Strands::uniform(n, kStrandSamples), st = Strands::uniform(n, kStrandSamples);
  codec.decode_into(cp.data(), k, n, k, nullptr, sp.points.data());
  codec.decode_into(ct.data(), k, n, k, nullptr, st.points.data());
  double dist = 0;
  for (size_t i = 0; i < n * kStrandSamples; ++i) {
    const float* a = sp.points.data() + 3 * i;
    const float* b = st.points.data() + 3 * i;
    dist += std::sqrt(double(a[0] - b[0]) * (a[0] - b[0]) + double(a[1] - b[1]) * (a[1] - b[1]) +
                      double(a[2] - b[2]) * (a[2] - b[2]));
  }
  out.pos_error = dist / double(n * kStrandSamples);
  for (auto& v : sp.points) v *= scale;
  for (auto& v : st.points) v *= scale;
  std::vector<float> g(grad_pred ? sp.points.size() : 0);
  out.loss = geo_loss(sp, st, grad_pred ? g.data() : nullptr, terms);
  if (grad_pred) {
    // d/dc = scale · weight · (d L / d points[1..99]) · Dᵀ (rows 0..k-1 of the decode basis).
    using Map = Eigen::Map<const RowMatrixXf, 0, Eigen::OuterStride<>>;
    Map G(g.data() + 3, Eigen::Index(n), kSpatialSize, Eigen::OuterStride<>(kStrandSamples * 3));
    const RowMatrixXf gc = (G * codec.decode_basis().topRows(k).transpose()) * (scale * weight);
    size_t j = 0;
    for (int64_t b = 0; b < B; ++b)
      for (int32_t t : texels[b]) {
        for (int c = 0; c < k; ++c) (*grad_pred)[(b * k + c) * RR + t] += gc(Eigen::Index(j), c);
        ++j;
      }
  }
  return out;
}

GeometryTexture to_texture(const nn::Tensor& coeffs, const nn::Tensor& mask, int n) {
  GeometryTexture t;
  t.channels = int(coeffs.dim(1));
  t.height = int(coeffs.dim(2));
  t.width = int(coeffs.dim(3));
  const size_t hw = size_t(t.height) * t.width, sz = t.channels * hw;
  t.coeffs.assign(coeffs.data() + n * sz, coeffs.data() + (n + 1) * sz);
  t.mask.assign(hw, 1);
  if (!mask.empty() && mask.dim(2) == t.height)
    for (size_t i = 0; i < hw; ++i) t.mask[i] = mask[n * hw + i] > 0.5f;
  return t;
}

nn::Tensor broadcast_ws(const nn::Tensor& w, int num_ws) {
  const int64_t N = w.dim(0), D = w.dim(1);
  nn::Tensor ws({N, num_ws, D});
  for (int64_t n = 0; n < N; ++n)
    for (int i = 0; i < num_ws; ++i) std::copy(w.data() + n * D, w.data() + (n + 1) * D, ws.data() + (n * num_ws + i) * D);
  return ws;
}

nn::Tensor sum_ws(const nn::Tensor& g) {
  const int64_t N = g.dim(0), W = g.dim(1), D = g.dim(2);
  nn::Tensor out = nn::Tensor::zeros({N, D});
  for (int64_t n = 0; n < N; ++n)
    for (int64_t i = 0; i < W; ++i)
      for (int64_t d = 0; d < D; ++d) out[n * D + d] += g[(n * W + i) * D + d];
  return out;
}

}  // namespace detail

LossLogSummary summarise_loss_log(const std::string& path, size_t tail, uint64_t up_to_step) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error(path + ": cannot open the loss log");
  auto split = [](const std::string& line) {
    std::vector<std::string> f;
    size_t a = 0;
    for (;;) {
      const size_t b = line.find(',', a);
      f.push_back(line.substr(a, b == std::string::npos ? std::string::npos : b - a));
      if (b == std::string::npos) break;
      a = b + 1;
    }
    return f;
  };
  std::string line;
  if (!std::getline(in, line)) throw std::runtime_error(path + ": empty loss log");
  const std::vector<std::string> head = split(line);
  if (head.size() < 2 || head.front() != "step" || head.back() != "seconds")
    throw std::runtime_error(path + ": not a loss log (expected a header 'step,...,seconds')");
  std::vector<std::vector<std::string>> rows;
  LossLogSummary s;
  double prev = -1;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    std::vector<std::string> f = split(line);
    if (f.size() != head.size())
      throw std::runtime_error(path + ": row " + std::to_string(rows.size() + 1) + " has " + std::to_string(f.size()) +
                               " fields, the header " + std::to_string(head.size()));
    const uint64_t step = std::strtoull(f.front().c_str(), nullptr, 10);
    if (step > up_to_step) continue;
    const double secs = std::strtod(f.back().c_str(), nullptr);
    if (prev >= 0 && secs < prev) s.seconds += prev;  // a resumed run restarted the clock
    prev = secs;
    s.last_step = step;
    rows.push_back(std::move(f));
  }
  if (prev >= 0) s.seconds += prev;
  s.rows = rows.size();
  const size_t first = rows.size() > tail ? rows.size() - tail : 0;
  for (size_t c = 1; c + 1 < head.size(); ++c) {
    double sum = 0;
    size_t n = 0;
    for (size_t r = first; r < rows.size(); ++r)
      if (!rows[r][c].empty()) sum += std::strtod(rows[r][c].c_str(), nullptr), ++n;
    if (n) s.final_mean[head[c]] = sum / double(n);
  }
  return s;
}

}  // namespace perm::train
