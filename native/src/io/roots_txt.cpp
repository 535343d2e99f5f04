// Perm root files (PERM_REFERENCE §3.3): N, then 2N lines alternating position and normal.
#include <algorithm>
#include <functional>
#include <limits>

#include "io/io_detail.h"

namespace perm {

using namespace io_detail;

RootSet parse_roots(const std::string& text, const std::string& name, std::vector<size_t>* bad_normals) {
  if (bad_normals) bad_normals->clear();
  LineReader lines(text);
  std::string_view line;
  auto next_nonblank = [&](std::string_view& l) {
    while (lines.next(l)) {
      size_t pos = 0;
      if (!next_token(l, pos).empty()) return true;
    }
    return false;
  };
  if (!next_nonblank(line)) fail(name, "empty file; expected the root count N on line 1");
  size_t pos = 0;
  const std::string_view ntok = next_token(line, pos);
  long long n = -1;
  if (!parse_int(ntok, n) || n < 0)
    fail(name, "line " + std::to_string(lines.line_no()) + ": root count must be a non-negative integer, got " +
                   quote(ntok));
  if (!next_token(line, pos).empty())
    fail(name, "line " + std::to_string(lines.line_no()) + ": expected only the root count N");
  // Each root needs two lines of at least "0 0 0" (6 bytes each): bound N by the text left before allocating.
  const size_t left = text.size() - lines.offset();
  if (uint64_t(n) > left / 12 + 1)
    fail(name, "root count N = " + std::to_string(n) + " but only " + std::to_string(left) +
                   " bytes follow (two lines of 3 numbers per root)");
  RootSet r;
  r.positions.resize(3 * size_t(n));
  r.normals.resize(3 * size_t(n));
  for (size_t i = 0; i < size_t(n); ++i) {
    for (int which = 0; which < 2; ++which) {
      const char* field = which == 0 ? "position" : "normal";
      if (!next_nonblank(line))
        fail(name, "root " + std::to_string(i) + " " + field + ": file ends (N = " + std::to_string(n) + " roots)");
      float* dst = (which == 0 ? r.positions.data() : r.normals.data()) + 3 * i;
      pos = 0;
      for (int k = 0; k < 3; ++k) {
        const std::string_view tok = next_token(line, pos);
        // A normal may be nan or inf (reported below); a position must be finite.
        if (!parse_float(tok, dst[k]) || (which == 0 && !std::isfinite(dst[k])))
          fail(name, "line " + std::to_string(lines.line_no()) + ": root " + std::to_string(i) + " " + field + " " +
                         "xyz"[k] + ": expected a finite number, got " + (tok.empty() ? "nothing" : quote(tok)));
      }
      if (!next_token(line, pos).empty())
        fail(name, "line " + std::to_string(lines.line_no()) + ": root " + std::to_string(i) + " " + field +
                       ": more than 3 numbers");
    }
    float* nrm = r.normals.data() + 3 * i;
    const double len = std::sqrt(double(nrm[0]) * nrm[0] + double(nrm[1]) * nrm[1] + double(nrm[2]) * nrm[2]);
    if (!(len > 0) || !std::isfinite(len)) {
      std::fill(nrm, nrm + 3, 0.0f);
      if (bad_normals) bad_normals->push_back(i);
      continue;
    }
    for (int k = 0; k < 3; ++k) nrm[k] = float(nrm[k] / len);
  }
  if (next_nonblank(line))
    fail(name, "line " + std::to_string(lines.line_no()) + ": text after the " + std::to_string(n) + " roots");
  return r;
}

RootSet read_roots(const std::string& path, std::vector<size_t>* bad_normals) {
  const FileBuffer bytes(path);
  return parse_roots(std::string(reinterpret_cast<const char*>(bytes.data()), bytes.size()), path, bad_normals);
}

void fill_root_normals(RootSet& roots, const std::vector<size_t>& bad,
                       const std::function<void(const float* position, float* normal)>& fallback) {
  if (roots.normals.size() != roots.positions.size()) roots.normals.resize(roots.positions.size(), 0.0f);
  for (size_t i : bad) {
    if (i >= roots.size())
      throw std::invalid_argument("fill_root_normals: root " + std::to_string(i) + " of " +
                                  std::to_string(roots.size()));
    float n[3] = {0, 0, 0};
    fallback(roots.positions.data() + 3 * i, n);
    const double len = std::sqrt(double(n[0]) * n[0] + double(n[1]) * n[1] + double(n[2]) * n[2]);
    float* dst = roots.normals.data() + 3 * i;
    for (int k = 0; k < 3; ++k) dst[k] = len > 0 && std::isfinite(len) ? float(n[k] / len) : 0.0f;
  }
}

std::string format_roots(const RootSet& roots) {
  const size_t n = roots.size();
  if (roots.positions.size() != 3 * n)
    throw std::invalid_argument("roots: positions size " + std::to_string(roots.positions.size()) +
                                " is not a multiple of 3");
  if (roots.normals.size() != 3 * n)
    throw std::invalid_argument("roots: the Perm root format needs one normal per root (" + std::to_string(n) +
                                " roots, " + std::to_string(roots.normals.size() / 3) + " normals)");
  std::string t;
  t.reserve(n * 60 + 16);
  append_int(t, (long long)n);
  t += '\n';
  for (size_t i = 0; i < n; ++i) {
    const float* p = roots.positions.data() + 3 * i;
    const float* q = roots.normals.data() + 3 * i;
    if (!std::isfinite(p[0]) || !std::isfinite(p[1]) || !std::isfinite(p[2]))
      throw std::invalid_argument("roots: position " + std::to_string(i) + " is not finite");
    if (!std::isfinite(q[0]) || !std::isfinite(q[1]) || !std::isfinite(q[2]) || (q[0] == 0 && q[1] == 0 && q[2] == 0))
      throw std::invalid_argument("roots: normal " + std::to_string(i) + " is zero or not finite");
    for (const float* v : {p, q}) {
      append_float(t, v[0]);
      t += ' ';
      append_float(t, v[1]);
      t += ' ';
      append_float(t, v[2]);
      t += '\n';
    }
  }
  return t;
}

void write_roots(const std::string& path, const RootSet& roots) {
  std::string t;
  try {
    t = format_roots(roots);
  } catch (const std::exception& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
  write_file_atomic(path, reinterpret_cast<const uint8_t*>(t.data()), t.size());
}

}  // namespace perm
