// Layers (Modules with parameters or cached state) for the StyleGAN2 / U-Net / VAE networks.
//
// Every layer: forward caches, backward returns the input gradient and adds parameter gradients (see
// module.h). Parameter names follow the PyTorch modules they mirror ("weight", "bias", "noise_strength",
// "running_mean", ...). Shapes in each comment; x is NCHW unless stated. PERM_REFERENCE §4 gives the math.
#pragma once

#include <string>
#include <utility>
#include <vector>

#include "perm/nn/module.h"
#include "perm/nn/ops.h"

namespace perm::nn {

// Elementwise activations. lrelu slope 0.2; softplus beta 1, threshold 20 (x > 20 -> x), as torch.
enum class Act { Linear, ReLU, LReLU, Sigmoid, Softplus };
float default_gain(Act a);  // sqrt(2) for ReLU / LReLU (StyleGAN2 bias_act), else 1
Act parse_act(const std::string& name);  // "linear", "relu", "lrelu", "sigmoid", "softplus"
// y = act(x) * gain, in place on a copy; backward needs the pre-activation x.
Tensor activate(const Tensor& x, Act a, float gain, float slope = 0.2f);
Tensor activate_backward(const Tensor& gy, const Tensor& x, Act a, float gain, float slope = 0.2f);

// y = act(x) * gain (no parameters). Use Act::LReLU with a custom slope for leaky ReLU.
class Activation : public Module {
 public:
  explicit Activation(Act a, float gain = -1.f /* -1: default_gain(a) */, float slope = 0.2f);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  Act act_;
  float gain_, slope_;
  Tensor x_;
};

// Fully connected with equalised learning rate (StyleGAN2 FullyConnectedLayer). x [N,in] -> [N,out].
// Stored weight [out,in] ~ N(0,1)/lr_mul, bias [out] = bias_init; at run time W = weight*lr_mul/sqrt(in),
// b = bias*lr_mul; y = act(x W^T + b) * gain.
class FullyConnected : public Module {
 public:
  FullyConnected(int in, int out, Act act = Act::Linear, float lr_mul = 1.f, float bias_init = 0.f,
                 bool bias = true, float gain = -1.f /* default_gain(act) */);
  void init(Rng& rng);  // the StyleGAN2 init above (the constructor leaves weight zero)
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  Parameter weight, bias;
  int in_features, out_features;
  float lr_mul;
 private:
  Act act_;
  float gain_, bias_init_;
  bool has_bias_;
  Tensor x_, pre_;
};

// Plain conv2d (torch.nn.Conv2d, square kernel): weight [out,in,k,k], optional bias [out]; the weight is
// multiplied by weight_gain at run time (1 for torch layers; 1/sqrt(in k^2) for StyleGAN2 Conv2dLayer).
class Conv2d : public Module {
 public:
  Conv2d(int in, int out, int k, int stride = 1, int pad = -1 /* -1: k/2 */, bool bias = true,
         float weight_gain = 1.f);
  void init_kaiming_uniform(Rng& rng);  // torch default: U(+-1/sqrt(fan_in)) for weight and bias
  void init_normal(Rng& rng);           // N(0,1) (equalised layers; bias 0)
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  Parameter weight, bias;
  int in_channels, out_channels, kernel, stride, pad;
  float weight_gain;
 private:
  bool has_bias_;
  Tensor x_, w_eff_;
};

// StyleGAN2 modulated conv (no bias, no noise, no activation: compose NoiseConst and BiasAct after it).
// x [N,Cin,H,W], styles [N,Cin] -> y [N,Cout,H',W']. Per sample: w' = weight * weight_gain * s (input-
// channel axis); if demodulate, w'' = w' * (sum_{i,ky,kx} w'^2 + 1e-8)^(-1/2) per output channel.
// up = 1: conv with padding k/2 (k odd). up = 2 (k = 3 only): conv_transpose stride 2 with w'' as is
// (-> 2H+1), then upfirdn2d with the [1,3,3,1] filter, pad 1, gain 4 -> 2H (PERM_REFERENCE §4.1).
// Executed non-fused (x*s, conv with the shared weight, output * d), mathematically identical to the
// grouped form. ToRGB: k = 1, demodulate false, weight_gain 1/sqrt(Cin).
class ModulatedConv2d {
 public:
  ModulatedConv2d(int in, int out, int k, bool demodulate = true, int up = 1, float weight_gain = 1.f);
  void init(Rng& rng);  // weight ~ N(0,1), like StyleGAN2
  Tensor forward(const Tensor& x, const Tensor& styles);
  // returns {grad_x [N,Cin,H,W], grad_styles [N,Cin]}; adds to weight.grad
  std::pair<Tensor, Tensor> backward(const Tensor& gy);
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out);
  Parameter weight;  // [Cout,Cin,k,k]
  int in_channels, out_channels, kernel, up;
  bool demodulate;
  float weight_gain;
 private:
  Tensor x_, s_, u_, z_, d_, w2_;  // cached: input, styles, x*s, conv output before *d, d [N,Cout], W^2 sums
  Tensor fir_;
};

