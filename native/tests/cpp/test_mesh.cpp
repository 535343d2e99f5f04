// OBJ mesh and PNG image I/O: round trips and hostile inputs.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>

#include "perm/image.h"
#include "perm/mesh.h"

namespace {

std::string tmp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() / ("perm_test_mesh_" + name)).string();
}

perm::Mesh quad_mesh() {
  perm::Mesh m;
  m.vertices = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0.125f};
  m.faces = {0, 1, 2, 0, 2, 3};
  m.uvs = {0, 0, 1, 0, 1, 1, 0, 1};
  m.face_uvs = {0, 1, 2, 0, 2, 3};
  return m;
}

}  // namespace

TEST(MeshObj, RoundTripIsBitExact) {
  perm::Mesh m = quad_mesh();
  m.vertices[0] = 0.1f;  // not exactly representable in decimal
  m.vertices[5] = -3.14159274f;
  const std::string path = tmp_path("rt.obj");
  perm::write_mesh_obj(path, m, "a comment\nover two lines");
  const perm::Mesh r = perm::read_mesh_obj(path);
  EXPECT_EQ(r.vertices, m.vertices);
  EXPECT_EQ(r.faces, m.faces);
  EXPECT_EQ(r.uvs, m.uvs);
  EXPECT_EQ(r.face_uvs, m.face_uvs);
  std::remove(path.c_str());
}

TEST(MeshObj, ParsesAllFaceFormsAndFanTriangulates) {
  const std::string text =
      "# comment\no thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 1.0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
      "vn 0 0 1\ns off\nusemtl x\nf 1/1/1 2/2/1 3/3/1 4/4/1\nf -4/-4 -2/-2 -1/-1\n";
  const perm::Mesh m = perm::parse_mesh_obj(text, "t.obj");
  ASSERT_EQ(m.num_faces(), 3u);
  EXPECT_EQ(m.faces, (std::vector<int32_t>{0, 1, 2, 0, 2, 3, 0, 2, 3}));
  EXPECT_EQ(m.face_uvs, m.faces);
  const perm::Mesh n = perm::parse_mesh_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n");
  EXPECT_EQ(n.faces, (std::vector<int32_t>{0, 1, 2}));
  EXPECT_TRUE(n.face_uvs.empty());
}

TEST(MeshObj, HostileInputsFailWithFileLineAndField) {
  const char* bad[] = {
      "v 0 0\n",                              // too few coordinates
      "v 0 0 nan\n",                          // not finite
      "v 0 0 1e99\n",                         // overflows float
      "v 0 0 x\n",                            // not a number
      "v 0 0 0\nf 1 2 3\n",                   // out of range
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", // zero index
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n",
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n",   // too few vertices
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\n",  // mixed forms
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n",
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1//9 2//9 3//9\n",   // normal index out of range
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1/1/1 2 3\n",
  };
  for (const char* text : bad) {
    try {
      perm::parse_mesh_obj(text, "hostile.obj");
      ADD_FAILURE() << "accepted: " << text;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find("hostile.obj"), std::string::npos) << e.what();
    }
  }
  try {
    perm::parse_mesh_obj("v 0 0 0\n\nv 1 0 0\nf 1 2 7\n", "f.obj");
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("f.obj:4: f vertex 3"), std::string::npos) << e.what();
  }
  EXPECT_THROW(perm::read_mesh_obj("/nonexistent/dir/x.obj"), std::runtime_error);
}

TEST(MeshObj, RandomBytesEitherParseToAValidMeshOrAreRefusedByName) {
  std::mt19937 rng(7);
  const std::string alphabet = "vtnf/-+0123456789.e \n#";
  size_t parsed = 0, refused = 0;
  for (int i = 0; i < 3000; ++i) {
    std::string s(size_t(rng() % 200), ' ');
    for (char& c : s) c = alphabet[rng() % alphabet.size()];
    try {
      const perm::Mesh m = perm::parse_mesh_obj(s, "random.obj");
      EXPECT_NO_THROW(m.validate()) << "the parser returned a mesh that does not validate: " << s;
      ++parsed;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find("random.obj"), std::string::npos) << "an error without the file name: "
                                                                           << e.what();
      ++refused;
    }
  }
  EXPECT_GT(refused, 0u) << "random text never refused: the parser checks nothing";
  EXPECT_GT(parsed, 0u) << "random text never parsed (empty and comment-only files are meshes without faces)";
}

TEST(Png, RoundTripAllChannelCounts) {
  for (int ch = 1; ch <= 4; ++ch) {
    perm::Image img;
    img.width = 7;
    img.height = 5;
    img.channels = ch;
    img.pixels.resize(size_t(7) * 5 * ch);
    for (size_t i = 0; i < img.pixels.size(); ++i) img.pixels[i] = uint8_t(i * 37 + ch);
    const std::string path = tmp_path("rt" + std::to_string(ch) + ".png");
    perm::write_png(path, img);
    const perm::Image r = perm::read_png(path);
    EXPECT_EQ(r.width, 7);
    EXPECT_EQ(r.height, 5);
    EXPECT_EQ(r.channels, ch);
    EXPECT_EQ(r.pixels, img.pixels) << "channels " << ch;
    std::remove(path.c_str());
  }
}

TEST(Png, HostileInputsFailWithName) {
  perm::Image img;
  img.width = 16;
  img.height = 16;
  img.channels = 3;
  img.pixels.assign(16 * 16 * 3, 200);
  const std::string path = tmp_path("t.png");
  perm::write_png(path, img);
  std::ifstream in(path, std::ios::binary);
  std::vector<uint8_t> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(perm::decode_png(bytes.data(), bytes.size(), "ok.png").pixels, img.pixels);
  // Truncations at every length, and byte flips, must throw (or decode), never crash.
  for (size_t n = 0; n < bytes.size(); ++n) {
    try {
      perm::decode_png(bytes.data(), n, "cut.png");
      ADD_FAILURE() << "truncated to " << n << " decoded";
    } catch (const std::runtime_error& e) {
      EXPECT_NE(std::string(e.what()).find("cut.png"), std::string::npos);
    }
  }
  std::mt19937 rng(3);
  for (int i = 0; i < 300; ++i) {
    std::vector<uint8_t> b = bytes;
    b[8 + rng() % (b.size() - 8)] ^= uint8_t(1 + rng() % 255);
    try {
      perm::decode_png(b.data(), b.size(), "flip.png");
    } catch (const std::runtime_error&) {
    }
  }
  const uint8_t junk[16] = {1, 2, 3};
  EXPECT_THROW(perm::decode_png(junk, sizeof junk, "junk.png"), std::runtime_error);
  perm::Image bad = img;
  bad.pixels.pop_back();
  EXPECT_THROW(perm::write_png(path, bad), std::invalid_argument);
  bad = img;
  bad.channels = 5;
  EXPECT_THROW(perm::write_png(path, bad), std::invalid_argument);
  std::remove(path.c_str());
}
