// safetensors files: the container for codecs and model files.
//
// Layout (https://github.com/huggingface/safetensors): 8-byte little-endian u64 N, then N bytes of JSON
// header {name: {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, "__metadata__": {str: str}},
// then the raw little-endian data section; offsets are relative to the start of the data section. The
// reader validates everything (header length vs file size, JSON, dtype, shape × dtype size vs offsets,
// offsets inside the data section, no overlaps, no holes) and names the file and tensor in every error.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace perm {

enum class DType { BOOL, U8, I8, I16, U16, I32, U32, I64, U64, F16, BF16, F32, F64 };

// "F32" etc. as written in the header; dtype_from_name throws std::invalid_argument for unknown names.
const char* dtype_name(DType t);
DType dtype_from_name(const std::string& name);
size_t dtype_size(DType t);  // bytes per element

// C++ element type -> DType (float, double, int32_t, int64_t, uint8_t; bool is stored as U8-sized BOOL).
template <typename T> constexpr DType dtype_of();
template <> constexpr DType dtype_of<float>() { return DType::F32; }
template <> constexpr DType dtype_of<double>() { return DType::F64; }
template <> constexpr DType dtype_of<int32_t>() { return DType::I32; }
template <> constexpr DType dtype_of<int64_t>() { return DType::I64; }
template <> constexpr DType dtype_of<uint8_t>() { return DType::U8; }

struct Tensor {
  DType dtype = DType::F32;
  std::vector<int64_t> shape;  // row-major; {} is a scalar (1 element)
  std::vector<uint8_t> data;   // numel * dtype_size bytes, little-endian

  size_t numel() const;

  // Build from typed values (numel(shape) must equal values.size(); throws std::invalid_argument).
  template <typename T>
  static Tensor from(const std::vector<T>& values, std::vector<int64_t> shape);
  static Tensor from_bools(const std::vector<bool>& values, std::vector<int64_t> shape);

  // Typed copy of the data; throws std::invalid_argument naming `what` if the dtype is not T's.
  template <typename T>
  std::vector<T> as(const std::string& what = "tensor") const;
};

struct TensorFile {
  std::map<std::string, Tensor> tensors;              // written in name order
  std::map<std::string, std::string> metadata;        // "__metadata__" (we store JSON text in values)
  std::string source = "<memory>";                    // file name, for error messages

  bool has(const std::string& name) const { return tensors.count(name) != 0; }
  // The tensor `name`, or std::invalid_argument "<source>: missing tensor 'name'".
  const Tensor& at(const std::string& name) const;
  // Throws std::invalid_argument naming source and tensor unless its dtype and shape are as given.
  const Tensor& expect(const std::string& name, DType dtype, const std::vector<int64_t>& shape) const;
};

// Parse a whole file image. `source` names it in errors. Throws std::invalid_argument on any defect.
TensorFile parse_safetensors(const uint8_t* bytes, size_t size, const std::string& source = "<memory>");
// Reads and parses a safetensors file: tensors by name and the metadata (str -> str). BF16 tensors come back as
// their raw uint16 bits. Every defect is an error naming the file and tensor.
// C++: std::runtime_error if it cannot be opened.
// Python: returns (dict name -> numpy array, metadata dict); a defect raises ValueError.
TensorFile read_safetensors(const std::string& path);

// The file image of `file` (header padded with spaces to a multiple of 8 bytes, tensors in name order).
std::vector<uint8_t> serialize_safetensors(const TensorFile& file);
// Writes tensors by name (bool, u/int 8-64, float16/32/64) and an optional metadata (str -> str) as safetensors,
// atomically: a temporary file beside `path`, then rename, so a failed write never destroys an existing file.
// Errors name the path.
// C++: throws std::runtime_error.
// Python: the tensors are a dict name -> numpy array, the metadata a dict str -> str.
void write_safetensors(const std::string& path, const TensorFile& file);

}  // namespace perm
