// Output checks the commands run before their work, so that a bad --out fails at once instead of after a
// minute of fitting or sampling (and the work is not thrown away).
#pragma once

#include <stdexcept>
#include <string>

#include "perm/file.h"
#include "perm/io.h"

namespace perm::cli {

// Any output file (JSON, PNG, a model), given as `option`: a writable folder. An empty path (the option not
// given) passes.
inline void check_output(const std::string& option, const std::string& path) {
  if (path.empty()) return;
  try {
    check_writable(path);
  } catch (const std::exception& e) {
    throw std::invalid_argument(option + ": " + e.what());
  }
}

// `path`, given as `option`, must name a hair file we can write: a known extension, in a writable folder.
inline void check_hair_output(const std::string& option, const std::string& path) {
  try {
    hair_format_from_path(path);
  } catch (const std::exception& e) {
    throw std::invalid_argument(option + ": " + e.what());
  }
  check_output(option, path);
}

}  // namespace perm::cli
