// io: hair formats, root sets, frames. Round trips must be bit-exact; hostile input must fail with a message
// naming the file and the field.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "test_util.h"
#include "perm/io.h"

namespace {

using perm::HairFormat;

// Ragged strands with awkward floats (denormals, negative zero, huge/tiny exponents) and a 1-point strand.
perm::Strands ragged_groom(unsigned seed = 7) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  perm::Strands s;
  const int sizes[] = {5, 1, 17, 2, 100, 3};
  for (int n : sizes) {
    std::vector<float> p(3 * size_t(n));
    for (float& v : p) v = u(rng) * std::pow(10.0f, float(int(rng() % 9) - 4));
    s.add_strand(p.data(), size_t(n));
  }
  s.points[0] = -0.0f;
  s.points[1] = 1e-40f;  // denormal
  s.points[2] = 3.4e38f;
  s.points[4] = 0.1f;
  return s;
}

std::vector<uint8_t> encode(const perm::Strands& s, HairFormat f, bool ascii = false) {
  perm::WriteOptions o;
  o.ascii = ascii;
  return perm::encode_hair(s, f, o);
}

perm::Strands decode(const std::vector<uint8_t>& b, HairFormat f, const std::string& name = "t") {
  return perm::parse_hair(b.data(), b.size(), f, name);
}

bool bit_equal(const perm::Strands& a, const perm::Strands& b) {
  return a.offsets == b.offsets && a.points.size() == b.points.size() &&
         std::memcmp(a.points.data(), b.points.data(), a.points.size() * sizeof(float)) == 0;
}

using perm_test::error_of;

std::vector<uint8_t> le32(std::initializer_list<int32_t> v) {
  std::vector<uint8_t> b;
  for (int32_t x : v)
    for (int k = 0; k < 4; ++k) b.push_back(uint8_t(uint32_t(x) >> (8 * k)));
  return b;
}

std::vector<uint8_t> text(const std::string& s) { return std::vector<uint8_t>(s.begin(), s.end()); }

std::filesystem::path temp_dir() {
  auto d = std::filesystem::temp_directory_path() / ("perm_test_io_" + std::to_string(::getpid()));
  std::filesystem::create_directories(d);
  return d;
}

}  // namespace

TEST(IoRoundTrip, EveryFormatReproducesStrandsBitExactly) {
  const perm::Strands s = ragged_groom();
  for (HairFormat f : {HairFormat::Data, HairFormat::Hair, HairFormat::Ply, HairFormat::Obj}) {
    EXPECT_TRUE(bit_equal(decode(encode(s, f), f), s)) << perm::hair_format_name(f);
  }
  EXPECT_TRUE(bit_equal(decode(encode(s, HairFormat::Ply, true), HairFormat::Ply), s)) << "ply ascii";
  perm::WriteOptions pairs;
  pairs.obj_pairs = true;
  const auto obj_pairs = perm::encode_hair(s, HairFormat::Obj, pairs);
  EXPECT_TRUE(bit_equal(decode(obj_pairs, HairFormat::Obj), s)) << "obj pairs";
}

TEST(IoRoundTrip, UniformGroomAndEmptyGroom) {
  perm::Strands u = perm::Strands::uniform(10, 100);
  for (size_t i = 0; i < u.points.size(); ++i) u.points[i] = float(i) * 0.001f;
  perm::Strands empty;
  for (HairFormat f : {HairFormat::Data, HairFormat::Hair, HairFormat::Ply, HairFormat::Obj}) {
    EXPECT_TRUE(bit_equal(decode(encode(u, f), f), u)) << perm::hair_format_name(f);
    EXPECT_EQ(decode(encode(empty, f), f).num_strands(), 0u) << perm::hair_format_name(f);
  }
}

TEST(IoRoundTrip, ZeroPointStrandsKeptByDataAndPly) {
  perm::Strands s = ragged_groom();
  s.offsets.insert(s.offsets.begin() + 2, s.offsets[1]);  // strand 1 now has 0 points
  s.validate();
  EXPECT_TRUE(bit_equal(decode(encode(s, HairFormat::Data), HairFormat::Data), s));
  EXPECT_TRUE(bit_equal(decode(encode(s, HairFormat::Ply), HairFormat::Ply), s));
  EXPECT_NE(error_of([&] { encode(s, HairFormat::Obj); }).find("strand 1 has 0 points"), std::string::npos);
  EXPECT_NE(error_of([&] { encode(s, HairFormat::Hair); }).find("strand 1 has 0 points"), std::string::npos);
}

