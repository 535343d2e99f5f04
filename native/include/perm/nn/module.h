// Module: the composition interface of the neural engine (no autograd tape; explicit modules).
//
// forward(x) computes the output and caches what backward needs while grad mode is on (the default, in
// training and in eval mode alike); with grad mode off (NoGrad, a thread-local switch like torch.no_grad) it
// keeps nothing for backward and drops what an earlier forward kept, so inference holds no saved activations,
// and a backward after such a forward throws. The outputs are the same bits either way. backward(gy) takes the
// gradient of the loss w.r.t. the last forward's output, returns the gradient w.r.t. its input, and ADDS
// the parameter gradients to Parameter::grad (zero them with zero_grad() before a step). One forward
// per backward: a module used twice in a graph needs two instances (or run backward between).
// Modules with several inputs or outputs (modulated conv, concat) have their own typed forward/backward.
#pragma once

#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "perm/nn/tensor.h"

namespace perm::nn {

// Grad mode of the calling thread (on by default). OpenMP worker threads have their own: set it inside a
// parallel section that runs forwards (the model's concurrent branches do).
bool grad_enabled();
void set_grad_enabled(bool on);
// Sets grad mode for a scope and restores the previous one.
class GradMode {
 public:
  explicit GradMode(bool on) : prev_(grad_enabled()) { set_grad_enabled(on); }
  ~GradMode() { set_grad_enabled(prev_); }
  GradMode(const GradMode&) = delete;
  GradMode& operator=(const GradMode&) = delete;
 private:
  bool prev_;
};
// Inference scope: forwards keep nothing for backward.
class NoGrad : public GradMode {
 public:
  NoGrad() : GradMode(false) {}
};
// Parameter gradients of the calling thread's backwards (on by default). Off (NoParamGrads): a backward
// returns the same input gradients, bit for bit, but neither computes nor allocates Parameter::grad (a latent
// fit differentiates w.r.t. its inputs only: the weight-gradient GEMMs and ~a copy of the weights are saved).
bool param_grads_enabled();
void set_param_grads_enabled(bool on);
class NoParamGrads {
 public:
  NoParamGrads() : prev_(param_grads_enabled()) { set_param_grads_enabled(false); }
  ~NoParamGrads() { set_param_grads_enabled(prev_); }
  NoParamGrads(const NoParamGrads&) = delete;
  NoParamGrads& operator=(const NoParamGrads&) = delete;
 private:
  bool prev_;
};
// bfloat16 convolutions in the calling thread's inference forwards (off by default): with grad mode off, a
// stride-1 convolution that runs direct (3x3 ...) rounds its input and weights to bfloat16 and sums in float32
// where the CPU has AVX512-BF16 (bf16_convolutions_available()); elsewhere, and in grad mode, float32 as always.
bool bf16_convolutions_enabled();
void set_bf16_convolutions_enabled(bool on);
bool bf16_convolutions_available();  // this CPU has the kernels (and the AVX-512 set is the one in use)
class Bf16Convolutions {
 public:
  explicit Bf16Convolutions(bool on) : prev_(bf16_convolutions_enabled()) { set_bf16_convolutions_enabled(on); }
  ~Bf16Convolutions() { set_bf16_convolutions_enabled(prev_); }
  Bf16Convolutions(const Bf16Convolutions&) = delete;
  Bf16Convolutions& operator=(const Bf16Convolutions&) = delete;
 private:
  bool prev_;
};
// A forward's saved tensor: `t` in grad mode, else empty (so nothing stays referenced).
inline Tensor saved(const Tensor& t) { return grad_enabled() ? t : Tensor(); }
// Throws std::logic_error("<who>: backward without a forward in grad mode") unless `t` was saved.
void expect_saved(const Tensor& t, const char* who);

struct NamedParameter {
  std::string name;  // dotted, e.g. "b8.conv0.weight"
  Parameter* param;
};
struct NamedBuffer {
  std::string name;  // e.g. "bn.running_mean"
  Tensor* buffer;    // non-trainable state, saved and loaded with the parameters
};

class Module {
 public:
  virtual ~Module() = default;
  virtual Tensor forward(const Tensor& x) = 0;
  virtual Tensor backward(const Tensor& grad_out) = 0;

  // Append this module's parameters / buffers with names prefix + local name (prefix is "" or ends with
  // '.'). Also sets Parameter::name. Default: none.
  virtual void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {}
  virtual void collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {}
  // Training mode matters for batch norm only; propagates to children.
  virtual void set_training(bool on) { training_ = on; }
  bool training() const { return training_; }

  std::vector<NamedParameter> parameters(const std::string& prefix = "");
  std::vector<NamedBuffer> buffers(const std::string& prefix = "");
  void zero_grad();

 protected:
  bool training_ = true;
};

// Children run in order; child i is named by its given name (e.g. "0", "conv"), like torch.nn.Sequential.
class Sequential : public Module {
 public:
  Sequential() = default;
  Sequential& add(const std::string& name, std::unique_ptr<Module> m);
  template <class M, class... A>
  M& emplace(const std::string& name, A&&... args) {
    auto p = std::make_unique<M>(std::forward<A>(args)...);
    M& ref = *p;
    add(name, std::move(p));
    return ref;
  }
  size_t size() const { return children_.size(); }
  Module& operator[](size_t i) { return *children_[i].second; }

  Tensor forward(const Tensor& x) override;
  Tensor backward(const Tensor& grad_out) override;
  void collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) override;
  void collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) override;
  void set_training(bool on) override;

 private:
  std::vector<std::pair<std::string, std::unique_ptr<Module>>> children_;
};

}  // namespace perm::nn
