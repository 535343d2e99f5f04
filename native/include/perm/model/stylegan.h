// StyleGAN2 networks of Perm (PERM_REFERENCE §4.1–4.3, 4.5, 4.6) on the nn engine: mapping, synthesis
// (skip architecture), the PCA decoder head, the guide generator (RawNeuralTexture, G_ema) and the residual
// decoder (the synthesis path of ResNeuralTexture), and the guide discriminator (training).
//
// Every network has an explicit forward (caches what backward needs) and backward (returns input gradients,
// ADDS parameter gradients), like perm::nn modules. Parameter and buffer names are the PyTorch state-dict
// keys of the official checkpoints (e.g. "backbone.synthesis.b8.conv0.affine.proj.weight"), so a converted
// safetensors file loads by name. Tensors are float32; ws are [N, num_ws, w_dim]; images NCHW.
#pragma once

#include <algorithm>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "perm/model/configs.h"
#include "perm/nn/layers.h"

namespace perm::model {

using nn::Parameter;
using nn::Tensor;

// Sum of numel over the parameters (the "trainable parameter count").
int64_t count_parameters(const std::vector<nn::NamedParameter>& params);

// Base of the networks below: parameters()/buffers() from collect_*, zero_grad().
class Network {
 public:
  virtual ~Network() = default;
  virtual void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) = 0;
  virtual void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) {}
  std::vector<nn::NamedParameter> parameters(const std::string& prefix = "");
  std::vector<nn::NamedBuffer> buffers(const std::string& prefix = "");
  void zero_grad();
};

// ---- building blocks (§4.1) ------------------------------------------------------------------------------

// w [N,w_dim] -> styles [N,C].
class Affine {
 public:
  Affine(int w_dim, int channels, AffineKind kind);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& w);
  Tensor backward(const Tensor& grad_styles);  // -> grad w [N,w_dim]
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);  // prefix "...affine."
  nn::FullyConnected fc;
  AffineKind kind;
  int channels;
 private:
  Tensor m_;  // StyleSplit: FC output [N,3C]
};

// Modulated 3x3 conv (demodulated, optional up = 2) + const noise * noise_strength + bias + lrelu*sqrt(2).
// x [N,Cin,H,W], w [N,w_dim] -> [N,Cout,res,res] (res = H, or 2H when up = 2).
// Names: affine.*, weight [Cout,Cin,3,3], bias [Cout], noise_strength []; buffers noise_const [res,res],
// resample_filter [4,4].
class SynthesisLayer {
 public:
  SynthesisLayer(int w_dim, int in_channels, int out_channels, int resolution, int up, AffineKind kind);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& x, const Tensor& w);
  std::pair<Tensor, Tensor> backward(const Tensor& gy);  // -> {grad x, grad w}
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out);
  Affine affine;
  nn::ModulatedConv2d conv;
  nn::NoiseConst noise;
  nn::BiasAct act;
  Tensor resample_filter;  // [4,4] (1331 FIR; kept for checkpoint parity)
};

// 1x1 modulated conv without demodulation, style * 1/sqrt(Cin) folded into the conv weight gain, + bias,
// linear. x [N,Cin,H,W], w [N,w_dim] -> [N,Cimg,H,W]. Names: affine.*, weight [Cimg,Cin,1,1], bias [Cimg].
class ToRGBLayer {
 public:
  ToRGBLayer(int w_dim, int in_channels, int img_channels, AffineKind kind);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& x, const Tensor& w);
  std::pair<Tensor, Tensor> backward(const Tensor& gy);  // -> {grad x, grad w}
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  Affine affine;
  nn::ModulatedConv2d conv;
  nn::BiasAct act;
};

// Skip-architecture block at resolution res. in_channels 0 (res 4): learned const [C,4,4] -> conv1 -> torgb.
// Otherwise: conv0 (up 2) -> conv1 -> img = upsample2d(img) + torgb(x). Consumes ws w0,w1(,w2): conv0,
// conv1, torgb in that order (b4: conv1, torgb).
class SynthesisBlock {
 public:
  SynthesisBlock(int w_dim, int in_channels, int out_channels, int img_channels, int resolution, AffineKind kind);
  void init(nn::Rng& rng);
  int num_conv() const { return conv0 ? 2 : 1; }
  // x [N,Cin,res/2,res/2] (ignored for b4), img [N,Cimg,res/2,res/2] (ignored for b4), ws: num_conv()+1
  // tensors [N,w_dim]. Returns {x [N,Cout,res,res], img [N,Cimg,res,res]}.
  std::pair<Tensor, Tensor> forward(const Tensor& x, const Tensor& img, const std::vector<Tensor>& ws);
  // grad_x may be empty (last block). Returns {grad x in (empty for b4), grad img in (empty for b4)};
  // grad_ws receives num_conv()+1 tensors [N,w_dim].
  std::pair<Tensor, Tensor> backward(const Tensor& grad_x, const Tensor& grad_img, std::vector<Tensor>& grad_ws);
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out);
  int resolution, in_channels, out_channels;
  Parameter const_;  // [C,4,4], b4 only ("const")
  std::unique_ptr<SynthesisLayer> conv0;  // absent for b4
  SynthesisLayer conv1;
  ToRGBLayer torgb;
  Tensor resample_filter;  // [4,4]
 private:
  int64_t n_ = 0;
  nn::Shape img_in_shape_;
};