TEST(IoRoundTrip, FilesOnDiskAcrossFormatsAgree) {
  const auto dir = temp_dir();
  const perm::Strands s = ragged_groom(3);
  perm::Strands first;
  for (const char* ext : {"data", "hair", "ply", "obj"}) {
    const std::string path = (dir / (std::string("groom.") + ext)).string();
    perm::write_hair(path, s);
    const perm::Strands r = perm::read_hair(path);
    EXPECT_TRUE(bit_equal(r, s)) << ext;
  }
  // Chained conversion: data -> hair -> ply -> obj -> data gives the same strands.
  perm::Strands cur = perm::read_hair((dir / "groom.data").string());
  for (const char* ext : {"hair", "ply", "obj", "data"}) {
    const std::string path = (dir / (std::string("chain.") + ext)).string();
    perm::write_hair(path, cur);
    cur = perm::read_hair(path);
  }
  EXPECT_TRUE(bit_equal(cur, s));
  std::filesystem::remove_all(dir);
}

TEST(IoRoundTrip, HairAttributesSurvive) {
  const perm::Strands s = ragged_groom();
  perm::HairAttributes a;
  a.default_thickness = 0.25f;
  a.default_transparency = 0.5f;
  a.default_color[0] = 0.1f;
  a.default_color[1] = 0.2f;
  a.default_color[2] = 0.3f;
  a.info = "made by perm tests";
  a.thickness.resize(s.num_points());
  a.colors.resize(3 * s.num_points());
  for (size_t i = 0; i < a.thickness.size(); ++i) a.thickness[i] = float(i) * 0.5f;
  for (size_t i = 0; i < a.colors.size(); ++i) a.colors[i] = float(i % 7) / 7.0f;
  perm::WriteOptions o;
  o.attributes = &a;
  const auto bytes = perm::encode_hair(s, HairFormat::Hair, o);
  perm::HairAttributes b;
  const perm::Strands r = perm::parse_hair(bytes.data(), bytes.size(), HairFormat::Hair, "t.hair", &b);
  EXPECT_TRUE(bit_equal(r, s));
  EXPECT_EQ(b.default_thickness, a.default_thickness);
  EXPECT_EQ(b.default_transparency, a.default_transparency);
  EXPECT_EQ(b.default_color[2], a.default_color[2]);
  EXPECT_EQ(b.info, a.info);
  EXPECT_TRUE(b.has_segments_array);  // ragged -> segments array
  EXPECT_EQ(b.thickness, a.thickness);
  EXPECT_EQ(b.colors, a.colors);
  EXPECT_TRUE(b.transparency.empty());
  a.thickness.pop_back();
  EXPECT_NE(error_of([&] { perm::encode_hair(s, HairFormat::Hair, o); }).find("thickness"), std::string::npos);
}

TEST(IoData, LayoutMatchesReference) {
  // PERM_REFERENCE §3.1, built by hand: 2 strands (2 points, 0 points).
  std::vector<uint8_t> b = le32({2, 2});
  const float p[6] = {1, 2, 3, 4, 5, 6};
  const auto* pb = reinterpret_cast<const uint8_t*>(p);
  b.insert(b.end(), pb, pb + sizeof(p));
  const auto z = le32({0});
  b.insert(b.end(), z.begin(), z.end());
  const perm::Strands s = decode(b, HairFormat::Data);
  ASSERT_EQ(s.num_strands(), 2u);
  EXPECT_EQ(s.strand_size(0), 2u);
  EXPECT_EQ(s.strand_size(1), 0u);
  EXPECT_EQ(s.points[5], 6.0f);
  EXPECT_EQ(encode(s, HairFormat::Data), b);
}

