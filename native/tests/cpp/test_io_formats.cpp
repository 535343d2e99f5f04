// io: the formats other tools write (issue 31): PLY dialects (hairutil / CT2Hair nsegs, edge elements, vertex-only),
// CT2Hair .bin, .npy / .npz, USD text curves; every reader against every writer; root files with bad normals.
// Every input file is built here, byte by byte or as text, independently of perm's writers.
#include <gtest/gtest.h>

#include <zlib.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <random>
#include <string>

#include "io/io_detail.h"
#include "perm/io.h"
#include "test_util.h"

namespace {

using perm::HairFormat;
using perm_test::error_of;

const HairFormat kAllFormats[] = {HairFormat::Data, HairFormat::Hair, HairFormat::Ply, HairFormat::Obj,
                                  HairFormat::Bin,  HairFormat::Npy,  HairFormat::Npz, HairFormat::Usda};

bool bit_equal(const perm::Strands& a, const perm::Strands& b) {
  return a.offsets == b.offsets && a.points.size() == b.points.size() &&
         std::memcmp(a.points.data(), b.points.data(), a.points.size() * sizeof(float)) == 0;
}

// Every strand the same length, with awkward floats: negative zero, a denormal, the largest float, tiny and huge.
perm::Strands awkward_uniform(size_t strands = 7, size_t points = 5, unsigned seed = 11) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  perm::Strands s = perm::Strands::uniform(strands, points);
  for (float& v : s.points) v = u(rng) * std::pow(10.0f, float(int(rng() % 9) - 4));
  s.points[0] = -0.0f;
  s.points[1] = 1e-40f;
  s.points[2] = 3.4e38f;
  s.points[4] = 0.1f;
  return s;
}

// Ragged, every strand >= 2 points (what USD curves and OBJ can hold).
perm::Strands ragged_two_plus(unsigned seed = 5) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-0.3f, 0.3f);
  perm::Strands s;
  for (int n : {2, 9, 3, 40, 2}) {
    std::vector<float> p(3 * size_t(n));
    for (float& v : p) v = u(rng);
    s.add_strand(p.data(), size_t(n));
  }
  return s;
}

std::vector<uint8_t> encode(const perm::Strands& s, HairFormat f, const perm::WriteOptions& o = {}) {
  return perm::encode_hair(s, f, o);
}
perm::Strands decode(const std::vector<uint8_t>& b, HairFormat f, const std::string& name = "t",
                     const perm::ReadOptions& o = {}, perm::ReadInfo* info = nullptr,
                     perm::HairAttributes* attributes = nullptr) {
  return perm::parse_hair(b.data(), b.size(), f, name, attributes, o, info);
}
std::vector<uint8_t> text(const std::string& s) { return std::vector<uint8_t>(s.begin(), s.end()); }
bool has(const std::string& haystack, const std::string& needle) { return haystack.find(needle) != std::string::npos; }

// ---- a PLY builder (one encoding, values appended row by row) -------------------------------------------------
class PlyBuilder {
 public:
  explicit PlyBuilder(std::string format) : format_(std::move(format)) {}
  void header(const std::string& lines) { header_ += lines; }
  template <typename T>
  void put(T v) {
    if (format_ == "ascii") {
      if constexpr (std::is_floating_point_v<T>) perm::io_detail::append_float(text_, float(v));
      else perm::io_detail::append_int(text_, (long long)v);
      text_ += ' ';
      return;
    }
    uint8_t b[sizeof(T)];
    std::memcpy(b, &v, sizeof(T));
    if (format_ == "binary_big_endian") std::reverse(b, b + sizeof(T));
    body_.insert(body_.end(), b, b + sizeof(T));
  }
  void end_row() {
    if (format_ == "ascii") text_ += '\n';
  }
  std::vector<uint8_t> bytes() const {
    std::vector<uint8_t> out = text("ply\nformat " + format_ + " 1.0\n" + header_ + "end_header\n");
    out.insert(out.end(), body_.begin(), body_.end());
    out.insert(out.end(), text_.begin(), text_.end());
    return out;
  }

 private:
  std::string format_, header_, text_;
  std::vector<uint8_t> body_;
};

const char* kPlyFormats[] = {"ascii", "binary_little_endian", "binary_big_endian"};

// hairutil / CT2Hair layout: vertex x y z red green blue, strand nsegs (of `count_type`), optional edges.
template <typename Count>
std::vector<uint8_t> hairutil_ply(const perm::Strands& s, const std::string& format, const std::string& count_type,
                                  bool edges) {
  PlyBuilder b(format);
  size_t segments = 0;
  for (size_t i = 0; i < s.num_strands(); ++i) segments += s.strand_size(i) - 1;
  b.header("comment written by a test, in the layout hairutil writes\nelement vertex " +
           std::to_string(s.num_points()) +
           "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
           "property uchar blue\nelement strand " + std::to_string(s.num_strands()) + "\nproperty " + count_type +
           " nsegs\n" + (edges ? "element edge " + std::to_string(segments) + "\nproperty int vertex1\nproperty int vertex2\n" : ""));
  for (size_t i = 0; i < s.num_points(); ++i) {
    for (int k = 0; k < 3; ++k) b.put(s.points[3 * i + k]);
    for (uint8_t c : {uint8_t(200), uint8_t(100), uint8_t(i)}) b.put(c);
    b.end_row();
  }
  for (size_t i = 0; i < s.num_strands(); ++i) {
    b.put(Count(s.strand_size(i) - 1));
    b.end_row();
  }
  if (edges)
    for (size_t i = 0; i < s.num_strands(); ++i)
      for (int32_t v = s.offsets[i]; v + 1 < s.offsets[i + 1]; ++v) {
        b.put(int32_t(v));
        b.put(int32_t(v + 1));
        b.end_row();
      }
  return b.bytes();
}

