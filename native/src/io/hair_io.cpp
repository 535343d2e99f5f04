// Format dispatch for hair files, file slurp and atomic write.
#include <algorithm>
#include <cctype>
#include <cstdio>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include "io/io_detail.h"

namespace perm {
namespace io_detail {

FileBuffer::FileBuffer(const std::string& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) throw std::runtime_error(path + ": cannot open for reading (" + std::strerror(errno) + ")");
  bool regular = false;
  size_t n = 0;
#if defined(__linux__) && defined(STATX_TYPE)
  // statx (glibc 2.28) rather than fstat, whose symbol version would raise the module's glibc need to 2.33.
  struct statx stx;
  if (::statx(fd, "", AT_EMPTY_PATH, STATX_TYPE | STATX_SIZE, &stx) == 0) {
    regular = S_ISREG(stx.stx_mode);
    n = size_t(stx.stx_size);
  }
#else
  struct stat st;
  if (::fstat(fd, &st) == 0) {
    regular = S_ISREG(st.st_mode);
    n = size_t(st.st_size);
  }
#endif
  if (!regular) {
    ::close(fd);
    throw std::runtime_error(path + ": not a regular file");
  }
  if (n >= kHugeThreshold) {
    void* m = ::mmap(nullptr, n, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (m != MAP_FAILED) {
      advise_huge(m, n);
      data_ = static_cast<uint8_t*>(m);
      mapped_ = n;
    }
  }
  if (!data_) {
    small_.resize(n);
    data_ = small_.data();
  }
  size_t got = 0;
  while (got < n) {
    const ssize_t r = ::read(fd, data_ + got, n - got);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      const int err = errno;
      ::close(fd);
      if (mapped_) ::munmap(data_, mapped_);
      throw std::runtime_error(path + ": read error (" + std::strerror(err) + ")");
    }
    if (r == 0) break;  // the file shrank while we read: parse what is there
    got += size_t(r);
  }
  ::close(fd);
  size_ = got;
}

FileBuffer::~FileBuffer() {
  if (mapped_) ::munmap(data_, mapped_);
}


std::vector<std::string> format_points(const float* xyz, size_t count, const PointText& f) {
  constexpr size_t kChunk = 65536;  // points per chunk
  const size_t chunks = (count + kChunk - 1) / kChunk;
  std::vector<std::string> text(chunks);
  const std::string first(f.first), before(f.before), sep(f.sep), after(f.after);
  const size_t estimate = before.size() + 2 * sep.size() + after.size() + 36;  // 3 floats of <= 12 characters
  #pragma omp parallel for schedule(dynamic, 1) if (chunks > 1)
  for (long long c = 0; c < (long long)chunks; ++c) {
    const size_t b = size_t(c) * kChunk, e = std::min(count, b + kChunk);
    std::string& t = text[size_t(c)];
    t.reserve((e - b) * estimate);
    for (size_t i = b; i < e; ++i) {
      t += i == 0 ? first : before;
      append_float(t, xyz[3 * i]);
      t += sep;
      append_float(t, xyz[3 * i + 1]);
      t += sep;
      append_float(t, xyz[3 * i + 2]);
      t += after;
    }
  }
  return text;
}

void append_point_lines(std::vector<uint8_t>& out, const float* xyz, size_t count, const char* prefix,
                        size_t reserve_extra) {
  const std::vector<std::string> text = format_points(xyz, count, {prefix, prefix, " ", "\n"});
  size_t total = out.size() + reserve_extra;
  for (const std::string& t : text) total += t.size();
  reserve_huge(out, total);
  for (const std::string& t : text) out.insert(out.end(), t.begin(), t.end());
}

void require_finite_points(const Strands& s, const char* writer) {
  for (size_t i = 0; i < s.points.size(); ++i)
    if (!std::isfinite(s.points[i]))
      throw std::invalid_argument(std::string(writer) + ": point " + std::to_string(i / 3) +
                                  " is not finite; text formats cannot store NaN/inf (sanitize first)");
}

}  // namespace io_detail

using namespace io_detail;