TEST(IoData, HostileFilesNameTheField) {
  EXPECT_NE(error_of([] { decode({}, HairFormat::Data, "h.data"); }).find("h.data: header field num_strands"),
            std::string::npos);
  EXPECT_NE(error_of([] { decode(le32({-3}), HairFormat::Data, "h.data"); }).find("negative"), std::string::npos);
  EXPECT_NE(error_of([] { decode(le32({2000000000, 1}), HairFormat::Data, "h.data"); }).find("num_strands claims"),
            std::string::npos);
  // Strand 1 claims 4,000,000 points with 12 bytes left.
  auto b = le32({3, 1, 0, 0, 0, 4000000, 0, 0, 0});
  const std::string e = error_of([&] { decode(b, HairFormat::Data, "hair.data"); });
  EXPECT_NE(e.find("hair.data: strand 1 claims 4000000 points"), std::string::npos) << e;
  EXPECT_NE(e.find("12 bytes remain"), std::string::npos) << e;
  EXPECT_NE(error_of([] { decode(le32({1, -1}), HairFormat::Data, "h.data"); }).find("strand 0 has a negative"),
            std::string::npos);
  EXPECT_NE(error_of([] { decode(le32({0, 7}), HairFormat::Data, "h.data"); }).find("unexpected bytes"),
            std::string::npos);
  EXPECT_NE(error_of([] { decode(le32({2, 0, 5}), HairFormat::Data, "h.data"); }).find("strand 1 claims 5 points"), std::string::npos);
}

TEST(IoCyHair, HostileHeadersNameTheField) {
  const perm::Strands s = ragged_groom();
  const auto good = encode(s, HairFormat::Hair);
  auto bad = good;
  bad[0] = 'X';
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("x.hair: bad magic"), std::string::npos);
  bad = good;
  bad[8] = 0xff, bad[9] = 0xff, bad[10] = 0xff, bad[11] = 0x7f;  // point_count huge
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("point_count"), std::string::npos);
  bad = good;
  bad.resize(bad.size() - 4);  // truncated
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("bytes after the header"),
            std::string::npos);
  bad = good;
  bad[128] ^= 1;  // strand 0 segment count now off by one
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("segments array"), std::string::npos);
  bad = std::vector<uint8_t>(good.begin(), good.begin() + 60);
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("128-byte"), std::string::npos);
  bad = good;
  bad[12] &= uint8_t(~2u);  // no points bit
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("no points array"), std::string::npos);
}

TEST(IoCyHair, DefaultSegmentsWhenNoArray) {
  const perm::Strands u = perm::Strands::uniform(4, 3);
  const auto b = encode(u, HairFormat::Hair);
  uint32_t flags, defseg;
  std::memcpy(&flags, b.data() + 12, 4);
  std::memcpy(&defseg, b.data() + 16, 4);
  EXPECT_EQ(flags & 1u, 0u) << "uniform groom should not need a segments array";
  EXPECT_EQ(defseg, 2u);
  EXPECT_EQ(b.size(), 128u + 4 * 3 * 12);
  auto bad = b;
  bad[16] = 5;  // default segments inconsistent with point_count
  EXPECT_NE(error_of([&] { decode(bad, HairFormat::Hair, "x.hair"); }).find("default_segments"), std::string::npos);
}

TEST(IoPly, AcceptsCommonVariants) {
  // ASCII with doubles, extra properties, a `segments` strand element and a comment.
  const std::string a =
      "ply\nformat ascii 1.0\ncomment x\nelement vertex 3\nproperty double x\nproperty double y\n"
      "property double z\nproperty uchar red\nelement curve 2\nproperty ushort segments\nend_header\n"
      "0 0 0 9\n1 0 0 9\n5 5 5 9\n1\n0\n";
  perm::Strands s = decode(text(a), HairFormat::Ply);
  ASSERT_EQ(s.num_strands(), 2u);
  EXPECT_EQ(s.strand_size(0), 2u);
  EXPECT_EQ(s.points[6], 5.0f);
  // Per-vertex strand_id, no strand element.
  const std::string b =
      "ply\r\nformat ascii 1.0\r\nelement vertex 4\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n"
      "property int strand_id\r\nend_header\r\n0 0 0 7\r\n1 1 1 7\r\n2 2 2 3\r\n3 3 3 3\r\n";
  s = decode(text(b), HairFormat::Ply);
  ASSERT_EQ(s.num_strands(), 2u);
  EXPECT_EQ(s.strand_size(1), 2u);
  // Index lists, reversed order.
  const std::string c =
      "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
      "element strand 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 1 1\n2 2 2\n3 2 1 0\n";
  s = decode(text(c), HairFormat::Ply);
  ASSERT_EQ(s.num_strands(), 1u);
  EXPECT_EQ(s.points[0], 2.0f);
}

