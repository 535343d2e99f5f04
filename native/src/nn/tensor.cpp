// Tensor storage, shape checks, Rng, initialisers.
#include "perm/nn/tensor.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <mutex>
#include <unordered_map>
#include <new>
#include <sstream>
#include <stdexcept>

#include "perm/nn/init.h"

namespace perm::nn {

std::string shape_str(const Shape& s) {
  std::ostringstream o;
  o << '[';
  for (size_t i = 0; i < s.size(); ++i) o << (i ? "," : "") << s[i];
  o << ']';
  return o.str();
}

namespace {
int64_t checked_numel(const Shape& s) {
  if (s.size() > 4) throw std::invalid_argument("tensor: at most 4 dims, got shape " + shape_str(s));
  int64_t n = 1;
  for (int64_t d : s) {
    if (d < 0) throw std::invalid_argument("tensor: negative extent in shape " + shape_str(s));
    if (d > 0 && n > (int64_t(1) << 40) / d)
      throw std::invalid_argument("tensor: shape " + shape_str(s) + " is too large");
    n *= d;
  }
  return n;
}
}  // namespace

// Storage pool: large blocks freed by a Tensor are kept (up to pool_cap() bytes) and reused for the next
// Tensor of the same size. Without it every big activation is a fresh mmap whose first touch page-faults
// (measured: ~half the time of a 128-channel 256x256 up-sampling conv went to page faults).
namespace {
constexpr size_t kPoolMin = size_t(1) << 20;
// Cap: a quarter of the physical memory, within [1, 8] GiB. A `paper` evaluation keeps ~1.5 GB of
// activations alive for backward and the previous pass's caches are freed while the next one runs, so a
// 1 GiB pool let most of them page-fault afresh on every evaluation.
size_t pool_cap() {
  static const size_t cap = [] {
    const long pages = sysconf(_SC_PHYS_PAGES), page = sysconf(_SC_PAGESIZE);
    const size_t phys = pages > 0 && page > 0 ? size_t(pages) * size_t(page) : (size_t(4) << 30);
    return std::clamp(phys / 4, size_t(1) << 30, size_t(8) << 30);
  }();
  return cap;
}
struct Pool {
  std::mutex mu;
  std::unordered_multimap<size_t, float*> free_blocks;
  size_t cached = 0;
  ~Pool() {
    for (auto& b : free_blocks) std::free(b.second);
  }
};
Pool& pool() {
  static Pool* p = new Pool;  // never destroyed: Tensors may outlive static destruction order
  return *p;
}
float* pool_alloc(size_t bytes) {
  if (bytes >= kPoolMin) {
    Pool& p = pool();
    std::lock_guard<std::mutex> lock(p.mu);
    auto it = p.free_blocks.find(bytes);
    if (it != p.free_blocks.end()) {
      float* q = it->second;
      p.free_blocks.erase(it);
      p.cached -= bytes;
      return q;
    }
  }
  float* q = static_cast<float*>(std::aligned_alloc(64, bytes));
  if (!q) throw std::bad_alloc();
  return q;
}
void pool_free(float* q, size_t bytes) {
  if (bytes >= kPoolMin) {
    Pool& p = pool();
    std::lock_guard<std::mutex> lock(p.mu);
    if (p.cached + bytes <= pool_cap()) {
      p.free_blocks.emplace(bytes, q);
      p.cached += bytes;
      return;
    }
  }
  std::free(q);
}
}  // namespace

void release_cached_memory() {
  Pool& p = pool();
  std::lock_guard<std::mutex> lock(p.mu);
  for (auto& b : p.free_blocks) std::free(b.second);
  p.free_blocks.clear();
  p.cached = 0;
}

Tensor::Tensor(const Shape& shape) : shape_(shape), numel_(checked_numel(shape)) {
  if (numel_ == 0) return;
  size_t bytes = (size_t(numel_) * sizeof(float) + 63) / 64 * 64;
  float* p = pool_alloc(bytes);
  storage_ = std::shared_ptr<float>(p, [bytes](float* q) { pool_free(q, bytes); });
  data_ = p;
}

Tensor Tensor::zeros(const Shape& s) { return full(s, 0.f); }
Tensor Tensor::full(const Shape& s, float v) {
  Tensor t(s);
  t.fill(v);
  return t;
}
Tensor Tensor::from(const Shape& s, const std::vector<float>& values) {
  Tensor t(s);
  if (int64_t(values.size()) != t.numel())
    throw std::invalid_argument("tensor: " + std::to_string(values.size()) + " values for shape " +
                                shape_str(s));
  std::copy(values.begin(), values.end(), t.data());
  return t;
}

int64_t Tensor::dim(int i) const {
  int n = ndim();
  int j = i < 0 ? i + n : i;
  if (j < 0 || j >= n)
    throw std::invalid_argument("tensor: dim " + std::to_string(i) + " of shape " + shape_str(shape_));
  return shape_[j];
}

namespace {
int64_t flat_index(const Shape& s, std::initializer_list<int64_t> idx) {
  if (idx.size() != s.size())
    throw std::invalid_argument("tensor: " + std::to_string(idx.size()) + " indices for shape " +
                                shape_str(s));
  int64_t f = 0;
  size_t k = 0;
  for (int64_t i : idx) {
    if (i < 0 || i >= s[k]) throw std::out_of_range("tensor: index out of range for shape " + shape_str(s));
    f = f * s[k] + i;
    ++k;
  }
  return f;
}
}  // namespace

float& Tensor::at(std::initializer_list<int64_t> idx) { return data_[flat_index(shape_, idx)]; }
float Tensor::at(std::initializer_list<int64_t> idx) const { return data_[flat_index(shape_, idx)]; }

Tensor Tensor::reshape(const Shape& s) const {
  Shape r = s;
  int infer = -1;
  int64_t known = 1;
  for (size_t i = 0; i < r.size(); ++i) {
    if (r[i] == -1) {
      if (infer >= 0) throw std::invalid_argument("tensor: reshape with two -1 in " + shape_str(s));
      infer = int(i);
    } else {
      if (r[i] < 0) throw std::invalid_argument("tensor: reshape to " + shape_str(s));
      known *= r[i];
    }
  }
  if (infer >= 0) {
    if (known == 0 || numel_ % known != 0)
      throw std::invalid_argument("tensor: cannot reshape " + shape_str(shape_) + " to " + shape_str(s));
    r[infer] = numel_ / known;
  }
  if (checked_numel(r) != numel_)
    throw std::invalid_argument("tensor: cannot reshape " + shape_str(shape_) + " to " + shape_str(s));
  Tensor t = *this;
  t.shape_ = r;
  return t;
}

Tensor Tensor::flatten() const {
  if (ndim() < 1) throw std::invalid_argument("tensor: flatten of a 0-d tensor");
  return reshape({shape_[0], -1});
}

Tensor Tensor::clone() const {
  Tensor t(shape_);
  if (numel_) std::memcpy(t.data_, data_, size_t(numel_) * sizeof(float));
  return t;
}

Tensor& Tensor::fill(float v) {
  std::fill(data_, data_ + numel_, v);
  return *this;
}

Tensor& Tensor::add_(const Tensor& o, float alpha) {
  if (o.numel_ != numel_)
    throw std::invalid_argument("tensor: add_ of " + shape_str(o.shape_) + " to " + shape_str(shape_));
  for (int64_t i = 0; i < numel_; ++i) data_[i] += alpha * o.data_[i];
  return *this;
}

Tensor& Tensor::mul_(float s) {
  for (int64_t i = 0; i < numel_; ++i) data_[i] *= s;
  return *this;
}

void Tensor::expect_shape(const Shape& s, const std::string& what) const {
  bool ok = s.size() == shape_.size();
  for (size_t i = 0; ok && i < s.size(); ++i) ok = s[i] == -1 || s[i] == shape_[i];
  if (!ok)
    throw std::invalid_argument(what + ": expected shape " + shape_str(s) + ", got " + shape_str(shape_));
}

void Tensor::expect_ndim(int n, const std::string& what) const {
  if (ndim() != n)
    throw std::invalid_argument(what + ": expected a " + std::to_string(n) + "-d tensor, got shape " +
                                shape_str(shape_));
}

double Tensor::sum() const {
  double s = 0;
  for (int64_t i = 0; i < numel_; ++i) s += data_[i];
  return s;
}

float Tensor::max_abs_diff(const Tensor& o) const {
  if (o.numel_ != numel_) return std::numeric_limits<float>::infinity();
  float m = 0;
  for (int64_t i = 0; i < numel_; ++i) m = std::max(m, std::fabs(data_[i] - o.data_[i]));
  return m;
}

// ---- Rng ------------------------------------------------------------------------------------------------
namespace {
uint64_t splitmix64(uint64_t& x) {
  uint64_t z = (x += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}
inline uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
}  // namespace

Rng::Rng(uint64_t seed) {
  for (auto& w : s_) w = splitmix64(seed);
}

uint64_t Rng::next_u64() {
  uint64_t result = rotl(s_[1] * 5, 7) * 9;
  uint64_t t = s_[1] << 17;
  s_[2] ^= s_[0];
  s_[3] ^= s_[1];
  s_[1] ^= s_[2];
  s_[0] ^= s_[3];
  s_[2] ^= t;
  s_[3] = rotl(s_[3], 45);
  return result;
}

float Rng::uniform() { return float(next_u64() >> 40) * (1.0f / 16777216.0f); }

float Rng::normal() {
  if (has_spare_) {
    has_spare_ = false;
    return spare_;
  }
  // Box-Muller in double from two 53-bit uniforms; u1 in (0, 1].
  double u1 = (double((next_u64() >> 11) + 1)) * (1.0 / 9007199254740992.0);
  double u2 = double(next_u64() >> 11) * (1.0 / 9007199254740992.0);
  double r = std::sqrt(-2.0 * std::log(u1));
  double a = 6.283185307179586 * u2;
  spare_ = float(r * std::sin(a));
  has_spare_ = true;
  return float(r * std::cos(a));
}

void Rng::fill_normal(Tensor& t, float mean, float std) {
  for (float& v : t) v = mean + std * normal();
}

void Rng::fill_uniform(Tensor& t, float lo, float hi) {
  for (float& v : t) v = lo + (hi - lo) * uniform();
}

// ---- initialisers ------------------------------------------------------------------------------------
void init_normal(Tensor& t, Rng& rng, float std) { rng.fill_normal(t, 0.f, std); }

void init_kaiming_normal(Tensor& t, Rng& rng, int64_t fan_in, float gain) {
  if (fan_in <= 0) throw std::invalid_argument("init_kaiming_normal: fan_in must be > 0");
  rng.fill_normal(t, 0.f, gain / std::sqrt(float(fan_in)));
}

void init_torch_default(Tensor& t, Rng& rng, int64_t fan_in) {
  if (fan_in <= 0) throw std::invalid_argument("init_torch_default: fan_in must be > 0");
  float b = 1.f / std::sqrt(float(fan_in));
  rng.fill_uniform(t, -b, b);
}

}  // namespace perm::nn