// Mapping network: normalize_2nd_moment(z) -> mapping_layers × FC(lrelu, lr_mul) -> w, broadcast to
// num_ws, truncation w <- w_avg + psi (w - w_avg) on ws [0, cutoff) (cutoff < 0: all).
// Names fc0..fc{L-1}.weight/bias; buffer w_avg [w_dim].
class MappingNetwork : public Network {
 public:
  MappingNetwork(int z_dim, int w_dim, int num_ws, int num_layers = 4, float lr_mul = 0.01f);
  void init(nn::Rng& rng);
  // z [N,z_dim] -> ws [N,num_ws,w_dim].
  Tensor forward(const Tensor& z, float psi = 1.f, int cutoff = -1);
  Tensor backward(const Tensor& grad_ws);  // -> grad z [N,z_dim]
  // Training statistic: w_avg <- lerp(mean_n w, w_avg, beta) using the last forward's (untruncated) w.
  void update_w_avg(float beta = 0.998f);
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  int z_dim, w_dim, num_ws;
  std::vector<nn::FullyConnected> fc;
  Tensor w_avg;  // [w_dim]
 private:
  Tensor z_, w_;  // cached input, untruncated w [N,w_dim]
  float psi_ = 1.f;
  int cutoff_ = -1;
};

// SynthesisNetwork: blocks b4 … bR; block names "b4", "b8", ... ws [N,num_ws,w_dim] -> img [N,Cimg,R,R].
class SynthesisNetwork : public Network {
 public:
  SynthesisNetwork(int w_dim, int img_resolution, int img_channels, int channel_base = 32768,
                   int channel_max = 512, AffineKind kind = AffineKind::StyleSplit);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& ws);
  Tensor backward(const Tensor& grad_img);  // -> grad ws [N,num_ws,w_dim]
  // First w index used by block b (0-based over blocks); the block uses num_conv()+1 consecutive ws.
  int w_index(size_t b) const { return w_index_[b]; }
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  int w_dim, img_resolution, img_channels, num_ws;
  std::vector<std::unique_ptr<SynthesisBlock>> blocks;
 private:
  std::vector<int> w_index_;
  nn::Shape ws_shape_;
};

// ---- PCA decoder head (§4.6) -------------------------------------------------------------------------------

// Per texel: FC(C -> hidden) -> softplus -> FC(hidden -> C+1). Channel 0 -> mask = sigmoid * 1.002 - 0.001,
// channels 1..C -> coefficients. Names net.0.weight [hidden,C], net.0.bias, net.2.weight [C+1,hidden], net.2.bias.
struct TextureOutput {
  Tensor image;  // [N,C,H,W] coefficients
  Tensor mask;   // [N,1,H,W] in (-0.001, 1.001)
};
class PCADecoderHead : public Network {
 public:
  explicit PCADecoderHead(int channels, int hidden = 64);
  void init(nn::Rng& rng);
  TextureOutput forward(const Tensor& features);  // features [N,C,H,W]
  // Either gradient may be empty (= zero). Returns grad features [N,C,H,W].
  Tensor backward(const Tensor& grad_image, const Tensor& grad_mask);
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  int channels;
  nn::FullyConnected fc0, fc2;
 private:
  Tensor h_, logit_;  // hidden pre-activation [NHW,hidden]; mask logit [N,1,H,W]
  nn::Shape shape_;
};

// ---- the two generators ----------------------------------------------------------------------------------

// Guide generator G (RawNeuralTexture): mapping + synthesis + PCA head. Names backbone.mapping.*,
// backbone.synthesis.*, decoder.net.*.
class GuideGenerator : public Network {
 public:
  explicit GuideGenerator(const StyleGanConfig& cfg = paper_guide_config());
  void init(nn::Rng& rng);
  Tensor map(const Tensor& z, float psi = 1.f, int cutoff = -1) { return mapping.forward(z, psi, cutoff); }
  Tensor map_backward(const Tensor& grad_ws) { return mapping.backward(grad_ws); }
  // ws [N,num_ws,w_dim] -> {guide texture [N,C,R,R], mask [N,1,R,R]}.
  TextureOutput synthesize(const Tensor& ws);
  Tensor synthesize_backward(const Tensor& grad_image, const Tensor& grad_mask);  // -> grad ws
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  StyleGanConfig config;
  MappingNetwork mapping;
  SynthesisNetwork synthesis;
  PCADecoderHead decoder;
};