TEST(IoPly, BigEndianBinary) {
  // vertex element with one point (1, 2, 3) as big-endian floats and one strand of 1 point.
  std::string h = "ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                  "property float z\nelement strand 1\nproperty int vertex_count\nend_header\n";
  std::vector<uint8_t> b = text(h);
  for (float f : {1.0f, 2.0f, 3.0f}) {
    uint32_t u;
    std::memcpy(&u, &f, 4);
    for (int k = 3; k >= 0; --k) b.push_back(uint8_t(u >> (8 * k)));
  }
  b.insert(b.end(), {0, 0, 0, 1});
  const perm::Strands s = decode(b, HairFormat::Ply);
  ASSERT_EQ(s.num_points(), 1u);
  EXPECT_EQ(s.points[2], 3.0f);
}

TEST(IoPly, HostileFilesNameTheField) {
  const std::string head = "ply\nformat ascii 1.0\nelement vertex ";
  const std::string props = "\nproperty float x\nproperty float y\nproperty float z\nelement strand 1\n"
                            "property int vertex_count\nend_header\n";
  EXPECT_NE(error_of([] { decode(text("plx\n"), HairFormat::Ply, "a.ply"); }).find("a.ply: bad magic"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text(head + "99999" + props + "0 0 0\n1\n"), HairFormat::Ply, "a.ply"); })
                .find("claims 99999 rows"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text(head + "-1" + props), HairFormat::Ply, "a.ply"); }).find("non-negative"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text(head + "1" + props + "0 nan 0\n1\n"), HairFormat::Ply, "a.ply"); })
                .find("vertex 0 y: expected a finite float, got 'nan'"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text(head + "1" + props + "0 0 0\n2\n"), HairFormat::Ply, "a.ply"); })
                .find("strand 0 vertex_count"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text(head + "2" + props + "0 0 0\n1 1 1\n1\n"), HairFormat::Ply, "a.ply"); })
                .find("sum to 1"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text("ply\nformat ascii 1.0\nelement vertex 0\n"), HairFormat::Ply, "a.ply"); })
                .find("end_header"),
            std::string::npos);
  EXPECT_NE(error_of([&] { decode(text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n"),
                                  HairFormat::Ply, "a.ply"); })
                .find("no scalar property y"),
            std::string::npos);
  // Binary: truncated body.
  auto b = encode(ragged_groom(), HairFormat::Ply);
  b.resize(b.size() - 3);
  EXPECT_NE(error_of([&] { decode(b, HairFormat::Ply, "b.ply"); }).find("b.ply"), std::string::npos);
  // Huge list length.
  const std::string l = "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                        "property float z\nelement strand 1\nproperty list uint int vertex_indices\nend_header\n";
  auto lb = text(l);
  lb.insert(lb.end(), {0xff, 0xff, 0xff, 0x7f});
  EXPECT_NE(error_of([&] { decode(lb, HairFormat::Ply, "c.ply"); }).find("vertex_indices count"), std::string::npos);
}

TEST(IoObj, ChainsPairsAndNegativeIndices) {
  // Perm-style pairs, out of order, and a chain written with negative indices.
  const std::string t =
      "# test\nv 0 0 0\nv 1 0 0\nv 2 0 0\nl 2 3\nl 1 2\nv 0 1 0\nv 0 2 0\nl -2 -1\nvn 0 0 1\no x\n";
  const perm::Strands s = decode(text(t), HairFormat::Obj);
  ASSERT_EQ(s.num_strands(), 2u);
  EXPECT_EQ(s.strand_size(0), 3u);
  EXPECT_EQ(s.points[3], 1.0f);
  EXPECT_EQ(s.points[6], 2.0f);
  EXPECT_EQ(s.strand_size(1), 2u);
  EXPECT_EQ(s.points[3 * 4 + 1], 2.0f);
}

TEST(IoObj, HostileFilesNameTheLine) {
  auto err = [](const std::string& t) { return error_of([&] { decode(text(t), HairFormat::Obj, "h.obj"); }); };
  EXPECT_NE(err("v 0 0\n").find("h.obj: line 1: vertex 1 coordinate z"), std::string::npos);
  EXPECT_NE(err("v 0 nan 0\n").find("coordinate y"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nl 1 5\n").find("line 2: line index 5 is out of range"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nl 1 0\n").find("not a non-zero integer"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nv 1 1 1\nv 2 2 2\nl 1 2\nl 1 3\n").find("two outgoing"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nv 1 1 1\nv 2 2 2\nl 1 3\nl 2 3\n").find("two incoming"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nv 1 1 1\nv 2 2 2\nl 1 2 3 1\n").find("closed loop"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nv 1 1 1\nl 1 2 1\n").find("closed loop"), std::string::npos);
  EXPECT_NE(err("v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n").find("face"), std::string::npos);
}

