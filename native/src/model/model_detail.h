// Internals shared by the model networks.
#pragma once

#include <stdexcept>
#include <string>

namespace perm::model::detail {

// Configuration sizes must be positive; the message names the field.
inline void check_positive(int v, const std::string& what) {
  if (v <= 0) throw std::invalid_argument(what + ": expected a positive integer, got " + std::to_string(v));
}

}  // namespace perm::model::detail
