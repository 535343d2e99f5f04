#include "perm/strands.h"

#include "perm/memory.h"

#include <stdexcept>

namespace perm {

size_t Strands::uniform_size() const {
  const size_t c = num_strands();
  if (c == 0) return 0;
  const size_t n = strand_size(0);
  for (size_t i = 1; i < c; ++i)
    if (strand_size(i) != n) return 0;
  return n;
}

void Strands::add_strand(const float* xyz, size_t n) {
  if (offsets.empty()) offsets.push_back(0);
  points.insert(points.end(), xyz, xyz + 3 * n);
  offsets.push_back(int32_t(points.size() / 3));
}

Strands Strands::uniform(size_t count, size_t n) {
  Strands s;
  reserve_huge(s.points, count * n * 3);  // before the zero fill touches it
  s.points.assign(count * n * 3, 0.0f);
  s.offsets.resize(count + 1);
  for (size_t i = 0; i <= count; ++i) s.offsets[i] = int32_t(i * n);
  return s;
}

void Strands::validate(const std::string& what) const {
  if (offsets.empty() || offsets[0] != 0)
    throw std::invalid_argument(what + ": offsets must start with 0");
  if (points.size() % 3 != 0)
    throw std::invalid_argument(what + ": points size " + std::to_string(points.size()) +
                                " is not a multiple of 3");
  for (size_t i = 1; i < offsets.size(); ++i)
    if (offsets[i] < offsets[i - 1])
      throw std::invalid_argument(what + ": offsets decrease at strand " + std::to_string(i - 1));
  if (size_t(offsets.back()) != num_points())
    throw std::invalid_argument(what + ": offsets end at " + std::to_string(offsets.back()) + " but there are " +
                                std::to_string(num_points()) + " points");
}

}  // namespace perm