// Vertices (x y z, plus a double and a list property to skip) and an edge element; strands listed last-first and
// each strand's edges in reverse, so chaining has work to do.
std::vector<uint8_t> edge_ply(const perm::Strands& s, const std::string& format) {
  PlyBuilder b(format);
  size_t segments = 0;
  for (size_t i = 0; i < s.num_strands(); ++i) segments += s.strand_size(i) - 1;
  b.header("element vertex " + std::to_string(s.num_points()) +
           "\nproperty float x\nproperty double confidence\nproperty float y\nproperty float z\n"
           "property list uchar float extra\nelement edge " + std::to_string(segments) +
           "\nproperty uint vertex1\nproperty uint vertex2\n");
  for (size_t i = 0; i < s.num_points(); ++i) {
    b.put(s.points[3 * i]);
    b.put(0.5);
    b.put(s.points[3 * i + 1]);
    b.put(s.points[3 * i + 2]);
    b.put(uint8_t(2));
    b.put(1.0f);
    b.put(2.0f);
    b.end_row();
  }
  for (size_t i = s.num_strands(); i-- > 0;)
    for (int32_t v = s.offsets[i + 1] - 1; v > s.offsets[i]; --v) {
      b.put(uint32_t(v - 1));
      b.put(uint32_t(v));
      b.end_row();
    }
  return b.bytes();
}

// ---- little-endian byte helpers ---------------------------------------------------------------------------------
template <typename T>
void put_le(std::vector<uint8_t>& b, T v) {
  uint8_t x[sizeof(T)];
  std::memcpy(x, &v, sizeof(T));
  b.insert(b.end(), x, x + sizeof(T));
}

// An NPY file by hand: `version` 1..3, header dict text as given (padded to 64 bytes), then the raw data.
std::vector<uint8_t> npy_file(const std::string& dict, const std::vector<uint8_t>& data, int version = 1) {
  std::vector<uint8_t> b = {0x93, 'N', 'U', 'M', 'P', 'Y', uint8_t(version), 0};
  const size_t pre = version == 1 ? 10 : 12;
  std::string h = dict;
  while ((pre + h.size() + 1) % 64) h += ' ';
  h += '\n';
  if (version == 1) put_le(b, uint16_t(h.size()));
  else put_le(b, uint32_t(h.size()));
  b.insert(b.end(), h.begin(), h.end());
  b.insert(b.end(), data.begin(), data.end());
  return b;
}
template <typename T>
std::vector<uint8_t> raw(const std::vector<float>& v, bool big_endian = false) {
  std::vector<uint8_t> b;
  for (float f : v) {
    const T x = T(f);
    uint8_t c[sizeof(T)];
    std::memcpy(c, &x, sizeof(T));
    if (big_endian) std::reverse(c, c + sizeof(T));
    b.insert(b.end(), c, c + sizeof(T));
  }
  return b;
}

// A ZIP by hand (as Python's zipfile writes it): local headers, data, central directory, end record.
struct ZipEntry {
  std::string name;
  std::vector<uint8_t> data;
  bool deflate = false;
};
std::vector<uint8_t> zip_file(const std::vector<ZipEntry>& entries, bool corrupt_crc = false) {
  std::vector<uint8_t> out, cd;
  for (const ZipEntry& e : entries) {
    std::vector<uint8_t> stored = e.data;
    if (e.deflate) {
      z_stream z{};
      EXPECT_EQ(deflateInit2(&z, 6, Z_DEFLATED, -MAX_WBITS, 8, Z_DEFAULT_STRATEGY), Z_OK);
      stored.resize(deflateBound(&z, uLong(e.data.size())));
      z.next_in = const_cast<Bytef*>(e.data.data());
      z.avail_in = uInt(e.data.size());
      z.next_out = stored.data();
      z.avail_out = uInt(stored.size());
      EXPECT_EQ(deflate(&z, Z_FINISH), Z_STREAM_END);
      stored.resize(z.total_out);
      deflateEnd(&z);
    }
    const uint32_t crc = uint32_t(crc32(0, e.data.data(), uInt(e.data.size()))) ^ (corrupt_crc ? 1u : 0u);
    const uint32_t offset = uint32_t(out.size());
    auto common = [&](std::vector<uint8_t>& b) {
      put_le(b, uint16_t(20));
      put_le(b, uint16_t(0));
      put_le(b, uint16_t(e.deflate ? 8 : 0));
      put_le(b, uint32_t(0x00210000));  // time, date
      put_le(b, crc);
      put_le(b, uint32_t(stored.size()));
      put_le(b, uint32_t(e.data.size()));
      put_le(b, uint16_t(e.name.size()));
      put_le(b, uint16_t(0));
    };
    put_le(out, uint32_t(0x04034b50));
    common(out);
    out.insert(out.end(), e.name.begin(), e.name.end());
    out.insert(out.end(), stored.begin(), stored.end());
    put_le(cd, uint32_t(0x02014b50));
    put_le(cd, uint16_t(20));
    common(cd);
    for (int k = 0; k < 3; ++k) put_le(cd, uint16_t(0));  // comment length, disk, internal attributes
    put_le(cd, uint32_t(0));
    put_le(cd, offset);
    cd.insert(cd.end(), e.name.begin(), e.name.end());
  }
  const uint32_t cd_offset = uint32_t(out.size());
  out.insert(out.end(), cd.begin(), cd.end());
  put_le(out, uint32_t(0x06054b50));
  put_le(out, uint32_t(0));
  put_le(out, uint16_t(entries.size()));
  put_le(out, uint16_t(entries.size()));
  put_le(out, uint32_t(cd.size()));
  put_le(out, cd_offset);
  put_le(out, uint16_t(0));
  return out;
}

