// The configurations of the Perm networks and of the assembled model: every size, in one header that holds no
// network (the networks are in stylegan.h, unet.h, encoder.h; the model in perm.h).
#pragma once

#include <array>
#include <string>
#include <vector>

#include "perm/scalp.h"

namespace perm::model {

// The affine w -> style of every SynthesisLayer / ToRGBLayer. StyleSplit (what the Perm code uses):
// FC(w_dim -> 3C, bias_init 1), style = m1*m2 + m3 ("affine.proj.weight/bias"). Classic StyleGAN2:
// FC(w_dim -> C, bias_init 1) ("affine.weight/bias"). Checkpoint key names tell which one (§4.8).
enum class AffineKind { StyleSplit, Classic };

// All sizes of a StyleGAN2 texture generator. Channels at resolution r: C(r) = min(channel_base/r,
// channel_max). num_ws = 2 log2(R) - 2 (8 at 32², 14 at 256²).
struct StyleGanConfig {
  int z_dim = 512;             // latent z (mapping input); unused without mapping
  int w_dim = 512;             // intermediate latent w
  int mapping_layers = 4;      // FC layers of the mapping network (0: no mapping network)
  float mapping_lr_mul = 0.01f;
  int img_resolution = 32;     // R, a power of two >= 4
  int img_channels = 10;       // synthesis output (feature) channels = PCA head input channels
  int channel_base = 32768;
  int channel_max = 512;
  AffineKind affine = AffineKind::StyleSplit;
  int decoder_hidden = 64;     // PCA decoder hidden width

  int channels_at(int res) const;  // C(res)
  int num_ws() const;
  // Throws std::invalid_argument naming `what` and the offending field.
  void validate(const std::string& what = "StyleGanConfig") const;
};
// RawNeuralTexture of stylegan2-raw-texture.pkl: 32² × 10, mapping 4 × 512, StyleSplit.
StyleGanConfig paper_guide_config();
// ResNeuralTexture decoder of vae-res-texture.pkl: 256² × 54, no mapping (mapping_layers 0), StyleSplit.
StyleGanConfig paper_residual_config();

struct UpsamplerConfig {
  int guide_channels = 10;     // K low-rank coefficients of the guide texture
  int guide_resolution = 32;
  int resolution = 256;
  int knn = 4;                 // blend weights per texel; the U-Net outputs knn + guide_channels channels
  int base_channels = 64;
};

struct EncoderConfig {
  int in_channels = 55;                        // 54 normalised residual channels + 1 mask channel
  int embed_channels = 64;
  std::vector<int> channels = {128, 256, 512, 512};  // one stride-2 Bottleneck_IR_SE per entry
  int pool = 4;                                // adaptive average pool to pool × pool
  int w_dim = 512;                             // FC out = 2 w_dim (μ, logvar)
  int se_reduction = 16;
  float fc_lr_mul = 0.01f;
};

// All sizes of a Perm model + its scalp map. Channel counts are fixed by the codec split: the guide texture
// has kGuideCoeffs = 10 channels, the residual kResidualCoeffs = 54, the full texture 64.
struct PermConfig {
  std::string name = "custom";   // "paper", "compact", "tiny" or "custom"
  StyleGanConfig guide;          // G: mapping + synthesis at the guide resolution, img_channels 10
  UpsamplerConfig superres;      // F: guide_resolution = guide.img_resolution, resolution = residual's
  StyleGanConfig residual;       // D: mapping_layers 0, img_channels 54, img_resolution = texture resolution
  EncoderConfig encoder;         // E: in_channels 55, w_dim = residual.w_dim
  std::array<float, 3> centroid{0.f, 0.f, 0.f};  // scalp map centroid (our frame, metres)
  ScalpBounds bounds;            // scalp bounds of the spherical map
  int truncation_cutoff = -1;    // θ truncation applies to ws [0, cutoff) (-1: all)

  int texture_resolution() const { return residual.img_resolution; }
  int guide_resolution() const { return guide.img_resolution; }
  int theta_ws() const { return guide.num_ws(); }
  int beta_ws() const { return residual.num_ws(); }
  // Throws std::invalid_argument naming `what` and the inconsistent field.
  void validate(const std::string& what = "PermConfig") const;
  std::string to_json() const;  // the "config" metadata entry of a model file
  static PermConfig from_json(const std::string& text, const std::string& what = "config");
};

// The published sizes (parameter counts 26,267,066 / 17,268,430 / 55,061,694), with the official head's
// scalp map converted to our frame (centroid (0, 0.047434865, 0) m, bounds 0.1870/0.8018/0.4011/0.8047).
PermConfig paper_config();
// Our shipped default: the same architecture, guide 32², texture 128², narrower channels (sized for a full M
// at 10k roots in <= 100 ms on 2 cores). Scalp map: pass our head's (Head::centroid/scalp_bounds).
PermConfig compact_config();
// Very small (guide 8², texture 32², w_dim 32): tests and CI training runs.
PermConfig tiny_config();
// A lower bound of a configuration's parameter count (its 3x3 conv weights and the encoder FC), computed
// without building anything: the loader refuses files too small for their configuration before allocating.
double min_parameter_count(const PermConfig& c);
// By name ("paper", "compact", "tiny"); std::invalid_argument otherwise.
PermConfig config_by_name(const std::string& name);

}  // namespace perm::model
