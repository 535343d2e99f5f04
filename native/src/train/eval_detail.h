// Internal to `perm eval` (eval_model.cpp: the measurements, eval_report.cpp: the report and JSON).
#pragma once

#include <cstdio>
#include <string>

namespace perm::train::detail {

// printf of one number.
inline std::string fmt(const char* f, double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, f, v);
  return buf;
}

}  // namespace perm::train::detail