HairFormat hair_format_from_path(const std::string& path) {
  const size_t slash = path.find_last_of("/\\");
  const size_t dot = path.find_last_of('.');
  std::string ext = (dot == std::string::npos || (slash != std::string::npos && dot < slash)) ? ""
                                                                                               : path.substr(dot + 1);
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  if (ext == "data") return HairFormat::Data;
  if (ext == "hair") return HairFormat::Hair;
  if (ext == "ply") return HairFormat::Ply;
  if (ext == "obj") return HairFormat::Obj;
  if (ext == "bin") return HairFormat::Bin;
  if (ext == "npy") return HairFormat::Npy;
  if (ext == "npz") return HairFormat::Npz;
  // .usd may hold text or crate; .usdc is crate, which the reader names (only text USD is read).
  if (ext == "usda" || ext == "usd" || ext == "usdc") return HairFormat::Usda;
  throw std::invalid_argument(path + ": unknown hair file extension '" + ext +
                              "' (expected .data, .hair, .ply, .obj, .bin, .npy, .npz or .usda)");
}

const char* hair_format_name(HairFormat f) {
  switch (f) {
    case HairFormat::Data: return "data";
    case HairFormat::Hair: return "hair";
    case HairFormat::Ply: return "ply";
    case HairFormat::Obj: return "obj";
    case HairFormat::Bin: return "bin";
    case HairFormat::Npy: return "npy";
    case HairFormat::Npz: return "npz";
    case HairFormat::Usda: return "usda";
  }
  return "?";
}

Strands parse_hair(const uint8_t* data, size_t size, HairFormat format, const std::string& name,
                   HairAttributes* attributes, const ReadOptions& options, ReadInfo* info) {
  if (attributes) *attributes = HairAttributes{};
  if (info) *info = ReadInfo{};
  if (size && !data) throw std::invalid_argument(name + ": null buffer");
  if (options.points_per_strand < 0)
    throw std::invalid_argument(name + ": points_per_strand must be >= 0, got " +
                                std::to_string(options.points_per_strand));
  Strands s;
  switch (format) {
    case HairFormat::Data: s = parse_data(data, size, name); break;
    case HairFormat::Hair: s = parse_cy_hair(data, size, name, attributes); break;
    case HairFormat::Ply: s = parse_ply(data, size, name, options, info); break;
    case HairFormat::Obj: s = parse_obj_polylines(data, size, name); break;
    case HairFormat::Bin:
      s = parse_ct2hair_bin(data, size, name);
      if (info) info->dialect = "CT2Hair, 7 floats per point: x y z kept, the other 4 dropped";
      break;
    case HairFormat::Npy: s = parse_npy(data, size, name, options, info); break;
    case HairFormat::Npz: s = parse_npz(data, size, name, options, info); break;
    case HairFormat::Usda: s = parse_usda(data, size, name, attributes, info); break;
  }
  return s;
}

Strands read_hair(const std::string& path, HairAttributes* attributes, const ReadOptions& options, ReadInfo* info) {
  const HairFormat f = hair_format_from_path(path);
  const FileBuffer bytes(path);
  return parse_hair(bytes.data(), bytes.size(), f, path, attributes, options, info);
}

std::vector<uint8_t> encode_hair(const Strands& strands, HairFormat format, const WriteOptions& options) {
  strands.validate(std::string("write ") + hair_format_name(format));
  switch (format) {
    case HairFormat::Data: return encode_data(strands);
    case HairFormat::Hair: return encode_cy_hair(strands, options);
    case HairFormat::Ply: return encode_ply(strands, options);
    case HairFormat::Obj: return encode_obj_polylines(strands, options);
    case HairFormat::Bin: return encode_ct2hair_bin(strands);
    case HairFormat::Npy: return encode_npy(strands);
    case HairFormat::Npz: return encode_npz(strands);
    case HairFormat::Usda: return encode_usda(strands, options);
  }
  return {};
}

void write_hair(const std::string& path, const Strands& strands, const WriteOptions& options) {
  const HairFormat f = hair_format_from_path(path);
  const size_t dot = path.find_last_of('.');
  std::string ext = path.substr(dot + 1);
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  if (ext == "usdc")
    throw std::invalid_argument(path + ": we write text USD only; name the file .usda (or .usd)");
  std::vector<uint8_t> bytes;
  try {
    bytes = encode_hair(strands, f, options);
  } catch (const std::exception& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
  write_file_atomic(path, bytes.data(), bytes.size());
}

}  // namespace perm
