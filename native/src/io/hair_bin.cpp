// CT2Hair `.bin` strands: int32 #C, then per strand int32 n + n*7 float32 (x y z and four more values per point),
// little-endian, no header. We keep x y z; we write the other four as zeros.
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {
namespace {
constexpr size_t kFloatsPerPoint = 7;
constexpr size_t kPointBytes = 4 * kFloatsPerPoint;
}  // namespace

Strands parse_ct2hair_bin(const uint8_t* data, size_t size, const std::string& name) {
  ByteReader r(data, size, name);
  const int32_t count = r.read<int32_t>("header field num_strands");
  if (count < 0) fail(name, "num_strands is negative (" + std::to_string(count) + ")");
  if (size_t(count) > r.remaining() / 4)
    fail(name, "num_strands claims " + std::to_string(count) + " strands but only " + std::to_string(r.remaining()) +
                   " bytes remain (4 bytes per strand at least)");
  // Pass 1: point counts, each checked against the bytes left; nothing is allocated from a count not yet checked.
  Strands s;
  s.offsets.resize(size_t(count) + 1);
  std::vector<const uint8_t*> starts(static_cast<size_t>(count));
  size_t total = 0;
  for (int32_t i = 0; i < count; ++i) {
    auto field = [i] { return "strand " + std::to_string(i); };
    if (r.remaining() < 4)
      fail(name, field() + " point count needs 4 bytes but only " + std::to_string(r.remaining()) + " remain");
    const int32_t n = load<int32_t>(r.take(4, "strand point count"));
    if (n < 0) fail(name, field() + " has a negative point count (" + std::to_string(n) + ")");
    if (size_t(n) > r.remaining() / kPointBytes)
      fail(name, field() + " claims " + std::to_string(n) + " points (" + std::to_string(kPointBytes * size_t(n)) +
                     " bytes at 7 floats per point) but only " + std::to_string(r.remaining()) + " bytes remain");
    starts[size_t(i)] = r.take(kPointBytes * size_t(n), "strand points");
    total += size_t(n);
    if (total > size_t(std::numeric_limits<int32_t>::max())) fail(name, field() + ": more than 2^31-1 points in total");
    s.offsets[size_t(i) + 1] = int32_t(total);
  }
  if (r.remaining() != 0)
    fail(name, std::to_string(r.remaining()) + " unexpected bytes after the last strand (" + std::to_string(count) +
                   " strands of 7 floats per point); not a CT2Hair .bin file?");
  // Pass 2: x y z of every point.
  reserve_huge(s.points, 3 * total);
  s.points.resize(3 * total);
  #pragma omp parallel for schedule(static) if (total > (1u << 16))
  for (int32_t i = 0; i < count; ++i) {
    const size_t n = s.strand_size(size_t(i));
    float* dst = s.strand(size_t(i));
    for (size_t k = 0; k < n; ++k) load_floats_le(dst + 3 * k, starts[size_t(i)] + kPointBytes * k, 3);
  }
  return s;
}

std::vector<uint8_t> encode_ct2hair_bin(const Strands& s) {
  if (s.num_strands() > size_t(std::numeric_limits<int32_t>::max()))
    throw std::invalid_argument(".bin writer: too many strands for an int32 count");
  std::vector<uint8_t> out;
  reserve_huge(out, 4 + 4 * s.num_strands() + kPointBytes * s.num_points());
  out.resize(4 + 4 * s.num_strands() + kPointBytes * s.num_points());
  uint8_t* q = out.data();
  auto put = [&q](auto v) {
    if (!kHostLittleEndian) v = byteswap_value(v);
    std::memcpy(q, &v, sizeof(v));
    q += sizeof(v);
  };
  put(int32_t(s.num_strands()));
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const size_t n = s.strand_size(i);
    put(int32_t(n));
    const float* p = s.strand(i);
    for (size_t k = 0; k < 3 * n; k += 3) {
      put(p[k]);
      put(p[k + 1]);
      put(p[k + 2]);
      for (size_t extra = 3; extra < kFloatsPerPoint; ++extra) put(0.0f);
    }
  }
  return out;
}

}  // namespace perm::io_detail
