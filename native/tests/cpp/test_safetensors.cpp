// safetensors: round trip of every dtype, the byte layout, hostile files, atomic writes.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstddef>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "perm/safetensors.h"

using namespace perm;

namespace {

std::string temp_path(const std::string& name) {
  return ::testing::TempDir() + "perm_st_" + name;
}

std::vector<uint8_t> with_header(const std::string& header, const std::vector<uint8_t>& data) {
  // Sized once and filled in place (growing an 8-byte vector by insert trips GCC 12's -Warray-bounds).
  std::vector<uint8_t> out(8 + header.size() + data.size());
  const uint64_t n = header.size();
  std::memcpy(out.data(), &n, 8);
  std::copy(header.begin(), header.end(), out.begin() + 8);
  std::copy(data.begin(), data.end(), out.begin() + 8 + std::ptrdiff_t(header.size()));
  return out;
}

// Expect parse to throw std::invalid_argument whose message contains `needle`.
void expect_rejected(const std::vector<uint8_t>& bytes, const std::string& needle) {
  try {
    parse_safetensors(bytes.data(), bytes.size(), "hostile.safetensors");
    FAIL() << "accepted a file that should fail with '" << needle << "'";
  } catch (const std::invalid_argument& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("hostile.safetensors"), std::string::npos) << msg;
    EXPECT_NE(msg.find(needle), std::string::npos) << "message '" << msg << "' lacks '" << needle << "'";
  }
}

TensorFile sample_file() {
  TensorFile f;
  f.tensors["a_f32"] = Tensor::from<float>({1.5f, -2.0f, 3.25f, 0.0f, 1e-30f, 7.0f}, {2, 3});
  f.tensors["b_f64"] = Tensor::from<double>({3.141592653589793, -1e300}, {2});
  f.tensors["c_i32"] = Tensor::from<int32_t>({-7, 2147483647, 0}, {3, 1});
  f.tensors["d_i64"] = Tensor::from<int64_t>({int64_t(1) << 40}, {});
  f.tensors["e_u8"] = Tensor::from<uint8_t>({0, 255, 17, 3}, {2, 2});
  f.tensors["f_bool"] = Tensor::from_bools({true, false, true}, {3});
  f.tensors["g_empty"] = Tensor::from<float>({}, {0, 5});
  f.metadata["format"] = "test";
  f.metadata["config"] = R"({"k": 64, "name": "x"})";
  return f;
}

}  // namespace

TEST(Safetensors, RoundTripEveryDtypeAndMetadata) {
  const TensorFile f = sample_file();
  const std::string path = temp_path("roundtrip.safetensors");
  write_safetensors(path, f);
  const TensorFile g = read_safetensors(path);
  EXPECT_EQ(g.source, path);
  EXPECT_EQ(g.metadata, f.metadata);
  ASSERT_EQ(g.tensors.size(), f.tensors.size());
  for (const auto& [name, t] : f.tensors) {
    const Tensor& u = g.at(name);
    EXPECT_EQ(u.dtype, t.dtype) << name;
    EXPECT_EQ(u.shape, t.shape) << name;
    EXPECT_EQ(u.data, t.data) << name;
  }
  EXPECT_EQ(g.at("b_f64").as<double>()[0], 3.141592653589793);
  EXPECT_EQ(g.at("d_i64").numel(), 1u);
  EXPECT_THROW(g.at("a_f32").as<double>("a_f32"), std::invalid_argument);
  EXPECT_THROW(g.at("nope"), std::invalid_argument);
  std::remove(path.c_str());
}

TEST(Safetensors, LayoutIsLengthJsonThenAlignedLittleEndianData) {
  TensorFile f;
  f.tensors["x"] = Tensor::from<float>({1.0f, 2.0f}, {2});
  f.tensors["y"] = Tensor::from<int32_t>({5}, {1});
  const std::vector<uint8_t> b = serialize_safetensors(f);
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | b[size_t(i)];  // little-endian, decoded by hand
  EXPECT_EQ((8 + n) % 8, 0u) << "data section must start 8-byte aligned";
  ASSERT_EQ(b.size(), 8 + n + 12);
  const std::string header(b.begin() + 8, b.begin() + 8 + std::ptrdiff_t(n));
  EXPECT_NE(header.find(R"("x":{"data_offsets":[0,8],"dtype":"F32","shape":[2]})"), std::string::npos) << header;
  EXPECT_NE(header.find(R"("y":{"data_offsets":[8,12],"dtype":"I32","shape":[1]})"), std::string::npos) << header;
  // 1.0f = 0x3f800000 little-endian
  EXPECT_EQ(b[8 + n + 3], 0x3f);
  EXPECT_EQ(b[8 + n + 0], 0x00);
  EXPECT_EQ(b[8 + n + 8], 5);
}

