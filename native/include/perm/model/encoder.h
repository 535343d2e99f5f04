// VAE encoder of Perm's residual texture (ResNeuralTexture.encode; PERM_REFERENCE §4.5 encoder path).
//
// x [N,55,256,256] = concat((residual - mean)/std [54 ch], mask·2-1 [1 ch]) -> embed conv3×3 + BN + PReLU ->
// 4 × Bottleneck_IR_SE stride 2 -> adaptive avg pool 4×4 -> flatten (C,H,W) -> FC 8192->1024 (lr_mul 0.01)
// -> μ = [:, :512], logvar = [:, 512:] -> w = μ + ε·exp(logvar/2). All float32; parameter names are the
// official state-dict keys under "encoder." (encoder.embed.0.weight, encoder.conv0.conv.5.fc1.weight, ...).
// BatchNorm: set_training(false) = running statistics; true = batch statistics.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "perm/model/configs.h"
#include "perm/nn/layers.h"

namespace perm::model {

// Every second pixel (torch MaxPool2d(kernel 1, stride 2)): [N,C,H,W] -> [N,C,ceil(H/2),ceil(W/2)].
class Subsample2 : public nn::Module {
 public:
  nn::Tensor forward(const nn::Tensor& x) override;
  nn::Tensor backward(const nn::Tensor& gy) override;
 private:
  nn::Shape x_shape_;
};

// Bottleneck_IR_SE(in, out, stride 2): conv = [0 BN(in), 1 conv3×3 in->out, 2 PReLU(out), 3 conv3×3 out->out
// stride 2, 4 BN(out), 5 SE(out, r)]; shortcut = Subsample2 if in == out, else [0 conv1×1 stride 2, 1 BN(out)]
// (convs without bias). y = conv(x) + shortcut(x). [N,in,H,W] -> [N,out,ceil(H/2),ceil(W/2)].
class BottleneckIRSE : public nn::Module {
 public:
  BottleneckIRSE(int in, int out, int se_reduction = 16);
  void init(nn::Rng& rng);  // torch defaults (kaiming-uniform convs, PReLU 0.25, BN 1/0)
  nn::Tensor forward(const nn::Tensor& x) override;
  nn::Tensor backward(const nn::Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<nn::NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<nn::NamedBuffer>& out) override;
  void set_training(bool on) override;
  nn::Sequential conv, shortcut;  // shortcut holds one Subsample2 when in == out
 private:
  std::vector<nn::Conv2d*> convs_;
  nn::SqueezeExcitation* se_ = nullptr;
};

// (w, μ, logvar), each [N, w_dim].
struct EncoderOutput {
  nn::Tensor w, mu, logvar;
};

class Encoder {
 public:
  explicit Encoder(const EncoderConfig& cfg = {});
  void init(nn::Rng& rng);  // torch defaults; FC weight N(0,1)/lr_mul, bias 0 (StyleGAN2 layer)
  // x [N,in_channels,H,W]; eps [N,w_dim] (ε ~ N(0,1)) or empty for w = μ (the projector's choice).
  EncoderOutput forward(const nn::Tensor& x, const nn::Tensor& eps = {});
  // Gradients of the loss w.r.t. the last forward's w, μ, logvar ([N,w_dim] each, or empty = zero);
  // returns d loss / d x [N,in_channels,H,W] and adds to every parameter's grad.
  nn::Tensor backward(const nn::Tensor& grad_w, const nn::Tensor& grad_mu = {},
                      const nn::Tensor& grad_logvar = {});
  // Official names: prefix + "embed.0.weight", ..., "fc.weight"; buffers include prefix + "w_avg".
  std::vector<nn::NamedParameter> parameters(const std::string& prefix = "encoder.");
  std::vector<nn::NamedBuffer> buffers(const std::string& prefix = "encoder.");
  void set_training(bool on);
  void zero_grad();
  int64_t num_trainable();  // 18 040 704 for the paper config
  // w_avg <- beta·w_avg + (1-beta)·mean_n μ (StyleGAN2's w_avg tracking), mu [N,w_dim].
  void update_w_avg(const nn::Tensor& mu, float beta = 0.995f);
  const EncoderConfig& config() const { return cfg_; }

  nn::Sequential embed;                          // 0 conv3×3 (no bias), 1 BN, 2 PReLU
  std::vector<std::unique_ptr<BottleneckIRSE>> body;  // "conv0".."conv3"
  nn::AvgPool2d pool;
  nn::FullyConnected fc;
  nn::Tensor w_avg;                              // [w_dim] buffer
 private:
  EncoderConfig cfg_;
  nn::Conv2d* embed_conv_ = nullptr;
  nn::Shape pooled_shape_;
  nn::Tensor eps_, logvar_;
};

// Encoder input: concat((residual - mean)/std, mask·2-1). residual [N,C,H,W], mask [N,1,H,W], mean/std
// [C] or [1,C,1,1] (std > 0) -> [N,C+1,H,W].
nn::Tensor encoder_input(const nn::Tensor& residual, const nn::Tensor& mask, const nn::Tensor& mean,
                         const nn::Tensor& std);
// d loss / d residual [N,C,H,W] from d loss / d input [N,C+1,H,W].
nn::Tensor encoder_input_backward(const nn::Tensor& grad_input, const nn::Tensor& std);

// KL(N(μ, e^logvar) || N(0, I)) = -1/2 · mean over the batch of Σ_d (1 + logvar - μ² - e^logvar), with its
// gradients (μ / N and (e^logvar - 1) / (2N)). mu, logvar [N,D].
struct KlDivergence {
  double value;
  nn::Tensor grad_mu, grad_logvar;
};
KlDivergence kl_divergence(const nn::Tensor& mu, const nn::Tensor& logvar);

}  // namespace perm::model
