#include "perm/model/weights.h"

#include <cstring>
#include <set>
#include <stdexcept>

namespace perm::model {
namespace {

std::string shape_text(const std::vector<int64_t>& s) {
  std::string t = "[";
  for (size_t i = 0; i < s.size(); ++i) t += (i ? ", " : "") + std::to_string(s[i]);
  return t + "]";
}

void put(TensorFile& file, const std::string& name, const nn::Tensor& t, DType dtype) {
  if (file.tensors.count(name)) throw std::invalid_argument("add_weights: duplicate tensor name '" + name + "'");
  Tensor out;
  out.dtype = dtype;
  out.shape.assign(t.shape().begin(), t.shape().end());
  out.data.resize(size_t(t.numel()) * dtype_size(dtype));
  // little-endian hosts only (x86, arm)
  if (dtype == DType::F32) {
    if (t.numel()) std::memcpy(out.data.data(), t.data(), out.data.size());
  } else {
    for (int64_t i = 0; i < t.numel(); ++i) {
      const uint16_t h = float_to_half(t[i]);
      std::memcpy(out.data.data() + 2 * i, &h, 2);
    }
  }
  file.tensors[name] = std::move(out);
}

}  // namespace

uint16_t float_to_half(float f) {
  uint32_t x;
  std::memcpy(&x, &f, 4);
  const uint32_t sign = (x >> 16) & 0x8000u;
  const uint32_t abs = x & 0x7fffffffu;
  if (abs >= 0x7f800000u) return uint16_t(sign | 0x7c00u | (abs > 0x7f800000u ? 0x200u : 0u));  // inf / NaN
  if (abs >= 0x477ff000u) return uint16_t(sign | 0x7c00u);  // rounds past 65504: inf
  if (abs < 0x38800000u) {  // below 2^-14: a subnormal half (or zero)
    if (abs < 0x33000000u) return uint16_t(sign);  // below half the smallest subnormal (2^-25)
    const uint32_t e = abs >> 23, m = (abs & 0x7fffffu) | 0x800000u;
    const uint32_t shift = 126 - e;  // value = m·2^(e-150); half subnormal unit = 2^-24
    uint32_t h = m >> shift;
    const uint32_t rem = m & ((1u << shift) - 1), halfway = 1u << (shift - 1);
    if (rem > halfway || (rem == halfway && (h & 1u))) ++h;
    return uint16_t(sign | h);
  }
  // Normal: rebias the exponent (127 -> 15), round the 23-bit mantissa to 10 bits (nearest even). A carry
  // out of the mantissa correctly bumps the exponent.
  uint32_t h = ((abs - 0x38000000u) >> 13);
  const uint32_t rem = abs & 0x1fffu;
  if (rem > 0x1000u || (rem == 0x1000u && (h & 1u))) ++h;
  return uint16_t(sign | h);
}

float half_to_float(uint16_t h) {
  const uint32_t sign = uint32_t(h & 0x8000u) << 16, e = (h >> 10) & 0x1fu, m = h & 0x3ffu;
  uint32_t x;
  if (e == 0x1f) {
    x = sign | 0x7f800000u | (m << 13);
  } else if (e == 0) {
    if (m == 0) {
      x = sign;
    } else {  // subnormal: m·2^-24
      const float v = float(m) * 5.9604644775390625e-8f;
      std::memcpy(&x, &v, 4);
      x |= sign;
    }
  } else {
    x = sign | ((e + 112u) << 23) | (m << 13);
  }
  float f;
  std::memcpy(&f, &x, 4);
  return f;
}

void add_weights(TensorFile& file, const std::vector<nn::NamedParameter>& params,
                 const std::vector<nn::NamedBuffer>& buffers, const std::string& prefix, DType param_dtype) {
  if (param_dtype != DType::F32 && param_dtype != DType::F16)
    throw std::invalid_argument(std::string("add_weights: parameters are stored as F32 or F16, not ") +
                                dtype_name(param_dtype));
  for (const auto& p : params) put(file, prefix + p.name, p.param->value, param_dtype);
  for (const auto& b : buffers) put(file, prefix + b.name, *b.buffer, DType::F32);
}

void load_weights(const TensorFile& file, const std::vector<nn::NamedParameter>& params,
                  const std::vector<nn::NamedBuffer>& buffers, const std::string& prefix, bool strict) {
  std::vector<std::pair<const Tensor*, nn::Tensor*>> plan;
  std::set<std::string> expected;
  auto check = [&](const std::string& name, nn::Tensor* dst) {
    const std::string key = prefix + name;
    expected.insert(key);
    auto it = file.tensors.find(key);
    if (it == file.tensors.end())
      throw std::invalid_argument(file.source + ": missing tensor '" + key + "' (expected F32 " +
                                  shape_text(dst->shape()) + ")");
    const Tensor& t = it->second;
    if (t.dtype != DType::F32 && t.dtype != DType::F16)
      throw std::invalid_argument(file.source + ": tensor '" + key + "' has dtype " + dtype_name(t.dtype) +
                                  ", expected F32 or F16");
    if (t.shape != std::vector<int64_t>(dst->shape().begin(), dst->shape().end()))
      throw std::invalid_argument(file.source + ": tensor '" + key + "' has shape " + shape_text(t.shape) +
                                  ", expected " + shape_text(dst->shape()) + " for this configuration");
    plan.push_back({&t, dst});
  };
  for (const auto& p : params) check(p.name, &p.param->value);
  for (const auto& b : buffers) check(b.name, b.buffer);
  if (strict)
    for (const auto& [name, t] : file.tensors)
      if (name.compare(0, prefix.size(), prefix) == 0 && !expected.count(name))
        throw std::invalid_argument(file.source + ": unexpected tensor '" + name +
                                    "' (not part of this network's configuration)");
  for (const auto& [src, dst] : plan) {
    if (!dst->numel()) continue;
    if (src->dtype == DType::F32) {
      std::memcpy(dst->data(), src->data.data(), size_t(dst->numel()) * sizeof(float));
    } else {
      float* d = dst->data();
      for (int64_t i = 0; i < dst->numel(); ++i) {
        uint16_t h;
        std::memcpy(&h, src->data.data() + 2 * i, 2);
        d[i] = half_to_float(h);
      }
    }
  }
}

}  // namespace perm::model