TEST(Safetensors, RejectsTruncatedAndOversizedHeaders) {
  const std::vector<uint8_t> good = serialize_safetensors(sample_file());
  expect_rejected(std::vector<uint8_t>(good.begin(), good.begin() + 5), "too short");
  expect_rejected(std::vector<uint8_t>(good.begin(), good.begin() + 40), "exceeds");
  std::vector<uint8_t> cut(good.begin(), good.end() - 3);
  expect_rejected(cut, "beyond the data section");
  std::vector<uint8_t> huge = good;
  const uint64_t big = uint64_t(1) << 40;
  std::memcpy(huge.data(), &big, 8);
  expect_rejected(huge, "header length");
}

TEST(Safetensors, RejectsBadJsonAndBadFields) {
  const std::vector<uint8_t> d4(4, 0);
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]})", d4), "JSON");
  expect_rejected(with_header(R"([1, 2, 3])", d4), "'{'");
  expect_rejected(with_header(R"({"__metadata__": {"k": 1e999999}})", {}), "JSON");  // number overflow
  expect_rejected(with_header(R"({"a": {"dtype": "F33", "shape": [1], "data_offsets": [0, 4]}})", d4),
                  "unknown dtype 'F33'");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}})", d4),
                  "tensor 'a'");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1], "data_offsets": [4]}})", d4), "data_offsets");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1]}})", d4), "data_offsets");
  expect_rejected(with_header(R"({"a": {"shape": [1], "data_offsets": [0, 4]}})", d4), "dtype");
  expect_rejected(with_header(R"({"__metadata__": {"k": 3}})", {}), "__metadata__");
}

TEST(Safetensors, RejectsWrongShapesOverlapsAndHoles) {
  const std::vector<uint8_t> d8(8, 0);
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}})", d8),
                  "needs 12 bytes");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},)"
                              R"( "b": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}})",
                              d8),
                  "overlaps");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}})", d8), "hole");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}})", d8), "cover only");
  expect_rejected(with_header(R"({"a": {"dtype": "F32", "shape": [1], "data_offsets": [8, 4]}})", d8), "end before");
  expect_rejected(
      with_header(R"({"a": {"dtype": "F64", "shape": [4294967296, 4294967296, 4294967296], "data_offsets": [0, 8]}})",
                  d8),
      "too large");
}

TEST(Safetensors, DeeplyNestedHeaderIsRejectedWithoutStackOverflow) {
  const size_t depth = 200000;
  const std::string header = R"({"a": {"dtype": "F32", "shape": )" + std::string(depth, '[') + std::string(depth, ']') +
                             R"(, "data_offsets": [0, 4]}})";
  expect_rejected(with_header(header, std::vector<uint8_t>(4, 0)), "shape entries");
}

TEST(Safetensors, RandomCorruptionNeverCrashes) {
  const std::vector<uint8_t> good = serialize_safetensors(sample_file());
  std::mt19937 rng(7);
  int rejected = 0;
  for (int trial = 0; trial < 2000; ++trial) {
    std::vector<uint8_t> b = good;
    const int flips = 1 + int(rng() % 4);
    for (int k = 0; k < flips; ++k) b[rng() % b.size()] = uint8_t(rng());
    if (rng() % 4 == 0) b.resize(rng() % b.size());
    try {
      parse_safetensors(b.data(), b.size(), "fuzz");
    } catch (const std::invalid_argument&) {
      ++rejected;
    }
  }
  EXPECT_GT(rejected, 0);
}

TEST(Safetensors, FailedWriteLeavesExistingFileIntact) {
  const std::string path = temp_path("keep.safetensors");
  write_safetensors(path, sample_file());
  TensorFile bad;
  bad.tensors["x"] = Tensor::from<float>({1.0f, 2.0f}, {2});
  bad.tensors["x"].shape = {3};  // inconsistent: 8 bytes for 3 floats
  EXPECT_THROW(write_safetensors(path, bad), std::invalid_argument);
  const TensorFile still = read_safetensors(path);
  EXPECT_EQ(still.tensors.size(), sample_file().tensors.size());
  for (const auto& e : std::filesystem::directory_iterator(::testing::TempDir()))
    EXPECT_EQ(e.path().filename().string().rfind(".keep.safetensors.", 0), std::string::npos)
        << "temporary file left behind: " << e.path();
  EXPECT_THROW(write_safetensors(::testing::TempDir() + "no/such/dir/x.safetensors", sample_file()),
               std::runtime_error);
  EXPECT_THROW(read_safetensors(::testing::TempDir() + "does_not_exist.safetensors"), std::runtime_error);
  std::remove(path.c_str());
}

TEST(Safetensors, ExpectNamesFileTensorAndMismatch) {
  TensorFile f = sample_file();
  f.source = "model.safetensors";
  EXPECT_NO_THROW(f.expect("a_f32", DType::F32, {2, 3}));
  try {
    f.expect("a_f32", DType::F32, {3, 2});
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("model.safetensors: tensor 'a_f32' has shape [2,3], expected [3,2]"),
              std::string::npos)
        << e.what();
  }
  EXPECT_THROW(f.expect("a_f32", DType::F64, {2, 3}), std::invalid_argument);
}
