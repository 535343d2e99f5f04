#include "perm/safetensors.h"
#include "perm/file.h"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <utility>

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "safetensors.cpp assumes a little-endian host (the file format is little-endian)"
#endif

namespace perm {

namespace {

using json = nlohmann::json;

// The reference implementation refuses headers above 100 MB; so do we (a hostile length must not make
// us allocate gigabytes).
constexpr uint64_t kMaxHeaderBytes = 100'000'000;

struct DTypeInfo {
  DType type;
  const char* name;
  size_t size;
};
constexpr DTypeInfo kDTypes[] = {
    {DType::BOOL, "BOOL", 1}, {DType::U8, "U8", 1},   {DType::I8, "I8", 1},     {DType::I16, "I16", 2},
    {DType::U16, "U16", 2},   {DType::I32, "I32", 4}, {DType::U32, "U32", 4},   {DType::I64, "I64", 8},
    {DType::U64, "U64", 8},   {DType::F16, "F16", 2}, {DType::BF16, "BF16", 2}, {DType::F32, "F32", 4},
    {DType::F64, "F64", 8},
};

const DTypeInfo& info(DType t) {
  for (const auto& d : kDTypes)
    if (d.type == t) return d;
  throw std::invalid_argument("safetensors: invalid dtype value");
}

std::string shape_str(const std::vector<int64_t>& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? "," : "") + std::to_string(s[i]);
  return r + "]";
}

// Messages never dump() header values: dumping is recursive and a hostile header can nest arbitrarily deep.

// Element count of `shape`, or false on a negative extent or an overflow of 2^62.
bool checked_numel(const std::vector<int64_t>& shape, uint64_t& n) {
  n = 1;
  for (int64_t d : shape) {
    if (d < 0) return false;
    if (d != 0 && n > (uint64_t(1) << 62) / uint64_t(d)) return false;
    n *= uint64_t(d);
  }
  return true;
}

}  // namespace

const char* dtype_name(DType t) { return info(t).name; }
size_t dtype_size(DType t) { return info(t).size; }

DType dtype_from_name(const std::string& name) {
  for (const auto& d : kDTypes)
    if (name == d.name) return d.type;
  throw std::invalid_argument("unknown dtype '" + name +
                              "' (expected one of BOOL U8 I8 I16 U16 I32 U32 I64 U64 F16 BF16 F32 F64)");
}

size_t Tensor::numel() const {
  uint64_t n = 0;
  if (!checked_numel(shape, n)) throw std::invalid_argument("tensor: invalid shape " + shape_str(shape));
  return size_t(n);
}

template <typename T>
Tensor Tensor::from(const std::vector<T>& values, std::vector<int64_t> shape) {
  Tensor t;
  t.dtype = dtype_of<T>();
  t.shape = std::move(shape);
  if (t.numel() != values.size())
    throw std::invalid_argument("Tensor::from: shape " + shape_str(t.shape) + " holds " + std::to_string(t.numel()) +
                                " elements, got " + std::to_string(values.size()));
  t.data.resize(values.size() * sizeof(T));
  if (!values.empty()) std::memcpy(t.data.data(), values.data(), t.data.size());
  return t;
}

Tensor Tensor::from_bools(const std::vector<bool>& values, std::vector<int64_t> shape) {
  Tensor t;
  t.dtype = DType::BOOL;
  t.shape = std::move(shape);
  if (t.numel() != values.size())
    throw std::invalid_argument("Tensor::from_bools: shape " + shape_str(t.shape) + " holds " +
                                std::to_string(t.numel()) + " elements, got " + std::to_string(values.size()));
  t.data.resize(values.size());
  for (size_t i = 0; i < values.size(); ++i) t.data[i] = values[i] ? 1 : 0;
  return t;
}

template <typename T>
std::vector<T> Tensor::as(const std::string& what) const {
  if (dtype != dtype_of<T>())
    throw std::invalid_argument(what + ": dtype " + dtype_name(dtype) + ", expected " + dtype_name(dtype_of<T>()));
  if (data.size() != numel() * sizeof(T))
    throw std::invalid_argument(what + ": " + std::to_string(data.size()) + " bytes do not match shape " +
                                shape_str(shape));
  std::vector<T> v(numel());
  if (!v.empty()) std::memcpy(v.data(), data.data(), data.size());
  return v;
}

#define PERM_TENSOR_INSTANTIATE(T)                                                    \
  template Tensor Tensor::from<T>(const std::vector<T>&, std::vector<int64_t>); \
  template std::vector<T> Tensor::as<T>(const std::string&) const;