std::string npy_dict(const std::string& descr, const std::string& shape, bool fortran = false) {
  return "{'descr': '" + descr + "', 'fortran_order': " + (fortran ? "True" : "False") + ", 'shape': " + shape + ", }";
}

}  // namespace

// ---- every format -----------------------------------------------------------------------------------------------

TEST(IoFormats, ExtensionsNameTheNewFormats) {
  EXPECT_EQ(perm::hair_format_from_path("a/x.BIN"), HairFormat::Bin);
  EXPECT_EQ(perm::hair_format_from_path("x.npy"), HairFormat::Npy);
  EXPECT_EQ(perm::hair_format_from_path("x.npz"), HairFormat::Npz);
  EXPECT_EQ(perm::hair_format_from_path("x.usda"), HairFormat::Usda);
  EXPECT_EQ(perm::hair_format_from_path("x.usd"), HairFormat::Usda);
  EXPECT_TRUE(has(error_of([] { perm::hair_format_from_path("x.abc"); }), ".bin, .npy, .npz or .usda"));
  EXPECT_TRUE(has(error_of([] { perm::write_hair("/tmp/never.usdc", awkward_uniform()); }), "text USD only"));
}

TEST(IoFormats, LosslessFormatsRoundTripBitExactly) {
  // .bin holds ragged strands with 0- and 1-point strands; .npy / .npz uniform ones; .usda strands of >= 2 points.
  perm::Strands ragged = ragged_two_plus();
  const float one[3] = {1e-40f, -0.0f, 3.4e38f};
  ragged.add_strand(one, 1);
  ragged.offsets.push_back(ragged.offsets.back());  // a 0-point strand
  EXPECT_TRUE(bit_equal(decode(encode(ragged, HairFormat::Bin), HairFormat::Bin), ragged));
  const perm::Strands u = awkward_uniform();
  for (HairFormat f : {HairFormat::Bin, HairFormat::Npy, HairFormat::Npz, HairFormat::Usda})
    EXPECT_TRUE(bit_equal(decode(encode(u, f), f), u)) << perm::hair_format_name(f);
  const perm::Strands r2 = ragged_two_plus();
  EXPECT_TRUE(bit_equal(decode(encode(r2, HairFormat::Usda), HairFormat::Usda), r2));
  for (HairFormat f : {HairFormat::Bin, HairFormat::Npy, HairFormat::Npz, HairFormat::Usda})
    EXPECT_EQ(decode(encode(perm::Strands(), f), f).num_strands(), 0u) << perm::hair_format_name(f) << " empty";
  // Strands of 0 points are not an array (and an (N, 0, 3) header is refused: no bytes would bound N).
  perm::Strands zeros;
  zeros.offsets = {0, 0, 0, 0};
  EXPECT_TRUE(has(error_of([&] { encode(zeros, HairFormat::Npy); }), "strands of 0 points"));
  EXPECT_TRUE(has(error_of([] { decode(npy_file(npy_dict("<f4", "(2000000000, 0, 3)"), {}), HairFormat::Npy); }),
                  "holds 2000000000 strands of no points"));
}

TEST(IoFormats, EveryReaderReadsWhatEveryWriterWrote) {
  // The table: write with A, read with A, write that with B, read with B: the strands never change.
  const perm::Strands g = awkward_uniform(6, 4, 3);
  for (HairFormat a : kAllFormats) {
    const perm::Strands via_a = decode(encode(g, a), a, std::string("via ") + perm::hair_format_name(a));
    ASSERT_TRUE(bit_equal(via_a, g)) << "writer " << perm::hair_format_name(a) << " -> its reader";
    for (HairFormat b : kAllFormats) {
      const perm::Strands via_b = decode(encode(via_a, b), b);
      EXPECT_TRUE(bit_equal(via_b, g)) << perm::hair_format_name(a) << " -> " << perm::hair_format_name(b);
    }
  }
  perm::WriteOptions ascii;
  ascii.ascii = true;
  EXPECT_TRUE(bit_equal(decode(encode(g, HairFormat::Ply, ascii), HairFormat::Ply), g)) << "ply ascii";
}