TEST(IoRoots, ReadNormalisesAndRoundTrips) {
  const std::string t = "2\n0.1 0.2 0.3\n0 0 6.283185\n-1 2 -3\n3 4 0\n";
  const perm::RootSet r = perm::parse_roots(t, "r.txt");
  ASSERT_EQ(r.size(), 2u);
  EXPECT_FLOAT_EQ(r.normals[2], 1.0f);
  EXPECT_FLOAT_EQ(r.normals[3], 0.6f);
  EXPECT_FLOAT_EQ(r.normals[4], 0.8f);
  EXPECT_EQ(r.positions[3], -1.0f);
  const perm::RootSet back = perm::parse_roots(perm::format_roots(r), "r2.txt");
  EXPECT_EQ(back.positions, r.positions);
  EXPECT_EQ(back.normals, r.normals);
}

TEST(IoRoots, HostileFilesNameTheRoot) {
  auto err = [](const std::string& t) { return error_of([&] { perm::parse_roots(t, "r.txt"); }); };
  EXPECT_NE(err("").find("r.txt: empty"), std::string::npos);
  EXPECT_NE(err("-2\n").find("non-negative"), std::string::npos);
  EXPECT_NE(err("1000000000\n0 0 0\n0 0 1\n").find("root count N = 1000000000"), std::string::npos);
  EXPECT_NE(err("2\n0 0 0\n0 0 1\n1 1 1\n").find("root 1 normal: file ends"), std::string::npos);
  EXPECT_NE(err("1\n0 NaN 0\n0 0 1\n").find("root 0 position y"), std::string::npos);
  EXPECT_NE(err("1\n0 0 0 0\n0 0 1\n").find("more than 3"), std::string::npos);
  perm::RootSet no_normals;
  no_normals.positions = {0, 0, 0};
  EXPECT_NE(error_of([&] { perm::format_roots(no_normals); }).find("normal"), std::string::npos);
}

TEST(IoFrame, KnownAxesMapCorrectly) {
  // Official Perm: +Y up (cm) -> ours +Z up (m); face +Z -> ours -Y.
  float up[3] = {0, 100, 0}, face[3] = {0, 0, 100}, side[3] = {100, 0, 0};
  perm::convert_frame(up, 1, perm::Frame::Perm, perm::Frame::Blender);
  perm::convert_frame(face, 1, perm::Frame::Perm, perm::Frame::Blender);
  perm::convert_frame(side, 1, perm::Frame::Perm, perm::Frame::Blender);
  EXPECT_EQ(up[0], 0.0f);
  EXPECT_EQ(up[1], 0.0f);
  EXPECT_EQ(up[2], 1.0f);
  EXPECT_EQ(face[1], -1.0f);
  EXPECT_EQ(face[2], 0.0f);
  EXPECT_EQ(side[0], 1.0f);
  float usc[3] = {0.5f, 2.0f, 3.0f};
  perm::convert_frame(usc, 1, perm::Frame::Usc, perm::Frame::Perm);  // same axes, m -> cm
  EXPECT_EQ(usc[0], 50.0f);
  EXPECT_EQ(usc[1], 200.0f);
  EXPECT_EQ(usc[2], 300.0f);
  // The rotation is proper (determinant +1) for every pair.
  for (auto a : {perm::Frame::Blender, perm::Frame::Perm, perm::Frame::Usc})
    for (auto b : {perm::Frame::Blender, perm::Frame::Perm, perm::Frame::Usc}) {
      const perm::FrameTransform t = perm::frame_transform(a, b);
      const float* R = t.rotation;
      const float det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
                        R[2] * (R[3] * R[7] - R[4] * R[6]);
      EXPECT_EQ(det, 1.0f) << perm::frame_name(a) << "->" << perm::frame_name(b);
    }
  EXPECT_EQ(perm::frame_from_name("USC"), perm::Frame::Usc);
  EXPECT_NE(error_of([] { perm::frame_from_name("maya"); }).find("unknown frame 'maya'"), std::string::npos);
}

