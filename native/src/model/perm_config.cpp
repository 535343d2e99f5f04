// PermConfig: the named configurations, consistency checks and the JSON of a model file's "config" entry.
#include <cmath>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "perm/model/perm.h"

namespace perm::model {
namespace {

using json = nlohmann::json;

[[noreturn]] void fail(const std::string& what, const std::string& msg) {
  throw std::invalid_argument(what + ": " + msg);
}

json stylegan_json(const StyleGanConfig& c) {
  return {{"z_dim", c.z_dim},
          {"w_dim", c.w_dim},
          {"mapping_layers", c.mapping_layers},
          {"mapping_lr_mul", c.mapping_lr_mul},
          {"img_resolution", c.img_resolution},
          {"img_channels", c.img_channels},
          {"channel_base", c.channel_base},
          {"channel_max", c.channel_max},
          {"affine", c.affine == AffineKind::StyleSplit ? "stylesplit" : "classic"},
          {"decoder_hidden", c.decoder_hidden}};
}

// Typed field access with errors naming the path ("config.guide.w_dim: expected an integer").
template <class T>
T field(const json& j, const std::string& key, const std::string& path) {
  if (!j.is_object()) fail(path, "expected a JSON object");
  auto it = j.find(key);
  if (it == j.end()) fail(path + "." + key, "missing");
  try {
    if constexpr (std::is_same_v<T, int>) {
      if (!it->is_number_integer()) throw std::invalid_argument("");
      const auto v = it->get<int64_t>();
      if (v < -(1 << 30) || v > (1 << 30)) throw std::invalid_argument("");
      return int(v);
    } else if constexpr (std::is_same_v<T, float>) {
      if (!it->is_number()) throw std::invalid_argument("");
      const double v = it->get<double>();
      if (!std::isfinite(v)) throw std::invalid_argument("");
      return float(v);
    } else {
      if (!it->is_string()) throw std::invalid_argument("");
      return it->get<std::string>();
    }
  } catch (const std::exception&) {
    fail(path + "." + key, std::is_same_v<T, std::string> ? "expected a string"
                           : std::is_same_v<T, int>       ? "expected an integer"
                                                          : "expected a finite number");
  }
}

StyleGanConfig stylegan_from(const json& j, const std::string& path) {
  StyleGanConfig c;
  c.z_dim = field<int>(j, "z_dim", path);
  c.w_dim = field<int>(j, "w_dim", path);
  c.mapping_layers = field<int>(j, "mapping_layers", path);
  c.mapping_lr_mul = field<float>(j, "mapping_lr_mul", path);
  c.img_resolution = field<int>(j, "img_resolution", path);
  c.img_channels = field<int>(j, "img_channels", path);
  c.channel_base = field<int>(j, "channel_base", path);
  c.channel_max = field<int>(j, "channel_max", path);
  const std::string a = field<std::string>(j, "affine", path);
  if (a == "stylesplit")
    c.affine = AffineKind::StyleSplit;
  else if (a == "classic")
    c.affine = AffineKind::Classic;
  else
    fail(path + ".affine", "'" + a + "', expected \"stylesplit\" or \"classic\"");
  c.decoder_hidden = field<int>(j, "decoder_hidden", path);
  return c;
}

bool is_pow2(int v) { return v >= 4 && (v & (v - 1)) == 0; }

}  // namespace

void PermConfig::validate(const std::string& what) const {
  guide.validate(what + ".guide");
  residual.validate(what + ".residual");
  if (guide.mapping_layers < 1) fail(what + ".guide.mapping_layers", "the guide generator needs a mapping network");
  if (residual.mapping_layers != 0) fail(what + ".residual.mapping_layers", "must be 0 (β is given in W)");
  if (guide.img_channels != kGuideCoeffs)
    fail(what + ".guide.img_channels", std::to_string(guide.img_channels) + ", expected " + std::to_string(kGuideCoeffs));
  if (residual.img_channels != kResidualCoeffs)
    fail(what + ".residual.img_channels",
         std::to_string(residual.img_channels) + ", expected " + std::to_string(kResidualCoeffs));
  if (superres.guide_channels != kGuideCoeffs)
    fail(what + ".superres.guide_channels", "expected " + std::to_string(kGuideCoeffs));
  if (superres.guide_resolution != guide.img_resolution)
    fail(what + ".superres.guide_resolution", "must equal guide.img_resolution (" +
                                                  std::to_string(guide.img_resolution) + ")");
  if (superres.resolution != residual.img_resolution)
    fail(what + ".superres.resolution", "must equal residual.img_resolution (" +
                                            std::to_string(residual.img_resolution) + ")");
  if (!is_pow2(superres.resolution) || superres.resolution < 16 || superres.resolution < superres.guide_resolution)
    fail(what + ".superres.resolution", "must be a power of two >= 16 and >= the guide resolution");
  if (superres.knn < 1 || superres.knn > 16) fail(what + ".superres.knn", "expected 1..16");
  if (superres.base_channels < 1 || superres.base_channels > 1024)
    fail(what + ".superres.base_channels", "expected 1..1024");
  if (encoder.in_channels != kResidualCoeffs + 1)
    fail(what + ".encoder.in_channels", "expected " + std::to_string(kResidualCoeffs + 1));
  if (encoder.w_dim != residual.w_dim) fail(what + ".encoder.w_dim", "must equal residual.w_dim");
  if (encoder.channels.empty() || encoder.channels.size() > 8) fail(what + ".encoder.channels", "expected 1..8 entries");
  for (int c : encoder.channels)
    if (c < 1 || c > 4096) fail(what + ".encoder.channels", "entries must be in 1..4096");
  if (encoder.embed_channels < 1 || encoder.embed_channels > 4096) fail(what + ".encoder.embed_channels", "expected 1..4096");
  if (encoder.pool < 1 || (residual.img_resolution >> encoder.channels.size()) < encoder.pool)
    fail(what + ".encoder.pool", "the encoder's output (resolution / 2^levels) must be at least pool wide");
  if (encoder.se_reduction < 1) fail(what + ".encoder.se_reduction", "expected >= 1");
  if (!(encoder.fc_lr_mul > 0)) fail(what + ".encoder.fc_lr_mul", "expected > 0");
  for (float c : centroid)
    if (!std::isfinite(c) || std::fabs(c) > 10.f) fail(what + ".scalp.centroid", "expected finite metres");
  const bool ok = bounds.u_min >= 0 && bounds.u_max <= 1 && bounds.v_min >= 0 && bounds.v_max <= 1 &&
                  bounds.u_max - bounds.u_min > 1e-3f && bounds.v_max - bounds.v_min > 1e-3f;
  if (!ok) fail(what + ".scalp.bounds", "expected 0 <= u_min < u_max <= 1 and 0 <= v_min < v_max <= 1");
  if (truncation_cutoff < -1 || truncation_cutoff > guide.num_ws())
    fail(what + ".truncation_cutoff", "expected -1 or 0.." + std::to_string(guide.num_ws()));
}

std::string PermConfig::to_json() const {
  json j;
  j["name"] = name;
  j["guide"] = stylegan_json(guide);
  j["superres"] = {{"guide_channels", superres.guide_channels},
                   {"guide_resolution", superres.guide_resolution},
                   {"resolution", superres.resolution},
                   {"knn", superres.knn},
                   {"base_channels", superres.base_channels}};
  j["residual"] = stylegan_json(residual);
  j["encoder"] = {{"in_channels", encoder.in_channels},   {"embed_channels", encoder.embed_channels},
                  {"channels", encoder.channels},         {"pool", encoder.pool},
                  {"w_dim", encoder.w_dim},               {"se_reduction", encoder.se_reduction},
                  {"fc_lr_mul", encoder.fc_lr_mul}};
  j["scalp"] = {{"centroid", {centroid[0], centroid[1], centroid[2]}},
                {"bounds", {bounds.u_min, bounds.u_max, bounds.v_min, bounds.v_max}}};
  j["truncation_cutoff"] = truncation_cutoff;
  return j.dump();
}

PermConfig PermConfig::from_json(const std::string& text, const std::string& what) {
  json j;
  try {
    j = json::parse(text);
  } catch (const std::exception& e) {
    fail(what, std::string("not valid JSON (") + e.what() + ")");
  }
  if (!j.is_object()) fail(what, "expected a JSON object");
  PermConfig c;
  c.name = field<std::string>(j, "name", what);
  c.guide = stylegan_from(j.value("guide", json()), what + ".guide");
  c.residual = stylegan_from(j.value("residual", json()), what + ".residual");
  const json s = j.value("superres", json());
  c.superres.guide_channels = field<int>(s, "guide_channels", what + ".superres");
  c.superres.guide_resolution = field<int>(s, "guide_resolution", what + ".superres");
  c.superres.resolution = field<int>(s, "resolution", what + ".superres");
  c.superres.knn = field<int>(s, "knn", what + ".superres");
  c.superres.base_channels = field<int>(s, "base_channels", what + ".superres");
  const json e = j.value("encoder", json());
  const std::string ep = what + ".encoder";
  c.encoder.in_channels = field<int>(e, "in_channels", ep);
  c.encoder.embed_channels = field<int>(e, "embed_channels", ep);
  c.encoder.pool = field<int>(e, "pool", ep);
  c.encoder.w_dim = field<int>(e, "w_dim", ep);
  c.encoder.se_reduction = field<int>(e, "se_reduction", ep);
  c.encoder.fc_lr_mul = field<float>(e, "fc_lr_mul", ep);
  if (!e.contains("channels") || !e["channels"].is_array()) fail(ep + ".channels", "expected an array of integers");
  c.encoder.channels.clear();
  for (const auto& v : e["channels"]) {
    if (!v.is_number_integer()) fail(ep + ".channels", "expected an array of integers");
    const int64_t x = v.get<int64_t>();
    if (x < 1 || x > 4096) fail(ep + ".channels", "entries must be in 1..4096");
    c.encoder.channels.push_back(int(x));
  }
  const json sc = j.value("scalp", json());
  if (!sc.is_object() || !sc.contains("centroid") || !sc["centroid"].is_array() || sc["centroid"].size() != 3)
    fail(what + ".scalp.centroid", "expected 3 numbers");
  if (!sc.contains("bounds") || !sc["bounds"].is_array() || sc["bounds"].size() != 4)
    fail(what + ".scalp.bounds", "expected 4 numbers [u_min, u_max, v_min, v_max]");
  float b[4];
  for (int i = 0; i < 3; ++i) {
    if (!sc["centroid"][i].is_number()) fail(what + ".scalp.centroid", "expected 3 numbers");
    c.centroid[i] = sc["centroid"][i].get<float>();
  }
  for (int i = 0; i < 4; ++i) {
    if (!sc["bounds"][i].is_number()) fail(what + ".scalp.bounds", "expected 4 numbers");
    b[i] = sc["bounds"][i].get<float>();
  }
  c.bounds = ScalpBounds{b[0], b[1], b[2], b[3]};
  c.truncation_cutoff = field<int>(j, "truncation_cutoff", what);
  c.validate(what);
  return c;
}

PermConfig paper_config() {
  PermConfig c;
  c.name = "paper";
  c.guide = paper_guide_config();
  c.residual = paper_residual_config();
  c.superres = UpsamplerConfig{};
  c.encoder = EncoderConfig{};
  // The official head's centroid (0, 0, -4.7434865) cm in their frame -> ours (x, -z, y) / 100.
  c.centroid = {0.f, 0.047434865f, 0.f};
  c.bounds = ScalpBounds{};  // 0.1870, 0.8018, 0.4011, 0.8047
  return c;
}

// Our head (assets/head/head.json): tested against the committed head in test_model_perm.cpp.
static void our_head_scalp(PermConfig& c) {
  c.centroid = {6.3069164752960205e-06f, -0.011664487421512604f, 0.f};
  c.bounds = ScalpBounds{0.24252676963806152f, 0.7574732303619385f, 0.3761416971683502f, 0.8400228023529053f};
}

PermConfig compact_config() {
  PermConfig c;
  c.name = "compact";
  c.guide = paper_guide_config();
  c.guide.channel_base = 4096;  // C(r) = min(4096 / r, 128): 128 channels at 4..32
  c.guide.channel_max = 128;
  c.residual = paper_residual_config();
  c.residual.img_resolution = 128;  // 12 ws
  c.residual.channel_base = 4096;   // 128 @4..32, 64 @64, 32 @128
  c.residual.channel_max = 128;
  c.superres.resolution = 128;
  c.superres.base_channels = 16;
  c.encoder.embed_channels = 32;
  c.encoder.channels = {64, 128, 256, 256};
  // The paper's encoder FC learns at lr_mul 0.01 over 450k steps; in our few thousand it would stay at its
  // random init, and so would log σ (σ ~0.7 against a μ spread of ~0.3: the decoder learns to average).
  // At 1 the posterior narrows within hundreds of steps (σ 0.86 -> 0.45 by step 500; docs/history/LOG.md).
  c.encoder.fc_lr_mul = 1.f;
  our_head_scalp(c);
  return c;
}

PermConfig tiny_config() {
  PermConfig c;
  c.name = "tiny";
  c.guide = paper_guide_config();
  c.guide.z_dim = c.guide.w_dim = 32;
  c.guide.img_resolution = 8;  // 4 ws
  c.guide.channel_base = 128;  // 16 channels at 8, 32 at 4 -> min(., 16)
  c.guide.channel_max = 16;
  c.guide.decoder_hidden = 16;
  c.residual = paper_residual_config();
  c.residual.z_dim = c.residual.w_dim = 32;
  c.residual.img_resolution = 32;  // 8 ws
  c.residual.channel_base = 256;
  c.residual.channel_max = 16;
  c.residual.decoder_hidden = 16;
  c.superres.guide_resolution = 8;
  c.superres.resolution = 32;
  c.superres.base_channels = 4;
  c.encoder.embed_channels = 8;
  c.encoder.channels = {8, 16, 16};
  c.encoder.se_reduction = 4;
  c.encoder.w_dim = 32;
  our_head_scalp(c);
  return c;
}

PermConfig config_by_name(const std::string& name) {
  if (name == "paper") return paper_config();
  if (name == "compact") return compact_config();
  if (name == "tiny") return tiny_config();
  throw std::invalid_argument("configuration '" + name + "': expected \"paper\", \"compact\" or \"tiny\"");
}

}  // namespace perm::model
