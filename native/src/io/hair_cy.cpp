// Cem Yuksel's `.hair` format: a 128-byte header, then optional segments / points / thickness /
// transparency / colour arrays in that order (each present when its bit in the header flags is set).
// Unknown flag bits are ignored: any array they stood for shows up as a length mismatch.
#include <algorithm>
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {
namespace {

constexpr uint32_t kSegmentsBit = 1u << 0;
constexpr uint32_t kPointsBit = 1u << 1;
constexpr uint32_t kThicknessBit = 1u << 2;
constexpr uint32_t kTransparencyBit = 1u << 3;
constexpr uint32_t kColorsBit = 1u << 4;
constexpr size_t kHeaderSize = 128;
constexpr size_t kInfoSize = 88;

}  // namespace

Strands parse_cy_hair(const uint8_t* data, size_t size, const std::string& name, HairAttributes* attributes) {
  ByteReader r(data, size, name);
  if (size < kHeaderSize)
    fail(name, "file has " + std::to_string(size) + " bytes, shorter than the 128-byte .hair header");
  const uint8_t* magic = r.take(4, "magic");
  if (std::memcmp(magic, "HAIR", 4) != 0) fail(name, "bad magic (expected \"HAIR\"); not a Cem Yuksel .hair file");
  const uint32_t hair_count = r.read<uint32_t>("hair_count");
  const uint32_t point_count = r.read<uint32_t>("point_count");
  const uint32_t flags = r.read<uint32_t>("flags");
  HairAttributes a;
  a.default_segments = r.read<uint32_t>("default_segments");
  a.default_thickness = r.read<float>("default_thickness");
  a.default_transparency = r.read<float>("default_transparency");
  for (float& c : a.default_color) c = r.read<float>("default_color");
  const uint8_t* info = r.take(kInfoSize, "info");
  a.info.assign(reinterpret_cast<const char*>(info), std::find(info, info + kInfoSize, 0) - info);
  a.has_segments_array = (flags & kSegmentsBit) != 0;

  if (!(flags & kPointsBit)) fail(name, "flags say the file has no points array; nothing to read");

  // Sizes of every array the flags announce, checked against the file length before anything is allocated.
  const uint64_t seg_bytes = (flags & kSegmentsBit) ? 2ull * hair_count : 0;
  const uint64_t pt_bytes = 12ull * point_count;
  const uint64_t th_bytes = (flags & kThicknessBit) ? 4ull * point_count : 0;
  const uint64_t tr_bytes = (flags & kTransparencyBit) ? 4ull * point_count : 0;
  const uint64_t co_bytes = (flags & kColorsBit) ? 12ull * point_count : 0;
  const uint64_t need = seg_bytes + pt_bytes + th_bytes + tr_bytes + co_bytes;
  if (need != r.remaining())
    fail(name, "header claims hair_count " + std::to_string(hair_count) + " and point_count " +
                   std::to_string(point_count) + " with flags " + std::to_string(flags) + " = " +
                   std::to_string(need) + " bytes of arrays, but the file has " + std::to_string(r.remaining()) +
                   " bytes after the header");
  if (point_count > uint32_t(std::numeric_limits<int32_t>::max()))
    fail(name, "point_count " + std::to_string(point_count) + " exceeds 2^31-1");
  if (!(flags & kSegmentsBit) && hair_count > 0 &&
      (uint64_t(a.default_segments) + 1) * hair_count != point_count)
    fail(name, "no segments array: hair_count " + std::to_string(hair_count) + " x (default_segments " +
                   std::to_string(a.default_segments) + " + 1) != point_count " + std::to_string(point_count));
  // Each strand has at least one point, so hair_count <= point_count bounds the offsets allocation.
  if (hair_count > point_count)
    fail(name, "hair_count " + std::to_string(hair_count) + " exceeds point_count " + std::to_string(point_count));

  Strands s;
  s.offsets.resize(size_t(hair_count) + 1);
  s.offsets[0] = 0;
  if (flags & kSegmentsBit) {
    const uint8_t* seg = r.take(size_t(seg_bytes), "segments array");
    uint64_t total = 0;
    for (uint32_t i = 0; i < hair_count; ++i) {
      total += uint64_t(load<uint16_t>(seg + 2 * size_t(i))) + 1;
      if (total > point_count)
        fail(name, "segments array: strand " + std::to_string(i) + " runs past point_count " +
                       std::to_string(point_count));
      s.offsets[size_t(i) + 1] = int32_t(total);
    }
    if (total != point_count)
      fail(name, "segments array sums to " + std::to_string(total) + " points but point_count is " +
                     std::to_string(point_count));
  } else {
    for (uint32_t i = 0; i < hair_count; ++i)
      s.offsets[size_t(i) + 1] = int32_t(uint64_t(i + 1) * (uint64_t(a.default_segments) + 1));
  }
  if (hair_count == 0 && point_count != 0)
    fail(name, "hair_count is 0 but point_count is " + std::to_string(point_count));

  reserve_huge(s.points, 3 * size_t(point_count));
  s.points.resize(3 * size_t(point_count));
  load_floats_le(s.points.data(), r.take(size_t(pt_bytes), "points array"), 3 * size_t(point_count));
  if (flags & kThicknessBit) {
    a.thickness.resize(point_count);
    load_floats_le(a.thickness.data(), r.take(size_t(th_bytes), "thickness array"), point_count);
  }
  if (flags & kTransparencyBit) {
    a.transparency.resize(point_count);
    load_floats_le(a.transparency.data(), r.take(size_t(tr_bytes), "transparency array"), point_count);
  }
  if (flags & kColorsBit) {
    a.colors.resize(3 * size_t(point_count));
    load_floats_le(a.colors.data(), r.take(size_t(co_bytes), "colour array"), 3 * size_t(point_count));
  }
  if (attributes) *attributes = std::move(a);
  return s;
}

std::vector<uint8_t> encode_cy_hair(const Strands& s, const WriteOptions& options) {
  HairAttributes defaults;
  const HairAttributes& a = options.attributes ? *options.attributes : defaults;
  const size_t c = s.num_strands(), p = s.num_points();
  if (c > std::numeric_limits<uint32_t>::max() || p > std::numeric_limits<uint32_t>::max())
    throw std::invalid_argument(".hair writer: more than 2^32-1 strands or points");
  auto check_size = [&](const std::vector<float>& v, size_t n, const char* what) {
    if (!v.empty() && v.size() != n)
      throw std::invalid_argument(std::string(".hair writer: attributes.") + what + " has " +
                                  std::to_string(v.size()) + " values, expected " + std::to_string(n) +
                                  " (one per point" + (n == 3 * p ? ", RGB)" : ")"));
  };
  check_size(a.thickness, p, "thickness");
  check_size(a.transparency, p, "transparency");
  check_size(a.colors, 3 * p, "colors");
  for (size_t i = 0; i < c; ++i) {
    const size_t n = s.strand_size(i);
    if (n == 0)
      throw std::invalid_argument(".hair writer: strand " + std::to_string(i) +
                                  " has 0 points; .hair stores segments = points - 1 >= 0 (sanitize first)");
    if (n - 1 > 0xffff)
      throw std::invalid_argument(".hair writer: strand " + std::to_string(i) + " has " + std::to_string(n) +
                                  " points; .hair segment counts are 16-bit (at most 65536 points)");
  }
  // A uniform groom needs no segments array: the default segment count says it all.
  const size_t uniform = s.uniform_size();
  const bool write_segments = c > 0 && uniform == 0;
  uint32_t flags = kPointsBit;
  if (write_segments) flags |= kSegmentsBit;
  if (!a.thickness.empty()) flags |= kThicknessBit;
  if (!a.transparency.empty()) flags |= kTransparencyBit;
  if (!a.colors.empty()) flags |= kColorsBit;
  const uint32_t default_segments = uniform > 0 ? uint32_t(uniform - 1) : a.default_segments;

  std::vector<uint8_t> out;
  reserve_huge(out, kHeaderSize + 2 * c + 4 * s.points.size() + 4 * (a.thickness.size() + a.transparency.size() +
                                                              a.colors.size()));
  out.insert(out.end(), {'H', 'A', 'I', 'R'});
  append_le(out, uint32_t(c));
  append_le(out, uint32_t(p));
  append_le(out, flags);
  append_le(out, default_segments);
  append_le(out, a.default_thickness);
  append_le(out, a.default_transparency);
  for (float v : a.default_color) append_le(out, v);
  std::string info = options.attributes ? a.info : options.comment;
  info.resize(kInfoSize, '\0');  // truncates longer text: the field is fixed-size
  out.insert(out.end(), info.begin(), info.end());
  if (write_segments)
    for (size_t i = 0; i < c; ++i) append_le(out, uint16_t(s.strand_size(i) - 1));
  append_floats_le(out, s.points.data(), s.points.size());
  append_floats_le(out, a.thickness.data(), a.thickness.size());
  append_floats_le(out, a.transparency.data(), a.transparency.size());
  append_floats_le(out, a.colors.data(), a.colors.size());
  return out;
}

}  // namespace perm::io_detail
