// USC-HairSalon / Perm `.data` strands (PERM_REFERENCE §3.1): int32 #C, then per strand int32 n + n*3 float32.
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {

Strands parse_data(const uint8_t* data, size_t size, const std::string& name) {
  ByteReader r(data, size, name);
  const int32_t count = r.read<int32_t>("header field num_strands");
  if (count < 0) fail(name, "num_strands is negative (" + std::to_string(count) + ")");
  // Every strand needs at least its 4-byte point count: bound the offsets allocation by the bytes left.
  if (size_t(count) > r.remaining() / 4)
    fail(name, "num_strands claims " + std::to_string(count) + " strands but only " +
                   std::to_string(r.remaining()) + " bytes remain (4 bytes per strand at least)");
  // Pass 1: point counts, each checked against the bytes left.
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
    if (size_t(n) > r.remaining() / 12)
      fail(name, field() + " claims " + std::to_string(n) + " points (" + std::to_string(12ull * size_t(n)) +
                     " bytes) but only " + std::to_string(r.remaining()) + " bytes remain");
    starts[size_t(i)] = r.take(12 * size_t(n), "strand points");
    total += size_t(n);
    if (total > size_t(std::numeric_limits<int32_t>::max()))
      fail(name, field() + ": more than 2^31-1 points in total");
    s.offsets[size_t(i) + 1] = int32_t(total);
  }
  if (r.remaining() != 0)
    fail(name, std::to_string(r.remaining()) + " unexpected bytes after the last strand (" + std::to_string(count) +
                   " strands); not a .data file?");
  // Pass 2: copy the coordinates.
  reserve_huge(s.points, 3 * total);
  s.points.resize(3 * total);
  for (int32_t i = 0; i < count; ++i) {
    const size_t n = size_t(s.offsets[size_t(i) + 1] - s.offsets[size_t(i)]);
    load_floats_le(s.points.data() + 3 * size_t(s.offsets[size_t(i)]), starts[size_t(i)], 3 * n);
  }
  return s;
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