PERM_TENSOR_INSTANTIATE(float)
PERM_TENSOR_INSTANTIATE(double)
PERM_TENSOR_INSTANTIATE(int32_t)
PERM_TENSOR_INSTANTIATE(int64_t)
PERM_TENSOR_INSTANTIATE(uint8_t)
#undef PERM_TENSOR_INSTANTIATE

const Tensor& TensorFile::at(const std::string& name) const {
  auto it = tensors.find(name);
  if (it == tensors.end()) throw std::invalid_argument(source + ": missing tensor '" + name + "'");
  return it->second;
}

const Tensor& TensorFile::expect(const std::string& name, DType dtype, const std::vector<int64_t>& shape) const {
  const Tensor& t = at(name);
  if (t.dtype != dtype)
    throw std::invalid_argument(source + ": tensor '" + name + "' has dtype " + dtype_name(t.dtype) + ", expected " +
                                dtype_name(dtype));
  if (t.shape != shape)
    throw std::invalid_argument(source + ": tensor '" + name + "' has shape " + shape_str(t.shape) +
                                ", expected " + shape_str(shape));
  return t;
}

TensorFile parse_safetensors(const uint8_t* bytes, size_t size, const std::string& source) {
  auto fail = [&](const std::string& msg) -> std::invalid_argument {
    return std::invalid_argument(source + ": " + msg);
  };
  if (size < 8) throw fail("file of " + std::to_string(size) + " bytes is too short for the 8-byte header length");
  uint64_t header_len = 0;
  std::memcpy(&header_len, bytes, 8);
  if (header_len > kMaxHeaderBytes)
    throw fail("header length " + std::to_string(header_len) + " exceeds the limit of " +
               std::to_string(kMaxHeaderBytes) + " bytes");
  if (header_len > size - 8)
    throw fail("header length " + std::to_string(header_len) + " exceeds the " + std::to_string(size - 8) +
               " bytes after the length field (truncated file?)");
  if (header_len < 2) throw fail("header of " + std::to_string(header_len) + " bytes cannot hold a JSON object");
  const char* hbeg = reinterpret_cast<const char*>(bytes + 8);
  if (hbeg[0] != '{') throw fail("header does not start with '{' (not a safetensors file?)");

  json header;
  try {
    header = json::parse(hbeg, hbeg + header_len);
  } catch (const json::exception& e) {  // parse_error, and out_of_range for numbers beyond double
    throw fail(std::string("header is not valid JSON: ") + e.what());
  }
  if (!header.is_object()) throw fail("header is not a JSON object");

  TensorFile file;
  file.source = source;
  const uint8_t* data = bytes + 8 + header_len;
  const uint64_t data_size = size - 8 - header_len;

  struct Span {
    uint64_t begin, end;
    std::string name;
  };
  std::vector<Span> spans;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const json& v = it.value();
    if (name == "__metadata__") {
      if (!v.is_object()) throw fail("__metadata__ must be an object of strings");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string()) throw fail("__metadata__ entry '" + m.key() + "' is not a string");
        file.metadata[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    auto tfail = [&](const std::string& msg) { return fail("tensor '" + name + "': " + msg); };
    if (!v.is_object()) throw tfail("entry is not an object");
    if (!v.contains("dtype") || !v["dtype"].is_string()) throw tfail("missing string field 'dtype'");
    if (!v.contains("shape") || !v["shape"].is_array()) throw tfail("missing array field 'shape'");
    if (!v.contains("data_offsets") || !v["data_offsets"].is_array() || v["data_offsets"].size() != 2)
      throw tfail("field 'data_offsets' must be an array [begin, end]");
    Tensor t;
    try {
      t.dtype = dtype_from_name(v["dtype"].get<std::string>());
    } catch (const std::invalid_argument& e) {
      throw tfail(e.what());
    }
    for (const json& d : v["shape"]) {
      if (!d.is_number_unsigned() && !(d.is_number_integer() && d.get<int64_t>() >= 0))
        throw tfail(std::string("shape entries must be non-negative integers, got a ") + d.type_name());
      if (d.get<uint64_t>() > uint64_t(std::numeric_limits<int64_t>::max())) throw tfail("shape entry too large");
      t.shape.push_back(d.get<int64_t>());
    }
    uint64_t off[2];
    for (int k = 0; k < 2; ++k) {
      const json& o = v["data_offsets"][size_t(k)];
      if (!o.is_number_unsigned() && !(o.is_number_integer() && o.get<int64_t>() >= 0))
        throw tfail(std::string("data_offsets must be non-negative integers, got a ") + o.type_name());
      off[k] = o.get<uint64_t>();
    }
    if (off[1] < off[0])
      throw tfail("data_offsets [" + std::to_string(off[0]) + "," + std::to_string(off[1]) + "] end before begin");
    if (off[1] > data_size)
      throw tfail("data_offsets end " + std::to_string(off[1]) + " lies beyond the data section of " +
                  std::to_string(data_size) + " bytes");
    uint64_t n = 0;
    if (!checked_numel(t.shape, n)) throw tfail("shape " + shape_str(t.shape) + " is too large");
    const uint64_t esz = dtype_size(t.dtype);
    if (n > std::numeric_limits<uint64_t>::max() / esz || n * esz != off[1] - off[0])
      throw tfail("shape " + shape_str(t.shape) + " of " + dtype_name(t.dtype) + " needs " +
                  std::to_string(n * esz) + " bytes but data_offsets span " + std::to_string(off[1] - off[0]));
    // The bytes are copied only after the tiling check below: 2 000 entries aliasing one 1 MB range used to
    // copy 2 GB before the overlap was found.
    spans.push_back({off[0], off[1], name});
    file.tensors.emplace(name, std::move(t));
  }

  // The data section must be tiled exactly: no overlaps, no holes, nothing left over.
  std::sort(spans.begin(), spans.end(), [](const Span& a, const Span& b) {
    return a.begin != b.begin ? a.begin < b.begin : a.end < b.end;
  });
  uint64_t cursor = 0;
  std::string prev;
  for (const Span& s : spans) {
    if (s.begin < cursor)
      throw fail("tensor '" + s.name + "' data [" + std::to_string(s.begin) + "," + std::to_string(s.end) +
                 ") overlaps tensor '" + prev + "'");
    if (s.begin > cursor)
      throw fail("hole of " + std::to_string(s.begin - cursor) + " bytes in the data section before tensor '" +
                 s.name + "'");
    cursor = s.end;
    prev = s.name;
  }
  if (cursor != data_size)
    throw fail("data section has " + std::to_string(data_size) + " bytes but tensors cover only " +
               std::to_string(cursor));
  for (const Span& s : spans) file.tensors.at(s.name).data.assign(data + s.begin, data + s.end);
  return file;
}