TEST(IoFrame, RoundTripsAndNormalsOnlyRotate) {
  perm::Strands s = ragged_groom();
  for (float& v : s.points) v = std::fmod(v, 50.0f);  // keep the cm values finite after scaling
  const perm::Strands orig = s;
  perm::convert_frame(s, perm::Frame::Perm, perm::Frame::Blender);
  perm::convert_frame(s, perm::Frame::Blender, perm::Frame::Perm);
  for (size_t i = 0; i < s.points.size(); ++i)
    EXPECT_NEAR(s.points[i], orig.points[i], 1e-6f * std::max(1.0f, std::abs(orig.points[i])));
  perm::RootSet r;
  r.positions = {0, 50, 10};
  r.normals = {0, 1, 0};
  perm::convert_frame(r, perm::Frame::Perm, perm::Frame::Blender);
  EXPECT_FLOAT_EQ(r.positions[1], -0.1f);
  EXPECT_FLOAT_EQ(r.positions[2], 0.5f);
  EXPECT_EQ(r.normals[2], 1.0f);  // unit, not scaled by 0.01
}

TEST(IoFiles, ExtensionsAndAtomicWrite) {
  EXPECT_EQ(perm::hair_format_from_path("a/b.HAIR"), HairFormat::Hair);
  EXPECT_NE(error_of([] { perm::hair_format_from_path("dir.ply/file"); }).find("unknown hair file extension"),
            std::string::npos);
  EXPECT_NE(error_of([] { perm::read_hair("/nonexistent/x.data"); }).find("/nonexistent/x.data: cannot open"),
            std::string::npos);
  const auto dir = temp_dir();
  const std::string path = (dir / "keep.obj").string();
  perm::write_hair(path, ragged_groom());
  perm::Strands bad = ragged_groom();
  bad.points[5] = std::nanf("");
  EXPECT_NE(error_of([&] { perm::write_hair(path, bad); }).find("not finite"), std::string::npos);
  EXPECT_TRUE(bit_equal(perm::read_hair(path), ragged_groom())) << "a failed write must not touch the old file";
  std::filesystem::remove_all(dir);
}

TEST(IoRoundTrip, LargeTextFilesSpanManyFormatterChunks) {
  // > 65536 points: the text writers format in parallel chunks, which must join in order.
  perm::Strands s = perm::Strands::uniform(1500, 100);
  for (size_t i = 0; i < s.points.size(); ++i) s.points[i] = std::sin(float(i)) * 0.37f;
  EXPECT_TRUE(bit_equal(decode(encode(s, HairFormat::Obj), HairFormat::Obj), s));
  EXPECT_TRUE(bit_equal(decode(encode(s, HairFormat::Ply, true), HairFormat::Ply), s));
}

TEST(IoSamples, HandBuiltFilesOfEveryFormatAgree) {
  // native/tests/data/io: the same 3 strands (3, 1, 2 points) built by hand (struct / text), not by perm.
  const std::string dir = std::string(PERM_TEST_DATA_DIR) + "/io/";
  perm::HairAttributes attrs;
  const perm::Strands ref = perm::read_hair(dir + "tiny.data");
  ASSERT_EQ(ref.offsets, (std::vector<int32_t>{0, 3, 4, 6}));
  EXPECT_EQ(ref.points[7], 2.0f);
  EXPECT_EQ(ref.points[8], -0.25f);
  EXPECT_EQ(ref.points[16], -3.5f);
  EXPECT_TRUE(bit_equal(perm::read_hair(dir + "tiny.hair", &attrs), ref));
  EXPECT_TRUE(attrs.has_segments_array);
  EXPECT_EQ(attrs.info, "hand-built test file");
  ASSERT_EQ(attrs.thickness.size(), 6u);
  EXPECT_EQ(attrs.thickness[5], 0.6f);
  EXPECT_EQ(attrs.default_color[1], 0.5f);
  EXPECT_TRUE(bit_equal(perm::read_hair(dir + "tiny_pairs.obj"), ref));
  EXPECT_TRUE(bit_equal(perm::read_hair(dir + "tiny_ascii.ply"), ref));
  const perm::RootSet r = perm::read_roots(dir + "tiny_roots.txt");
  ASSERT_EQ(r.size(), 2u);
  EXPECT_EQ(r.normals[1], 1.0f);
  EXPECT_FLOAT_EQ(r.normals[3], 0.6f);
}
