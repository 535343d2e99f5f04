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

void put(TensorFile& file, const std::string& name, const nn::Tensor& t) {
  if (file.tensors.count(name)) throw std::invalid_argument("add_weights: duplicate tensor name '" + name + "'");
  Tensor out;
  out.dtype = DType::F32;
  out.shape.assign(t.shape().begin(), t.shape().end());
  out.data.resize(size_t(t.numel()) * sizeof(float));
  if (t.numel()) std::memcpy(out.data.data(), t.data(), out.data.size());  // little-endian hosts only (x86, arm)
  file.tensors[name] = std::move(out);
}

}  // namespace

void add_weights(TensorFile& file, const std::vector<nn::NamedParameter>& params,
                 const std::vector<nn::NamedBuffer>& buffers, const std::string& prefix) {
  for (const auto& p : params) put(file, prefix + p.name, p.param->value);
  for (const auto& b : buffers) put(file, prefix + b.name, *b.buffer);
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
    if (t.dtype != DType::F32)
      throw std::invalid_argument(file.source + ": tensor '" + key + "' has dtype " + dtype_name(t.dtype) +
                                  ", expected F32");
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
  for (const auto& [src, dst] : plan)
    if (dst->numel()) std::memcpy(dst->data(), src->data.data(), size_t(dst->numel()) * sizeof(float));
}

}  // namespace perm::model