TensorFile read_safetensors(const std::string& path) {
  // A regular file only (a directory used to reach tellg and bad_alloc); 64 GiB is past any model we know.
  const std::string bytes = read_file(path, size_t(64) << 30, "safetensors file");
  return parse_safetensors(reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), path);
}

std::vector<uint8_t> serialize_safetensors(const TensorFile& file) {
  json header = json::object();
  uint64_t offset = 0;
  for (const auto& [name, t] : file.tensors) {
    if (name == "__metadata__") throw std::invalid_argument("safetensors: '__metadata__' is not a tensor name");
    const uint64_t bytes = uint64_t(t.numel()) * dtype_size(t.dtype);
    if (bytes != t.data.size())
      throw std::invalid_argument("safetensors: tensor '" + name + "' has " + std::to_string(t.data.size()) +
                                  " bytes, shape " + shape_str(t.shape) + " of " + dtype_name(t.dtype) + " needs " +
                                  std::to_string(bytes));
    header[name] = {{"dtype", dtype_name(t.dtype)}, {"shape", t.shape}, {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
  }
  if (!file.metadata.empty()) header["__metadata__"] = file.metadata;
  std::string text = header.dump();
  text.append((8 - text.size() % 8) % 8, ' ');  // keeps the data section 8-byte aligned
  std::vector<uint8_t> out(8 + text.size() + offset);
  const uint64_t len = text.size();
  std::memcpy(out.data(), &len, 8);
  std::memcpy(out.data() + 8, text.data(), text.size());
  uint8_t* p = out.data() + 8 + text.size();
  for (const auto& kv : file.tensors) {
    if (!kv.second.data.empty()) std::memcpy(p, kv.second.data.data(), kv.second.data.size());
    p += kv.second.data.size();
  }
  return out;
}

void write_safetensors(const std::string& path, const TensorFile& file) {
  const std::vector<uint8_t> bytes = serialize_safetensors(file);
  write_file_atomic(path, bytes.data(), bytes.size());
}

}  // namespace perm
