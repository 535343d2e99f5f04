// Tensor: the float32 NCHW array of the neural engine, and Parameter = value + grad + name.
//
// A Tensor is a handle to shared, 64-byte aligned, contiguous storage with a shape of 0..4 dims
// (row-major, last dim fastest). Like PyTorch: copying a Tensor shares its storage (cheap; modules cache
// their inputs this way), reshape() is a view, clone() makes a deep copy. A default Tensor is empty
// (numel 0, no storage). Shapes are validated; bad ones throw std::invalid_argument.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <initializer_list>
#include <memory>
#include <string>
#include <vector>

namespace perm::nn {

using Shape = std::vector<int64_t>;  // 0..4 dims, each >= 0

std::string shape_str(const Shape& s);  // "[2,3,4]"

class Tensor {
 public:
  Tensor() = default;
  explicit Tensor(const Shape& shape);  // uninitialised storage
  static Tensor zeros(const Shape& shape);
  static Tensor full(const Shape& shape, float value);
  static Tensor from(const Shape& shape, const std::vector<float>& values);  // values.size() == numel

  const Shape& shape() const { return shape_; }
  int ndim() const { return int(shape_.size()); }
  int64_t dim(int i) const;  // negative i counts from the end; throws if out of range
  int64_t numel() const { return numel_; }
  bool empty() const { return numel_ == 0; }
  bool same_shape(const Tensor& o) const { return shape_ == o.shape_; }

  float* data() { return data_; }
  const float* data() const { return data_; }
  float* begin() { return data_; }
  float* end() { return data_ + numel_; }
  const float* begin() const { return data_; }
  const float* end() const { return data_ + numel_; }
  float& operator[](int64_t i) { return data_[i]; }
  float operator[](int64_t i) const { return data_[i]; }

  // Element access by index (1..4 indices, must match ndim); bounds-checked, for tests and small code.
  float& at(std::initializer_list<int64_t> idx);
  float at(std::initializer_list<int64_t> idx) const;

  // A view of the same storage with another shape of the same numel; one entry may be -1 (inferred).
  Tensor reshape(const Shape& shape) const;
  // [N, rest...] -> [N, prod(rest)]
  Tensor flatten() const;
  Tensor clone() const;
  bool shares_storage(const Tensor& o) const { return storage_ && storage_ == o.storage_; }

  Tensor& fill(float v);
  Tensor& zero() { return fill(0.f); }
  Tensor& add_(const Tensor& o, float alpha = 1.f);  // this += alpha * o (same numel)
  Tensor& mul_(float s);

  // Throws std::invalid_argument("<what>: expected shape <s>, got <shape>") unless shape() == s; -1 in s
  // matches any extent.
  void expect_shape(const Shape& s, const std::string& what) const;
  void expect_ndim(int n, const std::string& what) const;

  double sum() const;                   // double accumulation
  float max_abs_diff(const Tensor& o) const;  // same numel

 private:
  Shape shape_;
  int64_t numel_ = 0;
  std::shared_ptr<float> storage_;
  float* data_ = nullptr;
};

// Tensor storage of 1 MiB and more is recycled through a process-wide pool (at most a quarter of
// the physical memory, 1..8 GiB, kept) so
// repeated forward/backward passes do not page-fault on fresh memory. This returns the cached blocks to
// the system (e.g. after a fit, so Blender gets its memory back).
void release_cached_memory();

// A trainable tensor: `value` and the gradient `grad` (same shape, accumulated by backward; zero it with
// zero_grad). `name` is set by Module::parameters (dotted, like a PyTorch state-dict key).
// The gradient is allocated on first use (a backward, zero_grad(), an optimiser): until then `grad` is empty,
// so a model that only runs inference (loaded, or initialised at random) holds no gradient storage.
struct Parameter {
  Tensor value;
  Tensor grad;  // empty until grad_buffer() / zero_grad(); then value's shape
  std::string name;
  Parameter() = default;
  explicit Parameter(const Shape& s) : value(Tensor::zeros(s)) {}
  bool has_grad() const { return grad.numel() == value.numel() && grad.same_shape(value); }
  // `grad`, allocated as zeros first if it is not there yet (what backward adds into).
  Tensor& grad_buffer() {
    if (!has_grad()) grad = Tensor::zeros(value.shape());
    return grad;
  }
  void zero_grad() { grad_buffer().zero(); }
  void free_grad() { grad = Tensor(); }  // back to no gradient storage
};

// Deterministic random numbers (xoshiro256** seeded by splitmix64; Gaussian by Box-Muller): the same seed
// gives the same numbers on every platform and compiler (std::normal_distribution does not).
class Rng {
 public:
  explicit Rng(uint64_t seed = 0);
  uint64_t next_u64();
  float uniform();        // [0, 1)
  float normal();         // N(0, 1)
  void fill_normal(Tensor& t, float mean = 0.f, float std = 1.f);
  void fill_uniform(Tensor& t, float lo, float hi);

 private:
  std::array<uint64_t, 4> s_{};
  bool has_spare_ = false;
  float spare_ = 0.f;
};

}  // namespace perm::nn
