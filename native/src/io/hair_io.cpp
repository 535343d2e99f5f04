// Format dispatch for hair files, file slurp and atomic write.
#include <algorithm>
#include <cctype>
#include <cstdio>
#include <fstream>
#include <unistd.h>

#include "io/io_detail.h"

namespace perm {
namespace io_detail {

std::vector<uint8_t> read_file_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary | std::ios::ate);
  if (!f) throw std::runtime_error(path + ": cannot open for reading");
  const std::streamoff end = f.tellg();
  if (end < 0) throw std::runtime_error(path + ": cannot determine the file size (not a regular file?)");
  std::vector<uint8_t> bytes(static_cast<size_t>(end));
  f.seekg(0);
  if (!bytes.empty() && !f.read(reinterpret_cast<char*>(bytes.data()), end))
    throw std::runtime_error(path + ": read error");
  return bytes;
}

void write_file_atomic(const std::string& path, const uint8_t* data, size_t size) {
  const std::string tmp = path + ".tmp-" + std::to_string(::getpid());
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    if (!f) throw std::runtime_error(path + ": cannot open for writing");
    f.write(reinterpret_cast<const char*>(data), std::streamsize(size));
    f.flush();
    if (!f) {
      f.close();
      std::remove(tmp.c_str());
      throw std::runtime_error(path + ": write error (disk full?)");
    }
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    std::remove(tmp.c_str());
    throw std::runtime_error(path + ": cannot rename the temporary file into place");
  }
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
  throw std::invalid_argument(path + ": unknown hair file extension '" + ext +
                              "' (expected .data, .hair, .ply or .obj)");
}

const char* hair_format_name(HairFormat f) {
  switch (f) {
    case HairFormat::Data: return "data";
    case HairFormat::Hair: return "hair";
    case HairFormat::Ply: return "ply";
    case HairFormat::Obj: return "obj";
  }
  return "?";
}

Strands parse_hair(const uint8_t* data, size_t size, HairFormat format, const std::string& name,
                   HairAttributes* attributes) {
  if (attributes) *attributes = HairAttributes{};
  if (size && !data) throw std::invalid_argument(name + ": null buffer");
  Strands s;
  switch (format) {
    case HairFormat::Data: s = parse_data(data, size, name); break;
    case HairFormat::Hair: s = parse_cy_hair(data, size, name, attributes); break;
    case HairFormat::Ply: s = parse_ply(data, size, name); break;
    case HairFormat::Obj: s = parse_obj_polylines(data, size, name); break;
  }
  return s;
}

Strands read_hair(const std::string& path, HairAttributes* attributes) {
  const HairFormat f = hair_format_from_path(path);
  const std::vector<uint8_t> bytes = read_file_bytes(path);
  return parse_hair(bytes.data(), bytes.size(), f, path, attributes);
}

std::vector<uint8_t> encode_hair(const Strands& strands, HairFormat format, const WriteOptions& options) {
  strands.validate(std::string("write ") + hair_format_name(format));
  switch (format) {
    case HairFormat::Data: return encode_data(strands);
    case HairFormat::Hair: return encode_cy_hair(strands, options);
    case HairFormat::Ply: return encode_ply(strands, options);
    case HairFormat::Obj: return encode_obj_polylines(strands, options);
  }
  return {};
}

void write_hair(const std::string& path, const Strands& strands, const WriteOptions& options) {
  const HairFormat f = hair_format_from_path(path);
  std::vector<uint8_t> bytes;
  try {
    bytes = encode_hair(strands, f, options);
  } catch (const std::exception& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
  write_file_atomic(path, bytes.data(), bytes.size());
}

}  // namespace perm
