// Private helpers shared by the io readers and writers: bounded byte cursor, little-endian loads, file
// slurp / atomic write, and exact float text.
#pragma once

#include "perm/memory.h"

#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "perm/file.h"
#include "perm/io.h"

namespace perm::io_detail {

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
constexpr bool kHostLittleEndian = false;
#else
constexpr bool kHostLittleEndian = true;
#endif

[[noreturn]] inline void fail(const std::string& name, const std::string& what) {
  throw std::runtime_error(name + ": " + what);
}

template <typename T>
inline T byteswap_value(T v) {
  unsigned char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  for (size_t i = 0; i < sizeof(T) / 2; ++i) std::swap(b[i], b[sizeof(T) - 1 - i]);
  std::memcpy(&v, b, sizeof(T));
  return v;
}

// Load a T stored in the given byte order at p (no alignment needed).
template <typename T>
inline T load(const uint8_t* p, bool little_endian = true) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return little_endian == kHostLittleEndian ? v : byteswap_value(v);
}

template <typename T>
inline void append_le(std::vector<uint8_t>& out, T v) {
  if (!kHostLittleEndian) v = byteswap_value(v);
  const auto* b = reinterpret_cast<const uint8_t*>(&v);
  out.insert(out.end(), b, b + sizeof(T));
}

// Copy n little-endian float32 values from src into dst.
inline void load_floats_le(float* dst, const uint8_t* src, size_t n) {
  if (kHostLittleEndian) {
    if (n) std::memcpy(dst, src, n * sizeof(float));
  } else {
    for (size_t i = 0; i < n; ++i) dst[i] = load<float>(src + 4 * i);
  }
}
inline void append_floats_le(std::vector<uint8_t>& out, const float* src, size_t n) {
  if (kHostLittleEndian) {
    const auto* b = reinterpret_cast<const uint8_t*>(src);
    out.insert(out.end(), b, b + n * sizeof(float));
  } else {
    for (size_t i = 0; i < n; ++i) append_le(out, src[i]);
  }
}

// A bounded cursor over bytes: every take() checks the bytes left and names the field on failure.
class ByteReader {
 public:
  ByteReader(const uint8_t* data, size_t size, const std::string& name) : p_(data), end_(data + size), name_(name) {}
  size_t remaining() const { return size_t(end_ - p_); }
  const std::string& name() const { return name_; }
  const uint8_t* take(size_t n, std::string_view field) {
    if (n > remaining())
      fail(name_, std::string(field) + " needs " + std::to_string(n) + " bytes but only " + std::to_string(remaining()) +
                      " remain");
    const uint8_t* q = p_;
    p_ += n;
    return q;
  }
  template <typename T>
  T read(std::string_view field, bool little_endian = true) {
    return load<T>(take(sizeof(T), field), little_endian);
  }

 private:
  const uint8_t* p_;
  const uint8_t* end_;
  std::string name_;
};

// A whole file in memory (read, not mapped: a file truncated while we parse cannot fault us). Large files go
// into anonymous memory advised for transparent huge pages: on our VMs page faults dominate the read time.
class FileBuffer {
 public:
  explicit FileBuffer(const std::string& path);  // errors name the path
  ~FileBuffer();
  FileBuffer(const FileBuffer&) = delete;
  FileBuffer& operator=(const FileBuffer&) = delete;
  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  uint8_t* data_ = nullptr;
  size_t size_ = 0;
  size_t mapped_ = 0;  // bytes mmap'ed (0: data_ points into small_)
  std::vector<uint8_t> small_;
};

// advise_huge / reserve_huge: perm/memory.h (shared with the other areas).
using perm::advise_huge;
using perm::reserve_huge;
using perm::kHugeThreshold;

// Shortest text that parses back to the same float (std::to_chars), appended to out.
inline void append_float(std::string& out, float v) {
  char buf[32];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);
  out.append(buf, r.ptr);
}
inline void append_int(std::string& out, long long v) {
  char buf[24];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);
  out.append(buf, r.ptr);
}

// Points as text, shortest round-trip floats: point i is `first` (i == 0) or `before`, then x `sep` y `sep` z,
// then `after`. Formatted in chunks in parallel (OpenMP) and returned in order, so the bytes do not depend on
// the thread count.
struct PointText {
  const char* first;
  const char* before;
  const char* sep;
  const char* after;
};
std::vector<std::string> format_points(const float* xyz, size_t count, const PointText& format);

// Append one line "<prefix>x y z\n" per point to out (format_points).
// `reserve_extra`: bytes the caller appends afterwards (reserved now, to avoid a regrowth copy).
void append_point_lines(std::vector<uint8_t>& out, const float* xyz, size_t count, const char* prefix,
                        size_t reserve_extra = 0);