TEST(IoFormats, FilesOnDiskOfTheNewFormats) {
  const auto dir = std::filesystem::temp_directory_path() / ("perm_test_io_formats_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const perm::Strands g = awkward_uniform(3, 6);
  for (const char* ext : {"bin", "npy", "npz", "usda", "usd"}) {
    const std::string path = (dir / (std::string("g.") + ext)).string();
    perm::write_hair(path, g);
    perm::ReadInfo info;
    EXPECT_TRUE(bit_equal(perm::read_hair(path, nullptr, {}, &info), g)) << ext;
  }
  std::filesystem::remove_all(dir);
}

// ---- PLY dialects -----------------------------------------------------------------------------------------------

TEST(IoPlyDialects, HairutilNsegsOfAnyIntegerTypeInEveryEncoding) {
  const perm::Strands s = ragged_two_plus();
  for (const char* fmt : kPlyFormats) {
    for (bool edges : {false, true}) {
      perm::ReadInfo info;
      const auto u16 = hairutil_ply<uint16_t>(s, fmt, "ushort", edges);
      EXPECT_TRUE(bit_equal(decode(u16, HairFormat::Ply, "hu.ply", {}, &info), s)) << fmt << " ushort";
      EXPECT_TRUE(has(info.dialect, "segment counts (nsegs)")) << info.dialect;
      EXPECT_TRUE(has(info.dialect, fmt)) << info.dialect;
      EXPECT_EQ(has(info.dialect, "edge element not used"), edges) << info.dialect;
      EXPECT_TRUE(bit_equal(decode(hairutil_ply<uint8_t>(s, fmt, "uchar", edges), HairFormat::Ply), s)) << fmt;
      EXPECT_TRUE(bit_equal(decode(hairutil_ply<int32_t>(s, fmt, "int", edges), HairFormat::Ply), s)) << fmt;
      EXPECT_TRUE(bit_equal(decode(hairutil_ply<uint32_t>(s, fmt, "uint32", edges), HairFormat::Ply), s)) << fmt;
      EXPECT_TRUE(bit_equal(decode(hairutil_ply<int16_t>(s, fmt, "short", edges), HairFormat::Ply), s)) << fmt;
    }
  }
  // num_segments is the other spelling.
  std::string t = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                  "element strand 1\nproperty int num_segments\nend_header\n0 0 0\n1 0 0\n2 0 0\n2\n";
  EXPECT_EQ(decode(text(t), HairFormat::Ply).strand_size(0), 3u);
}

TEST(IoPlyDialects, EdgesChainIntoStrandsInEveryEncoding) {
  const perm::Strands s = ragged_two_plus(9);
  for (const char* fmt : kPlyFormats) {
    perm::ReadInfo info;
    const perm::Strands r = decode(edge_ply(s, fmt), HairFormat::Ply, "e.ply", {}, &info);
    EXPECT_TRUE(bit_equal(r, s)) << fmt;
    EXPECT_TRUE(has(info.dialect, "edge element")) << info.dialect;
  }
}

TEST(IoPlyDialects, BadEdgesNameTheVertex) {
  auto ply = [](const std::string& edges, int n_edges, const std::string& props = "property int vertex1\nproperty int vertex2\n") {
    return text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                "element edge " + std::to_string(n_edges) + "\n" + props + "end_header\n0 0 0\n1 0 0\n2 0 0\n3 0 0\n" +
                edges);
  };
  auto err = [&](const std::vector<uint8_t>& b) { return error_of([&] { decode(b, HairFormat::Ply, "e.ply"); }); };
  EXPECT_TRUE(has(err(ply("0 1\n0 2\n", 2)), "vertex 0 has two outgoing segments")) << err(ply("0 1\n0 2\n", 2));
  EXPECT_TRUE(has(err(ply("0 2\n1 2\n", 2)), "vertex 2 has two incoming"));
  EXPECT_TRUE(has(err(ply("0 1\n1 2\n2 0\n", 3)), "closed loop"));
  EXPECT_TRUE(has(err(ply("0 4\n", 1)), "edge 0 vertex2 = 4"));
  EXPECT_TRUE(has(err(ply("1 1\n", 1)), "edge 0 joins vertex 1 to itself"));
  EXPECT_TRUE(has(err(ply("0\n", 1, "property int vertex1\n")), "one scalar vertex1 and one scalar vertex2"));
  // Vertices on no edge are dropped (and the reader says how many).
  perm::ReadInfo info;
  const perm::Strands s = decode(ply("2 3\n", 1), HairFormat::Ply, "e.ply", {}, &info);
  ASSERT_EQ(s.num_strands(), 1u);
  EXPECT_EQ(s.points[0], 2.0f);
  EXPECT_TRUE(has(info.dialect, "2 vertices on no edge dropped")) << info.dialect;
}

