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
  return parse_counted_strands(data, size, name, kFloatsPerPoint, "CT2Hair .bin");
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
