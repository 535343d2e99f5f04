// USC-HairSalon / Perm `.data` strands (PERM_REFERENCE §3.1): int32 #C, then per strand int32 n + n*3 float32;
// the counted-strand parser here also reads CT2Hair .bin (7 floats per point).
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {

Strands parse_counted_strands(const uint8_t* data, size_t size, const std::string& name, size_t floats_per_point,
                              const std::string& kind) {
  const size_t point_bytes = 4 * floats_per_point;
  const std::string floats = std::to_string(floats_per_point) + " floats per point";
  const std::string at_floats = floats_per_point == 3 ? "" : " at " + floats;  // said only where not x y z
  const std::string of_floats = floats_per_point == 3 ? "" : " of " + floats;
  ByteReader r(data, size, name);
  const int32_t count = r.read<int32_t>("header field num_strands");
  if (count < 0) fail(name, "num_strands is negative (" + std::to_string(count) + ")");
  // Every strand needs at least its 4-byte point count: bound the offsets allocation by the bytes left.
  if (size_t(count) > r.remaining() / 4)
    fail(name, "num_strands claims " + std::to_string(count) + " strands but only " +
                   std::to_string(r.remaining()) + " bytes remain (4 bytes per strand at least)");
  // Pass 1: point counts, each checked against the bytes left; nothing is allocated from a count not yet checked.
  Strands s;
  s.offsets.resize(size_t(count) + 1);
  s.offsets[0] = 0;
  std::vector<const uint8_t*> starts(static_cast<size_t>(count));
  size_t total = 0;
  for (int32_t i = 0; i < count; ++i) {
    auto field = [i] { return "strand " + std::to_string(i); };
    if (r.remaining() < 4)
      fail(name, field() + " point count needs 4 bytes but only " + std::to_string(r.remaining()) + " remain");
    const int32_t n = load<int32_t>(r.take(4, "strand point count"));
    if (n < 0) fail(name, field() + " has a negative point count (" + std::to_string(n) + ")");
    if (size_t(n) > r.remaining() / point_bytes)
      fail(name, field() + " claims " + std::to_string(n) + " points (" + std::to_string(point_bytes * size_t(n)) +
                     " bytes" + at_floats + ") but only " + std::to_string(r.remaining()) + " bytes remain");
    starts[size_t(i)] = r.take(point_bytes * size_t(n), "strand points");
    total += size_t(n);
    if (total > size_t(std::numeric_limits<int32_t>::max()))
      fail(name, field() + ": more than 2^31-1 points in total");
    s.offsets[size_t(i) + 1] = int32_t(total);
  }
  if (r.remaining() != 0)
    fail(name, std::to_string(r.remaining()) + " unexpected bytes after the last strand (" + std::to_string(count) +
                   " strands" + of_floats + "); not a " + kind + " file?");
  // Pass 2: x y z of every point (all of each point's floats when there are three).
  reserve_huge(s.points, 3 * total);
  s.points.resize(3 * total);
  #pragma omp parallel for schedule(static) if (total > (1u << 16))
  for (int32_t i = 0; i < count; ++i) {
    const size_t n = s.strand_size(size_t(i));
    float* dst = s.strand(size_t(i));
    if (floats_per_point == 3) {
      load_floats_le(dst, starts[size_t(i)], 3 * n);
    } else {
      for (size_t k = 0; k < n; ++k) load_floats_le(dst + 3 * k, starts[size_t(i)] + point_bytes * k, 3);
    }
  }
  return s;
}

Strands parse_data(const uint8_t* data, size_t size, const std::string& name) {
  return parse_counted_strands(data, size, name, 3, ".data");
}

std::vector<uint8_t> encode_data(const Strands& s) {
  if (s.num_strands() > size_t(std::numeric_limits<int32_t>::max()))
    throw std::invalid_argument(".data writer: too many strands for an int32 count");
  std::vector<uint8_t> out;
  reserve_huge(out, 4 + 4 * s.num_strands() + 4 * s.points.size());
  append_le(out, int32_t(s.num_strands()));
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const size_t n = s.strand_size(i);
    append_le(out, int32_t(n));
    append_floats_le(out, s.strand(i), 3 * n);
  }
  return out;
}

}  // namespace perm::io_detail