TEST(IoPlyDialects, VertexOnlyFilesNeedPointsPerStrand) {
  const perm::Strands s = awkward_uniform(4, 3);
  for (const char* fmt : kPlyFormats) {
    PlyBuilder b(fmt);
    b.header("element vertex 12\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n");
    for (size_t i = 0; i < 12; ++i) {
      for (int k = 0; k < 3; ++k) b.put(s.points[3 * i + k]);
      b.put(uint8_t(1));
      b.end_row();
    }
    const std::string e = error_of([&] { decode(b.bytes(), HairFormat::Ply, "v.ply"); });
    EXPECT_TRUE(has(e, "--points-per-strand N")) << e;
    perm::ReadOptions o;
    o.points_per_strand = 3;
    perm::ReadInfo info;
    EXPECT_TRUE(bit_equal(decode(b.bytes(), HairFormat::Ply, "v.ply", o, &info), s)) << fmt;
    EXPECT_TRUE(has(info.dialect, "3 points per strand")) << info.dialect;
    o.points_per_strand = 5;
    EXPECT_TRUE(has(error_of([&] { decode(b.bytes(), HairFormat::Ply, "v.ply", o); }),
                    "12 vertices are not a whole number of strands of 5 points"));
  }
  // A file that says where strands start ignores points_per_strand.
  perm::ReadOptions o;
  o.points_per_strand = 7;
  const perm::Strands r = ragged_two_plus();
  EXPECT_TRUE(bit_equal(decode(encode(r, HairFormat::Ply), HairFormat::Ply, "p.ply", o), r));
}

// ---- CT2Hair .bin -----------------------------------------------------------------------------------------------

TEST(IoBin, LayoutBuiltByHand) {
  // 2 strands: 2 points (x y z + 4 values each), then 1 point.
  std::vector<uint8_t> b;
  put_le(b, int32_t(2));
  put_le(b, int32_t(2));
  for (float v : {1.f, 2.f, 3.f, 9.f, 9.f, 9.f, 9.f, 4.f, 5.f, 6.f, 8.f, 8.f, 8.f, 8.f}) put_le(b, v);
  put_le(b, int32_t(1));
  for (float v : {7.f, 8.f, 9.f, 0.5f, 0.5f, 0.5f, 0.5f}) put_le(b, v);
  const perm::Strands s = decode(b, HairFormat::Bin);
  ASSERT_EQ(s.offsets, (std::vector<int32_t>{0, 2, 3}));
  EXPECT_EQ(s.points, (std::vector<float>{1, 2, 3, 4, 5, 6, 7, 8, 9}));
  // We write the four extra values as zeros: the same layout, the same size.
  const auto w = encode(s, HairFormat::Bin);
  ASSERT_EQ(w.size(), b.size());
  float extra[4];
  std::memcpy(extra, w.data() + 8 + 12, 16);
  EXPECT_EQ(extra[0], 0.0f);
  EXPECT_EQ(extra[3], 0.0f);
}

TEST(IoBin, HostileFilesAreRefusedBeforeAllocating) {
  auto err = [](std::initializer_list<int32_t> v) {
    std::vector<uint8_t> b;
    for (int32_t x : v) put_le(b, x);
    return error_of([&] { decode(b, HairFormat::Bin, "c.bin"); });
  };
  EXPECT_TRUE(has(err({}), "c.bin: header field num_strands"));
  EXPECT_TRUE(has(err({-1}), "negative"));
  EXPECT_TRUE(has(err({2000000000, 0}), "num_strands claims 2000000000 strands"));
  const std::string e = err({1, 50000000, 0, 0, 0});
  EXPECT_TRUE(has(e, "strand 0 claims 50000000 points (1400000000 bytes at 7 floats per point)")) << e;
  EXPECT_TRUE(has(err({1, -3}), "strand 0 has a negative point count"));
  EXPECT_TRUE(has(err({0, 5}), "unexpected bytes after the last strand"));
  // A .data file (3 floats per point) read as .bin does not fit.
  EXPECT_TRUE(has(err({1, 1, 0, 0, 0}), "strand 0 claims 1 points"));
}

// ---- .npy / .npz ------------------------------------------------------------------------------------------------

TEST(IoNpy, HandBuiltArraysOfEveryVersionAndDtype) {
  const perm::Strands g = awkward_uniform(2, 3);
  const std::vector<float>& v = g.points;
  for (int version : {1, 2, 3}) {
    const auto f4 = npy_file(npy_dict("<f4", "(2, 3, 3)"), raw<float>(v), version);
    EXPECT_TRUE(bit_equal(decode(f4, HairFormat::Npy), g)) << "version " << version;
  }
  EXPECT_TRUE(bit_equal(decode(npy_file(npy_dict(">f4", "(2, 3, 3)"), raw<float>(v, true)), HairFormat::Npy), g));
  EXPECT_TRUE(bit_equal(decode(npy_file(npy_dict("<f8", "(2, 3, 3)"), raw<double>(v)), HairFormat::Npy), g));
  // Keys in another order, double quotes.
  EXPECT_TRUE(bit_equal(
      decode(npy_file("{\"shape\": (2, 3, 3), \"fortran_order\": False, \"descr\": \"<f4\"}", raw<float>(v)),
             HairFormat::Npy),
      g));
  // (M, 3) points cut into strands.
  perm::ReadOptions o;
  o.points_per_strand = 3;
  const auto flat = npy_file(npy_dict("<f4", "(6, 3)"), raw<float>(v));
  EXPECT_TRUE(bit_equal(decode(flat, HairFormat::Npy, "f.npy", o), g));
  EXPECT_TRUE(has(error_of([&] { decode(flat, HairFormat::Npy, "f.npy"); }), "--points-per-strand"));
  // What we write is what numpy writes for np.save(a.astype('<f4')): v1, 64-byte aligned, this dictionary.
  const auto w = encode(g, HairFormat::Npy);
  ASSERT_GT(w.size(), 10u);
  const size_t header = w[8] | (size_t(w[9]) << 8);
  EXPECT_EQ((10 + header) % 64, 0u);
  EXPECT_TRUE(has(std::string(w.begin() + 10, w.begin() + 10 + long(header)),
                  "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 3), }"));
}