// Residual decoder (ResNeuralTexture decoder path): synthesis (no mapping) + PCA head + coeff * std + mean.
// Names backbone.b4.* … (synthesis directly under "backbone."), decoder.net.*, buffers mean, std [1,C,1,1].
class ResidualDecoder : public Network {
 public:
  explicit ResidualDecoder(const StyleGanConfig& cfg = paper_residual_config());
  void init(nn::Rng& rng);
  // ws (beta) [N,num_ws,w_dim] -> {residual texture [N,C,R,R] (de-normalised), mask [N,1,R,R] (unused by Perm)}.
  TextureOutput synthesize(const Tensor& ws);
  Tensor synthesize_backward(const Tensor& grad_image, const Tensor& grad_mask);  // -> grad ws
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  StyleGanConfig config;
  SynthesisNetwork synthesis;
  PCADecoderHead decoder;
  Tensor mean, std_dev;  // buffers "mean", "std" [1,C,1,1]; identity (0, 1) until loaded
};

// ---- guide discriminator (§4.3; training only) -------------------------------------------------------------

// StyleGAN2 Conv2dLayer: k x k conv with weight gain 1/sqrt(Cin k^2), optional down = 2 (1331 FIR, then a
// stride-2 conv; for k = 1 the FIR itself decimates), bias, act * default_gain(act) * gain.
// x [N,Cin,H,W] -> [N,Cout,H/down,W/down]. Names weight [Cout,Cin,k,k], bias [Cout]; buffer resample_filter.
class Conv2dLayer {
 public:
  Conv2dLayer(int in_channels, int out_channels, int kernel, nn::Act act, int down = 1, bool bias = true);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& x, float gain = 1.f);
  Tensor backward(const Tensor& gy);  // -> grad x
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out);
  nn::Conv2d conv;
  nn::Act act;
  int down;
  Tensor resample_filter;  // [4,4]
 private:
  float gain_ = 1.f;
  Tensor z_;  // conv output incl. bias (pre-activation)
  nn::Shape x_shape_;
};

// ResNet discriminator block at resolution res: (fromrgb 1x1 on the first block) -> conv0 3x3 ->
// conv1 3x3 down 2 (gain sqrt(0.5)) + skip 1x1 down 2 no bias (gain sqrt(0.5)). [N,C,res,res] -> [N,Cout,res/2,res/2].
class DiscriminatorBlock {
 public:
  DiscriminatorBlock(int in_channels /* 0: first block, takes the image */, int tmp_channels, int out_channels,
                     int img_channels, int resolution);
  void init(nn::Rng& rng);
  Tensor forward(const Tensor& x);
  Tensor backward(const Tensor& gy);
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out);
  int resolution;
  std::unique_ptr<Conv2dLayer> fromrgb;
  Conv2dLayer conv0, conv1, skip;
  Tensor resample_filter;  // [4,4]
};

struct DiscriminatorConfig {
  int img_resolution = 32;  // R, power of two >= 8
  int texture_channels = 10;  // guide texture channels; the mask adds one (input 11)
  int channel_base = 32768;
  int channel_max = 512;
  int mbstd_group = 4;
  int channels_at(int res) const { return std::min(channel_base / res, channel_max); }
  void validate(const std::string& what = "DiscriminatorConfig") const;
};
DiscriminatorConfig paper_discriminator_config();

// Guide discriminator: x = concat(texture, mask*2-1) -> blocks bR … b8 -> epilogue b4: minibatch-stddev
// (group mbstd_group, 1 channel), conv 3x3 (C+1 -> C), FC(16C -> C, lrelu), FC(C -> 1) -> logits [N,1].
// Names bR.fromrgb.*, bR.conv0.*, bR.conv1.*, bR.skip.weight, b4.conv.*, b4.fc.*, b4.out.*.
class GuideDiscriminator : public Network {
 public:
  explicit GuideDiscriminator(const DiscriminatorConfig& cfg = paper_discriminator_config());
  void init(nn::Rng& rng);
  // texture [N,Ct,R,R], mask [N,1,R,R] (in [0,1]) -> logits [N,1]. N must be a multiple of min(N, mbstd_group).
  Tensor forward(const Tensor& texture, const Tensor& mask);
  std::pair<Tensor, Tensor> backward(const Tensor& grad_logits);  // -> {grad texture, grad mask}
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  DiscriminatorConfig config;
  std::vector<std::unique_ptr<DiscriminatorBlock>> blocks;
  nn::MinibatchStd mbstd;
  std::unique_ptr<Conv2dLayer> conv;
  std::unique_ptr<nn::FullyConnected> fc, out;
 private:
  nn::Shape conv_out_shape_;
};

}  // namespace perm::model
