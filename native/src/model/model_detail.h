// Internals shared by the model networks.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>

#include "perm/nn/tensor.h"

namespace perm::model::detail {

inline void check_finite(const nn::Tensor& t, const std::string& what) {
  for (int64_t i = 0; i < t.numel(); ++i)
    if (!std::isfinite(t[i]))
      throw std::invalid_argument(what + ": value " + std::to_string(i) + " is not finite");
}

// W [w_dim] / [1,w_dim] or W+ [ws,w_dim] / [1,ws,w_dim] -> W+ [ws,w_dim] (a copy).
inline nn::Tensor to_wplus(const nn::Tensor& t, int ws, int w_dim, const std::string& what) {
  const auto& s = t.shape();
  nn::Tensor out({ws, w_dim});
  const bool w = (s.size() == 1 && s[0] == w_dim) || (s.size() == 2 && s[0] == 1 && s[1] == w_dim && ws != 1);
  const bool wp = (s.size() == 2 && s[0] == ws && s[1] == w_dim) || (s.size() == 3 && s[0] == 1 && s[1] == ws && s[2] == w_dim);
  if (w) {
    for (int i = 0; i < ws; ++i) std::memcpy(out.data() + size_t(i) * w_dim, t.data(), sizeof(float) * w_dim);
  } else if (wp) {
    std::memcpy(out.data(), t.data(), sizeof(float) * out.numel());
  } else {
    throw std::invalid_argument(what + ": expected shape [" + std::to_string(w_dim) + "] (W) or [" +
                                std::to_string(ws) + "," + std::to_string(w_dim) + "] (W+), got " +
                                nn::shape_str(s));
  }
  check_finite(out, what);
  return out;
}

// Configuration sizes must be positive; the message names the field.
inline void check_positive(int v, const std::string& what) {
  if (v <= 0) throw std::invalid_argument(what + ": expected a positive integer, got " + std::to_string(v));
}

}  // namespace perm::model::detail