TEST(IoNpy, WrongShapesDtypesAndSizesAreClearErrors) {
  auto err = [](const std::string& dict, size_t bytes) {
    return error_of([&] { decode(npy_file(dict, std::vector<uint8_t>(bytes)), HairFormat::Npy, "a.npy"); });
  };
  EXPECT_TRUE(has(err(npy_dict("<i4", "(2, 3, 3)"), 72), "dtype '<i4' is not read"));
  EXPECT_TRUE(has(err(npy_dict("<f4", "(2, 3, 3)", true), 72), "Fortran-order"));
  EXPECT_TRUE(has(err(npy_dict("<f4", "(2, 3, 4)"), 96), "shape (2, 3, 4); expected (N, P, 3)"));
  EXPECT_TRUE(has(err(npy_dict("<f4", "(2, 3, 3)"), 71), "needs 18 x 4 bytes but the file holds 71"));
  // A shape claiming far more than the file holds is refused without allocating it.
  EXPECT_TRUE(has(err(npy_dict("<f4", "(100000, 100000, 3)"), 16), "more than 2^31-1 points"));
  EXPECT_TRUE(has(err(npy_dict("<f4", "(1000, 1000, 3)"), 16), "needs 3000000 x 4 bytes"));
  EXPECT_TRUE(has(error_of([] { decode(text("\x93NUMPX"), HairFormat::Npy, "a.npy"); }), "bad magic"));
  EXPECT_TRUE(has(err("{'descr': '<f4', 'fortran_order': False}", 0), "lacks 'descr' or 'shape'"));
  // Ragged strands cannot be an (N, P, 3) array.
  const std::string e = error_of([] { encode(ragged_two_plus(), HairFormat::Npy); });
  EXPECT_TRUE(has(e, "strand 1 has 9 points but strand 0 has 2")) << e;
  EXPECT_TRUE(has(e, "--resample")) << e;
  EXPECT_TRUE(has(error_of([] { encode(ragged_two_plus(), HairFormat::Npz); }), "same P for every strand"));
}

TEST(IoNpz, StoredAndDeflatedMembersAsNumpyWritesThem) {
  const perm::Strands g = awkward_uniform(3, 4);
  const auto npy = encode(g, HairFormat::Npy);
  for (bool deflate : {false, true}) {
    perm::ReadInfo info;
    // np.savez(f, strands=a) / np.savez_compressed.
    const auto z = zip_file({{"other.npy", npy, deflate}, {"strands.npy", npy, deflate}});
    EXPECT_TRUE(bit_equal(decode(z, HairFormat::Npz, "a.npz", {}, &info), g)) << deflate;
    EXPECT_TRUE(has(info.dialect, deflate ? "member strands.npy (deflated)" : "member strands.npy (stored)"))
        << info.dialect;
    // np.savez(f, hair=a, roots=b): the only (N, P, 3) member is the strands.
    const auto roots = npy_file(npy_dict("<f4", "(4, 3)"), raw<float>(std::vector<float>(12, 1.0f)));
    EXPECT_TRUE(bit_equal(decode(zip_file({{"roots.npy", roots, deflate}, {"hair.npy", npy, deflate}}), HairFormat::Npz), g));
  }
  // Two candidate arrays and none called strands: name them.
  const std::string e = error_of([&] { decode(zip_file({{"a.npy", npy}, {"b.npy", npy}}), HairFormat::Npz, "t.npz"); });
  EXPECT_TRUE(has(e, "2 members hold an (N, P, 3) float array (members: a.npy, b.npy)")) << e;
  EXPECT_TRUE(has(error_of([&] { decode(zip_file({{"strands.npy", npy, true}}, true), HairFormat::Npz, "t.npz"); }),
                  "CRC mismatch"));
  auto cut = zip_file({{"strands.npy", npy, true}});
  cut.resize(cut.size() - 30);
  EXPECT_TRUE(has(error_of([&] { decode(cut, HairFormat::Npz, "t.npz"); }), "t.npz"));
  // A member claiming to inflate to far more than deflate can expand is refused before allocating.
  auto bomb = zip_file({{"strands.npy", npy, true}});
  const size_t cd = bomb.size() - 22 - (46 + 11);
  const uint32_t huge = 0xF0000000u;
  std::memcpy(bomb.data() + cd + 24, &huge, 4);
  EXPECT_TRUE(has(error_of([&] { decode(bomb, HairFormat::Npz, "t.npz"); }), "more than deflate can expand"));
  EXPECT_TRUE(has(error_of([&] { decode(text("PK\x03\x04 not a zip at all, just text"), HairFormat::Npz, "t.npz"); }),
                  "no end-of-central-directory"));
}