// y = x + noise_const * noise_strength (broadcast over N and C). x [N,C,H,W]; buffer noise_const [H,W]
// (fill it from a checkpoint or init(rng) with N(0,1)); parameter noise_strength [] (starts at 0).
class NoiseConst : public Module {
 public:
  NoiseConst(int h, int w);
  void init(Rng& rng);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) override;
  Parameter noise_strength;
  Tensor noise_const;
};

// StyleGAN2 bias_act: y = act(x + bias[c] * lr_mul) * gain, x [N,C,...] (any trailing dims).
class BiasAct : public Module {
 public:
  BiasAct(int channels, Act act = Act::LReLU, float gain = -1.f, float lr_mul = 1.f);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  Parameter bias;  // [C], zeros
 private:
  Act act_;
  float gain_, lr_mul_;
  Tensor pre_;
};

// PReLU with one slope per channel (torch.nn.PReLU(C)): weight [C] = 0.25.
class PReLU : public Module {
 public:
  explicit PReLU(int channels);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  Parameter weight;
 private:
  Tensor x_;
};

// BatchNorm2d (eps 1e-5, momentum 0.1). Training: normalise with the batch mean and biased variance and
// update running_mean/var (running_var with the unbiased variance, as torch). Eval: running statistics.
// Parameters weight [C] = 1, bias [C] = 0; buffers running_mean [C] = 0, running_var [C] = 1,
// num_batches_tracked [] (stored as float).
class BatchNorm2d : public Module {
 public:
  explicit BatchNorm2d(int channels, float eps = 1e-5f, float momentum = 0.1f);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) override;
  Parameter weight, bias;
  Tensor running_mean, running_var, num_batches_tracked;
 private:
  float eps_, momentum_;
  bool cached_training_ = false;
  Tensor xhat_, inv_std_;  // [N,C,H,W], [C]
};

class MaxPool2d : public Module {  // k x k, stride k
 public:
  explicit MaxPool2d(int k = 2) : k_(k) {}
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  int k_;
  Shape x_shape_;
  std::vector<int64_t> argmax_;
};

// Average pool k x k stride k (AdaptiveAvgPool2d to (H/k, W/k) when k divides), or adaptive to (oh, ow).
class AvgPool2d : public Module {
 public:
  static AvgPool2d kernel(int k) { return AvgPool2d(-k, -k); }
  static AvgPool2d adaptive(int oh, int ow) { return AvgPool2d(oh, ow); }
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  AvgPool2d(int a, int b) : a_(a), b_(b) {}
  int a_, b_;  // > 0: adaptive output size; < 0: -kernel
  Shape x_shape_;
};

// Squeeze-excitation (IR-SE): s = sigmoid(fc2(relu(fc1(mean_hw(x))))), fc = 1x1 conv without bias,
// C -> C/reduction -> C; y = x * s. Parameters "fc1.weight" [C/r,C,1,1], "fc2.weight" [C,C/r,1,1].
class SqueezeExcitation : public Module {
 public:
  SqueezeExcitation(int channels, int reduction = 16);
  void init_kaiming_uniform(Rng& rng);
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  Conv2d fc1, fc2;
 private:
  Tensor x_, h_, s_;  // input, relu input, sigmoid output [N,C,1,1]
};

// Resampling as modules (no parameters).
class ResizeBilinear : public Module {
 public:
  ResizeBilinear(int oh, int ow, bool align_corners) : oh_(oh), ow_(ow), ac_(align_corners) {}
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  int oh_, ow_;
  bool ac_;
  Shape x_shape_;
};
class Upsample2d : public Module {  // StyleGAN2 upsample2d (FIR, exact 2x)
 public:
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  Shape x_shape_;
};

// [N, ...] -> [N, prod(...)] (a view); backward restores the shape.
class Flatten : public Module {
 public:
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  Shape x_shape_;
};
// Reshape to a fixed shape (may contain one -1), e.g. [-1,512,4,4].
class Reshape : public Module {
 public:
  explicit Reshape(Shape s) : shape_(std::move(s)) {}
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  Shape shape_, x_shape_;
};

class Normalize2ndMoment : public Module {  // over dim 1 of [N,F]
 public:
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  Tensor x_;
};
class MinibatchStd : public Module {  // [N,C,H,W] -> [N,C+1,H,W], group size G
 public:
  explicit MinibatchStd(int group = 4) : group_(group) {}
  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& gy) override;
 private:
  int group_;
  Tensor x_;
};

}  // namespace perm::nn
