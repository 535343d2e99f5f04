// Module helpers and Sequential.
#include "perm/nn/module.h"

#include <stdexcept>

namespace perm::nn {

namespace {
thread_local bool g_grad_enabled = true;
thread_local bool g_param_grads = true;
thread_local bool g_bf16_convs = false;
}  // namespace

bool bf16_convolutions_enabled() { return g_bf16_convs; }
void set_bf16_convolutions_enabled(bool on) { g_bf16_convs = on; }

bool grad_enabled() { return g_grad_enabled; }
void set_grad_enabled(bool on) { g_grad_enabled = on; }
bool param_grads_enabled() { return g_param_grads; }
void set_param_grads_enabled(bool on) { g_param_grads = on; }

void expect_saved(const Tensor& t, const char* who) {
  if (t.ndim() == 0 && t.numel() == 0)  // a default (never assigned) tensor; saved tensors have a shape
    throw std::logic_error(std::string(who) + ": backward without a forward in grad mode");
}

std::vector<NamedParameter> Module::parameters(const std::string& prefix) {
  std::vector<NamedParameter> out;
  collect_parameters(prefix, out);
  return out;
}

std::vector<NamedBuffer> Module::buffers(const std::string& prefix) {
  std::vector<NamedBuffer> out;
  collect_buffers(prefix, out);
  return out;
}

void Module::zero_grad() {
  for (auto& p : parameters()) p.param->zero_grad();
}

Sequential& Sequential::add(const std::string& name, std::unique_ptr<Module> m) {
  if (!m) throw std::invalid_argument("Sequential::add: null module '" + name + "'");
  for (auto& c : children_)
    if (c.first == name) throw std::invalid_argument("Sequential::add: duplicate child name '" + name + "'");
  m->set_training(training_);
  children_.emplace_back(name, std::move(m));
  return *this;
}

Tensor Sequential::forward(const Tensor& x) {
  Tensor h = x;
  for (auto& c : children_) h = c.second->forward(h);
  return h;
}

Tensor Sequential::backward(const Tensor& gy) {
  Tensor g = gy;
  for (auto it = children_.rbegin(); it != children_.rend(); ++it) g = it->second->backward(g);
  return g;
}

void Sequential::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  for (auto& c : children_) c.second->collect_parameters(prefix + c.first + ".", out);
}

void Sequential::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  for (auto& c : children_) c.second->collect_buffers(prefix + c.first + ".", out);
}

void Sequential::set_training(bool on) {
  training_ = on;
  for (auto& c : children_) c.second->set_training(on);
}

}  // namespace perm::nn