// ---- USD text ---------------------------------------------------------------------------------------------------

namespace {
// Modelled on what Blender 4.x's USD exporter writes for a hair Curves object (an Xform holding a BasisCurves).
std::string blender_usda(const std::string& type, const std::string& interpolation) {
  return "#usda 1.0\n(\n    doc = \"Blender v4.2.0\"\n    metersPerUnit = 1\n    upAxis = \"Z\"\n"
         "    defaultPrim = \"root\"\n)\n\ndef Xform \"root\" (\n    customData = {\n        dictionary Blender = {\n"
         "            bool generated = 1\n        }\n    }\n)\n{\n    def Xform \"Curves\"\n    {\n"
         "        matrix4d xformOp:transform = ( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1) )\n"
         "        uniform token[] xformOpOrder = [\"xformOp:transform\"]\n\n"
         "        def BasisCurves \"Curves\" (\n            prepend apiSchemas = [\"MaterialBindingAPI\"]\n        )\n"
         "        {\n            uniform token basis = \"catmullRom\"\n"
         "            int[] curveVertexCounts = [4, 3]\n"
         "            float3[] extent = [(-0.1, -0.1, 0), (0.1, 0.1, 0.3)]\n"
         "            point3f[] points = [(0, 0, 0.1), (0, -0.01, 0.15), (0, -0.02, 0.2), (0, -0.03, 0.25), "
         "(0.05, 0, 0.1), (0.06, 0, 0.12), (0.07, 0, 0.14)]\n"
         "            uniform token type = \"" + type + "\"\n"
         "            float[] widths = [0.001, 0.001, 0.0008, 0.0005, 0.002, 0.0015, 0.001] (\n"
         "                interpolation = \"" + interpolation + "\"\n            )\n"
         "            uniform token wrap = \"pinned\"\n"
         "            rel material:binding = </root/_materials/Hair>\n        }\n    }\n\n"
         "    def Scope \"_materials\"\n    {\n        def Material \"Hair\"\n        {\n"
         "            token outputs:surface.connect = </root/_materials/Hair/Principled.outputs:surface>\n"
         "        }\n    }\n}\n\n";
}
}  // namespace

TEST(IoUsda, ReadsBlenderStyleHairCurves) {
  for (const char* type : {"cubic", "linear"})
    for (const char* interp : {"vertex", "varying"}) {
      perm::ReadInfo info;
      perm::HairAttributes a;
      const perm::Strands s = decode(text(blender_usda(type, interp)), HairFormat::Usda, "b.usda", {}, &info, &a);
      ASSERT_EQ(s.offsets, (std::vector<int32_t>{0, 4, 7})) << type << " " << interp;
      EXPECT_EQ(s.points[3 * 3 + 2], 0.25f);
      EXPECT_EQ(s.points[3 * 4 + 0], 0.05f);
      ASSERT_EQ(a.thickness.size(), 7u);
      EXPECT_EQ(a.thickness[3], 0.0005f);
      EXPECT_TRUE(info.meters_per_unit_authored);
      EXPECT_EQ(info.up_axis, "Z");
      EXPECT_TRUE(has(info.dialect, "'/root/Curves/Curves'")) << info.dialect;
      EXPECT_TRUE(has(info.dialect, "xformOp")) << info.dialect;
    }
}

TEST(IoUsda, UnitsAndUpAxisAreUndone) {
  // No metersPerUnit, no upAxis: USD's fallbacks are centimetres and +Y up.
  const std::string t = "#usda 1.0\ndef BasisCurves \"c\" {\n  uniform token type = \"linear\"\n"
                        "  int[] curveVertexCounts = [2]\n  point3f[] points = [(1, 2, 3), (4, 5, 6)]\n}\n";
  perm::ReadInfo info;
  perm::Strands s = decode(text(t), HairFormat::Usda, "c.usda", {}, &info);
  EXPECT_FALSE(info.meters_per_unit_authored);
  EXPECT_FALSE(info.up_axis_authored);
  EXPECT_EQ(info.up_axis, "Y");
  EXPECT_EQ(info.meters_per_unit, 0.01);
  EXPECT_EQ(s.points, (std::vector<float>{0.01f, -0.03f, 0.02f, 0.04f, -0.06f, 0.05f}));
  // Millimetres, Z up, with time samples (the earliest is taken) and a double-precision point type.
  const std::string m = "#usda 1.0\n(\n  metersPerUnit = 0.001\n  upAxis = \"Z\"\n)\n"
                        "def BasisCurves \"c\" {\n  uniform token type = \"linear\"\n"
                        "  int[] curveVertexCounts = [2]\n  point3d[] points.timeSamples = {\n"
                        "    10: [(9, 9, 9), (9, 9, 9)],\n    2: [(1000, 0, 0), (0, 2000, 0)],\n  }\n}\n";
  s = decode(text(m), HairFormat::Usda, "m.usda", {}, &info);
  EXPECT_EQ(s.points, (std::vector<float>{1, 0, 0, 0, 2, 0}));
  EXPECT_EQ(info.meters_per_unit, 0.001);
  // A cubic Bezier curve keeps its anchors (every third point).
  const std::string bz = "#usda 1.0\n(\n  metersPerUnit = 1\n  upAxis = \"Z\"\n)\n"
                         "def BasisCurves \"c\" {\n  uniform token type = \"cubic\"\n  uniform token basis = \"bezier\"\n"
                         "  int[] curveVertexCounts = [7]\n  point3f[] points = [(0,0,0),(1,1,1),(2,2,2),(3,0,0),"
                         "(4,4,4),(5,5,5),(6,0,0)]\n}\n";
  s = decode(text(bz), HairFormat::Usda);
  EXPECT_EQ(s.points, (std::vector<float>{0, 0, 0, 3, 0, 0, 6, 0, 0}));
}

