// U-Net super-resolution of Perm (NeuralTextureSuperRes, sr_mode 'hybrid'; PERM_REFERENCE §4.4).
//
// UNet: the milesial-style U-Net with bilinear up-sampling. Upsampler: guide texture [N,10,32,32] + mask
// [N,1,32,32] -> bilinear 256² -> U-Net -> 4 raw blend weights + 10 residual channels -> coefficients
// [N,10,256,256] = Σ_k guide[knn_index[4t+k]] · weight_k + residual. All tensors float32 NCHW; parameter
// names are those of the official state dict (the Upsampler's under "backbone.").
// BatchNorm: set_training(false) = running statistics (inference, fitting); true = batch statistics.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "perm/model/configs.h"
#include "perm/nn/layers.h"

namespace perm::model {

// Channel widths: level l (0 = full resolution) has base·2^l channels; the bottom level (down4) has
// base·8 (bilinear U-Net: base·16 / 2). base 64 = the paper; a smaller base gives the `compact` variant.
struct UNetConfig {
  int in_channels = 11;
  int out_channels = 14;
  int base_channels = 64;
};

// DoubleConv(in, out, mid): conv3×3 in->mid (no bias), BN, ReLU, conv3×3 mid->out (no bias), BN, ReLU.
// Names: "double_conv.{0,3}.weight", "double_conv.{1,4}.{weight,bias,running_mean,running_var,
// num_batches_tracked}". x [N,in,H,W] -> [N,out,H,W].
class DoubleConv : public nn::Module {
 public:
  DoubleConv(int in, int out, int mid = -1 /* -1: out */);
  void init(nn::Rng& rng);  // torch defaults: kaiming-uniform convs, BN weight 1 / bias 0
  nn::Tensor forward(const nn::Tensor& x) override;
  nn::Tensor backward(const nn::Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  void set_training(bool on) override;
  nn::Conv2d& conv(int i) { return i == 0 ? conv0_ : conv1_; }      // i = 0, 1
  nn::BatchNorm2d& bn(int i) { return i == 0 ? bn0_ : bn1_; }       // i = 0, 1
 private:
  nn::Conv2d conv0_, conv1_;
  nn::BatchNorm2d bn0_, bn1_;
  nn::Activation relu0_, relu1_;
};

// Down: max-pool 2 then DoubleConv(in, out). Names "maxpool_conv.1.double_conv.*". [N,in,H,W] -> [N,out,H/2,W/2].
class Down : public nn::Module {
 public:
  Down(int in, int out);
  nn::Tensor forward(const nn::Tensor& x) override;
  nn::Tensor backward(const nn::Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  void set_training(bool on) override;
  nn::MaxPool2d pool;
  DoubleConv conv;
};

// Up: bilinear ×2 (align_corners false) of the coarse input, concat [skip, upsampled], DoubleConv(in, out,
// in/2). Names "conv.double_conv.*". coarse [N,Cc,H,W], skip [N,Cs,2H,2W], Cc + Cs = in -> [N,out,2H,2W].
class Up {
 public:
  Up(int in, int out);
  nn::Tensor forward(const nn::Tensor& coarse, const nn::Tensor& skip);
  std::pair<nn::Tensor, nn::Tensor> backward(const nn::Tensor& gy);  // {grad_coarse, grad_skip}
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out);
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out);
  void set_training(bool on) { conv.set_training(on); }
  DoubleConv conv;
 private:
  nn::Shape coarse_shape_;
  int64_t skip_channels_ = 0;
};

// The U-Net: inc, down1..4, up1..4, outc (1×1 conv with bias, names "outc.conv.{weight,bias}").
// x [N,in,H,W] (H, W multiples of 16) -> [N,out,H,W].
class UNet : public nn::Module {
 public:
  explicit UNet(const UNetConfig& cfg = {});
  void init(nn::Rng& rng);  // torch default initialisation, deterministic in the seed
  nn::Tensor forward(const nn::Tensor& x) override;
  nn::Tensor backward(const nn::Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  void set_training(bool on) override;
  int64_t num_trainable();  // Σ numel of parameters (17 268 430 for the paper config)
  const UNetConfig& config() const { return cfg_; }

  DoubleConv inc;
  Down down1, down2, down3, down4;
  Up up1, up2, up3, up4;
  nn::Conv2d outc;
 private:
  UNetConfig cfg_;
  nn::Shape x_shape_;
};

// knn_index for a guide grid of gr×gr texels and a texture of r×r (r >= gr): for every texel t = h·r + w,
// the k guide texels g = h'·gr + w' nearest in normalised uv, sorted by (distance, g). Texel (h,w) is at
// (w, h)/(r-1); guide (h',w') sits at the nearest-downsampled grid point (floor(w' r/gr), floor(h' r/gr))/(r-1)
// (32 -> 256: 8w'/255, 8h'/255). Distances are compared exactly (integer squared texel distances), so ties
// are broken by the guide index alone; the official checkpoint's order came from float32 topk and may
// differ at ties — load it from the checkpoint for the paper model. Returns [r·r·k] (int64, row-major).
std::vector<int64_t> build_knn_index(int guide_resolution, int resolution, int k = 4);

// NeuralTextureSuperRes (hybrid). guide [N,C,g,g], mask [N,1,g,g] (in [0,1]) -> coefficients [N,C,r,r].
class Upsampler {
 public:
  explicit Upsampler(const UpsamplerConfig& cfg = {});  // knn_index from build_knn_index
  void init(nn::Rng& rng);
  nn::Tensor forward(const nn::Tensor& guide, const nn::Tensor& mask);
  // gy [N,C,r,r] -> grad w.r.t. the guide texture [N,C,g,g]; adds to every parameter's grad. The mask
  // gradient [N,1,g,g] is written to *grad_mask if given.
  nn::Tensor backward(const nn::Tensor& gy, nn::Tensor* grad_mask = nullptr);
  // Parameters / BN buffers named "backbone.<unet name>" (the official state-dict keys).
  std::vector<nn::NamedParameter> parameters();
  std::vector<nn::NamedBuffer> buffers();
  void set_training(bool on) { backbone.set_training(on); }
  void zero_grad();
  // Replace knn_index (e.g. from a checkpoint): size r·r·knn, every entry in [0, g·g); else
  // std::invalid_argument naming `what` (the file/field).
  void set_knn_index(std::vector<int64_t> knn, const std::string& what = "knn_index");
  const std::vector<int64_t>& knn_index() const { return knn_; }
  // Outputs of the last forward: raw blend weights [N,knn,r,r] and residual [N,C,r,r].
  const nn::Tensor& image_weight() const { return weight_; }
  const nn::Tensor& image_reg() const { return residual_; }
  const UpsamplerConfig& config() const { return cfg_; }

  UNet backbone;
 private:
  UpsamplerConfig cfg_;
  std::vector<int64_t> knn_;
  nn::Tensor guide_, weight_, residual_;
  nn::Shape x_shape_;
};

// The hybrid blend alone: guide [N,C,g,g], weight [N,k,r,r], residual [N,C,r,r], knn [r·r·k] ->
// coeff[n,c,t] = Σ_k guide[n,c,knn[k t + k']] · weight[n,k',t] + residual[n,c,t].
nn::Tensor knn_blend(const nn::Tensor& guide, const nn::Tensor& weight, const nn::Tensor& residual,
                     const std::vector<int64_t>& knn);
// Its backward: returns {grad_guide, grad_weight}; grad_residual = gy.
std::pair<nn::Tensor, nn::Tensor> knn_blend_backward(const nn::Tensor& gy, const nn::Tensor& guide,
                                                     const nn::Tensor& weight,
                                                     const std::vector<int64_t>& knn);

}  // namespace perm::model