// Parse a float token exactly (std::from_chars); false on junk, out-of-range or trailing characters.
inline bool parse_float(std::string_view tok, float& v) {
  if (!tok.empty() && tok.front() == '+') tok.remove_prefix(1);
  if (tok.empty()) return false;
  auto r = std::from_chars(tok.data(), tok.data() + tok.size(), v);
  return r.ec == std::errc() && r.ptr == tok.data() + tok.size();
}
inline bool parse_double(std::string_view tok, double& v) {
  if (!tok.empty() && tok.front() == '+') tok.remove_prefix(1);
  if (tok.empty()) return false;
  auto r = std::from_chars(tok.data(), tok.data() + tok.size(), v);
  return r.ec == std::errc() && r.ptr == tok.data() + tok.size();
}
inline bool parse_int(std::string_view tok, long long& v) {
  if (!tok.empty() && tok.front() == '+') tok.remove_prefix(1);
  if (tok.empty()) return false;
  auto r = std::from_chars(tok.data(), tok.data() + tok.size(), v);
  return r.ec == std::errc() && r.ptr == tok.data() + tok.size();
}

// Splits text into lines and lines into whitespace-separated tokens, tracking the 1-based line number.
class LineReader {
 public:
  LineReader(std::string_view text) : text_(text) {}
  // Next line without its terminator ("\n", "\r\n" or "\r"); false at the end.
  bool next(std::string_view& line) {
    if (pos_ >= text_.size()) return false;
    size_t e = pos_;
    while (e < text_.size() && text_[e] != '\n' && text_[e] != '\r') ++e;
    line = text_.substr(pos_, e - pos_);
    if (e < text_.size() && text_[e] == '\r' && e + 1 < text_.size() && text_[e + 1] == '\n') ++e;
    pos_ = e + 1;
    ++line_no_;
    return true;
  }
  size_t line_no() const { return line_no_; }
  size_t offset() const { return pos_ > text_.size() ? text_.size() : pos_; }

 private:
  std::string_view text_;
  size_t pos_ = 0;
  size_t line_no_ = 0;
};

inline bool is_space(char c) { return c == ' ' || c == '\t' || c == '\v' || c == '\f'; }

// Next whitespace-separated token of `line` starting at `pos` (advanced); empty view when none remain.
inline std::string_view next_token(std::string_view line, size_t& pos) {
  while (pos < line.size() && is_space(line[pos])) ++pos;
  const size_t b = pos;
  while (pos < line.size() && !is_space(line[pos])) ++pos;
  return line.substr(b, pos - b);
}

// A token from the file for an error message: its first 40 bytes, quoted, with every byte outside printable
// ASCII written as \xNN (a message must stay readable text whatever the file holds).
inline std::string quote(std::string_view tok) {
  static const char* hex = "0123456789abcdef";
  std::string s = "'";
  for (const char c : tok.substr(0, 40)) {
    const unsigned char u = static_cast<unsigned char>(c);
    if (u >= 0x20 && u < 0x7f) {
      s += c;
    } else {
      s += "\\x";
      s += hex[u >> 4];
      s += hex[u & 15];
    }
  }
  return s + (tok.size() > 40 ? "...'" : "'");
}

// The layout .data and CT2Hair .bin share (hair_data.cpp): int32 #C, then per strand int32 n + n * floats_per_point
// float32, little-endian; x y z are each point's first three floats. `kind` names the format in errors.
Strands parse_counted_strands(const uint8_t* data, size_t size, const std::string& name, size_t floats_per_point,
                              const std::string& kind);

// Format-specific parsers and encoders (hair_<format>.cpp).
Strands parse_data(const uint8_t* data, size_t size, const std::string& name);
std::vector<uint8_t> encode_data(const Strands& s);
Strands parse_cy_hair(const uint8_t* data, size_t size, const std::string& name, HairAttributes* attributes);
std::vector<uint8_t> encode_cy_hair(const Strands& s, const WriteOptions& options);
Strands parse_ply(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info);
std::vector<uint8_t> encode_ply(const Strands& s, const WriteOptions& options);
Strands parse_obj_polylines(const uint8_t* data, size_t size, const std::string& name);
std::vector<uint8_t> encode_obj_polylines(const Strands& s, const WriteOptions& options);
Strands parse_ct2hair_bin(const uint8_t* data, size_t size, const std::string& name);
std::vector<uint8_t> encode_ct2hair_bin(const Strands& s);
Strands parse_npy(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info);
std::vector<uint8_t> encode_npy(const Strands& s);
Strands parse_npz(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info);
std::vector<uint8_t> encode_npz(const Strands& s);
Strands parse_usda(const uint8_t* data, size_t size, const std::string& name, HairAttributes* attributes,
                   ReadInfo* info);
std::vector<uint8_t> encode_usda(const Strands& s, const WriteOptions& options);

// Directed segments a -> b (0-based vertex indices into xyz, #nv*3) chained head to tail into strands, in the
// order of each strand's first vertex; `singles` are 1-point strands. Branches, merges and closed loops are
// refused, naming vertices by number from `base` (OBJ 1, PLY 0).
Strands chain_segments(const float* xyz, size_t nv, const std::vector<std::pair<int32_t, int32_t>>& edges,
                       const std::vector<int32_t>& singles, const std::string& name, int base);

// Throws naming the writer when a point is NaN/inf (text formats refuse to write what they cannot read).
void require_finite_points(const Strands& s, const char* writer);

}  // namespace perm::io_detail