TEST(IoUsda, WritesMetresZUpLinearCurvesWithWidths) {
  const perm::Strands s = ragged_two_plus(2);
  perm::HairAttributes a;
  for (size_t i = 0; i < s.num_points(); ++i) a.thickness.push_back(1e-4f * float(i + 1));
  perm::WriteOptions o;
  o.attributes = &a;
  o.comment = "a \"quoted\" comment";
  const auto b = encode(s, HairFormat::Usda, o);
  const std::string t(b.begin(), b.end());
  EXPECT_TRUE(has(t, "metersPerUnit = 1\n"));
  EXPECT_TRUE(has(t, "upAxis = \"Z\""));
  EXPECT_TRUE(has(t, "uniform token type = \"linear\""));
  EXPECT_TRUE(has(t, "interpolation = \"vertex\""));
  perm::HairAttributes back;
  EXPECT_TRUE(bit_equal(decode(b, HairFormat::Usda, "w.usda", {}, nullptr, &back), s));
  EXPECT_EQ(back.thickness, a.thickness);
  perm::Strands one = s;
  const float p[3] = {0, 0, 0};
  one.add_strand(p, 1);
  EXPECT_TRUE(has(error_of([&] { encode(one, HairFormat::Usda); }), "strand 5 has 1 points; a USD linear curve"));
}

TEST(IoUsda, BadFilesAreClearErrors) {
  auto err = [](const std::string& t) { return error_of([&] { decode(text(t), HairFormat::Usda, "x.usda"); }); };
  const std::string head = "#usda 1.0\ndef BasisCurves \"c\" {\n";
  EXPECT_TRUE(has(err(std::string("PXR-USDC") + std::string(80, '\0')), "only text USD is read"));
  EXPECT_TRUE(has(err("#sdf 1\n"), "bad magic"));
  EXPECT_TRUE(has(err(head + "int[] curveVertexCounts = [3]\npoint3f[] points = [(0,0,0), (1,1,1)]\n}\n"),
                  "curve 0 has 3 vertices"));
  EXPECT_TRUE(has(err(head + "int[] curveVertexCounts = [1, 1]\npoint3f[] points = [(0,0,0), (1,1,1)]\n}\n"),
                  "USD curves need 2 or more"));
  EXPECT_TRUE(has(err(head + "int[] curveVertexCounts = [2]\npoint3f[] points = [(0,0,0), (1,nan,1)]\n}\n"),
                  "line 4: points: expected a finite number, got 'nan'"));
  EXPECT_TRUE(has(err(head + "int[] curveVertexCounts = [2]\n"), "prim '/c' is not closed"));
  EXPECT_TRUE(has(err("#usda 1.0\n(\n upAxis = \"X\"\n)\n"), "upAxis 'X'"));
  EXPECT_TRUE(has(err(head + "point3f[] points = [(0,0,0) (1,1,1)]\n}\n"), "expected ',' or ']' in points"));
}

// ---- roots with bad normals -------------------------------------------------------------------------------------

TEST(IoRootsBadNormals, ZeroAndNanNormalsAreReportedNotRefused) {
  const std::string t = "4\n0 0 0\n0 0 2\n1 1 1\n0 0 0\n2 2 2\nnan 0 1\n3 3 3\n0 inf 0\n";
  std::vector<size_t> bad;
  perm::RootSet r = perm::parse_roots(t, "r.txt", &bad);
  ASSERT_EQ(r.size(), 4u);
  EXPECT_EQ(bad, (std::vector<size_t>{1, 2, 3}));
  EXPECT_EQ(r.normals[2], 1.0f);
  for (size_t i : bad)
    for (int k = 0; k < 3; ++k) EXPECT_EQ(r.normals[3 * i + k], 0.0f) << "root " << i;
  // Recomputed from a caller's surface (here: away from the origin).
  perm::fill_root_normals(r, bad, [](const float* p, float* n) {
    for (int k = 0; k < 3; ++k) n[k] = p[k];
  });
  EXPECT_FLOAT_EQ(r.normals[3], 1.0f / std::sqrt(3.0f));
  EXPECT_FLOAT_EQ(r.normals[3 * 3 + 2], 1.0f / std::sqrt(3.0f));
  EXPECT_EQ(perm::parse_roots(perm::format_roots(r), "back").normals, r.normals);
  // Positions must still be finite.
  EXPECT_TRUE(has(error_of([] { perm::parse_roots("1\n0 nan 0\n0 0 1\n", "r.txt"); }), "root 0 position y"));
}
