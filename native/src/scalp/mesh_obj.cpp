// Wavefront OBJ triangle meshes (perm/mesh.h): a strict, bounded parser and a plain writer.
//
// Accepted statements: `v x y z [w|r g b]`, `vt u [v [w]]`, `vn` (ignored), `f` with `i`, `i/t`, `i//n`,
// `i/t/n` vertex forms, 1-based or negative (relative) indices; polygons are fan-triangulated. Grouping,
// material, smoothing and other statements are skipped. Every error names the file, the line and the field.
#include <charconv>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <limits>
#include <sstream>
#include <stdexcept>
#include <string_view>

#include "perm/file.h"
#include "perm/mesh.h"

namespace perm {

void Mesh::validate(const std::string& what) const {
  if (vertices.size() % 3 != 0)
    throw std::invalid_argument(what + ": vertices has " + std::to_string(vertices.size()) +
                                " floats, expected a multiple of 3");
  if (faces.size() % 3 != 0)
    throw std::invalid_argument(what + ": faces has " + std::to_string(faces.size()) +
                                " indices, expected a multiple of 3");
  if (uvs.size() % 2 != 0)
    throw std::invalid_argument(what + ": uvs has " + std::to_string(uvs.size()) +
                                " floats, expected a multiple of 2");
  if (!face_uvs.empty() && face_uvs.size() != faces.size())
    throw std::invalid_argument(what + ": face_uvs has " + std::to_string(face_uvs.size()) +
                                " indices, expected 0 or " + std::to_string(faces.size()));
  const size_t nv = num_vertices(), nt = uvs.size() / 2;
  for (size_t i = 0; i < faces.size(); ++i)
    if (faces[i] < 0 || size_t(faces[i]) >= nv)
      throw std::invalid_argument(what + ": face " + std::to_string(i / 3) + " vertex index " +
                                  std::to_string(faces[i]) + " out of range [0, " + std::to_string(nv) + ")");
  for (size_t i = 0; i < face_uvs.size(); ++i)
    if (face_uvs[i] < 0 || size_t(face_uvs[i]) >= nt)
      throw std::invalid_argument(what + ": face " + std::to_string(i / 3) + " uv index " +
                                  std::to_string(face_uvs[i]) + " out of range [0, " + std::to_string(nt) + ")");
  for (size_t i = 0; i < vertices.size(); ++i)
    if (!std::isfinite(vertices[i]))
      throw std::invalid_argument(what + ": vertex " + std::to_string(i / 3) + " is not finite");
}

namespace {

struct LineError {
  const std::string& name;
  size_t line;
  [[noreturn]] void operator()(const std::string& field, const std::string& msg) const {
    throw std::invalid_argument(name + ":" + std::to_string(line) + ": " + field + ": " + msg);
  }
};

bool is_space(char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\f' || c == '\v'; }

// Splits a line into whitespace-separated tokens (views into the line).
void tokenize(std::string_view line, std::vector<std::string_view>& out) {
  out.clear();
  size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && is_space(line[i])) ++i;
    size_t j = i;
    while (j < line.size() && !is_space(line[j])) ++j;
    if (j > i) out.push_back(line.substr(i, j - i));
    i = j;
  }
}

float parse_float(std::string_view tok, const LineError& err, const std::string& field) {
  float value = 0;
  const char* first = tok.data();
  if (!tok.empty() && tok[0] == '+') ++first;  // from_chars rejects a leading '+'
  auto [ptr, ec] = std::from_chars(first, tok.data() + tok.size(), value);
  if (ec != std::errc() || ptr != tok.data() + tok.size())
    err(field, "expected a number, got '" + std::string(tok.substr(0, 40)) + "'");
  if (!std::isfinite(value)) err(field, "expected a finite number, got '" + std::string(tok.substr(0, 40)) + "'");
  return value;
}

// Resolves a 1-based or negative OBJ index against `count` elements defined so far (0-based result).
int32_t resolve_index(std::string_view tok, size_t count, const LineError& err, const std::string& field) {
  long long idx = 0;
  auto [ptr, ec] = std::from_chars(tok.data(), tok.data() + tok.size(), idx);
  if (ec != std::errc() || ptr != tok.data() + tok.size())
    err(field, "expected an integer index, got '" + std::string(tok.substr(0, 40)) + "'");
  long long resolved = idx > 0 ? idx - 1 : static_cast<long long>(count) + idx;
  if (idx == 0 || resolved < 0 || resolved >= static_cast<long long>(count))
    err(field, "index " + std::to_string(idx) + " out of range (" + std::to_string(count) + " defined)");
  return static_cast<int32_t>(resolved);
}

}  // namespace

Mesh parse_mesh_obj(const std::string& text, const std::string& name) {
  Mesh mesh;
  size_t num_normals = 0;
  int uv_mode = -1;  // -1 unknown, 0 faces have no uvs, 1 faces have uvs
  std::vector<std::string_view> toks;
  std::vector<int32_t> poly_v, poly_t;
  size_t pos = 0, line_no = 0;
  const std::string_view all(text);
  while (pos < all.size()) {
    size_t end = all.find('\n', pos);
    if (end == std::string_view::npos) end = all.size();
    std::string_view line = all.substr(pos, end - pos);
    pos = end + 1;
    ++line_no;
    const size_t hash = line.find('#');
    if (hash != std::string_view::npos) line = line.substr(0, hash);
    tokenize(line, toks);
    if (toks.empty()) continue;
    const LineError err{name, line_no};
    const std::string_view kw = toks[0];
    if (kw == "v") {
      if (toks.size() < 4 || toks.size() > 7) err("v", "expected 3 coordinates (optionally w or r g b)");
      if (mesh.vertices.size() / 3 >= size_t(std::numeric_limits<int32_t>::max())) err("v", "too many vertices");
      for (int k = 1; k <= 3; ++k) mesh.vertices.push_back(parse_float(toks[k], err, "v"));
      for (size_t k = 4; k < toks.size(); ++k) parse_float(toks[k], err, "v");
    } else if (kw == "vt") {
      if (toks.size() < 2 || toks.size() > 4) err("vt", "expected 1 to 3 texture coordinates");
      mesh.uvs.push_back(parse_float(toks[1], err, "vt"));
      mesh.uvs.push_back(toks.size() > 2 ? parse_float(toks[2], err, "vt") : 0.0f);
      if (toks.size() > 3) parse_float(toks[3], err, "vt");
    } else if (kw == "vn") {
      if (toks.size() != 4) err("vn", "expected 3 coordinates");
      for (int k = 1; k <= 3; ++k) parse_float(toks[k], err, "vn");
      ++num_normals;
    } else if (kw == "f") {
      if (toks.size() < 4) err("f", "expected at least 3 vertices, got " + std::to_string(toks.size() - 1));
      poly_v.clear();
      poly_t.clear();
      int face_uv = -1;
      for (size_t k = 1; k < toks.size(); ++k) {
        const std::string_view t = toks[k];
        const size_t s1 = t.find('/');
        const std::string_view vi = t.substr(0, s1);
        std::string_view ti, ni;
        if (s1 != std::string_view::npos) {
          const size_t s2 = t.find('/', s1 + 1);
          ti = t.substr(s1 + 1, s2 == std::string_view::npos ? std::string_view::npos : s2 - s1 - 1);
          if (s2 != std::string_view::npos) {
            ni = t.substr(s2 + 1);
            if (ni.find('/') != std::string_view::npos) err("f", "too many '/' in '" + std::string(t.substr(0, 40)) + "'");
            if (ni.empty()) err("f", "empty normal index in '" + std::string(t.substr(0, 40)) + "'");
          }
        }
        poly_v.push_back(resolve_index(vi, mesh.vertices.size() / 3, err, "f vertex " + std::to_string(k)));
        const int has_t = ti.empty() ? 0 : 1;
        if (face_uv < 0) face_uv = has_t;
        if (face_uv != has_t) err("f", "vertices mix forms with and without texture coordinates");
        if (has_t) poly_t.push_back(resolve_index(ti, mesh.uvs.size() / 2, err, "f uv " + std::to_string(k)));
        if (!ni.empty()) resolve_index(ni, num_normals, err, "f normal " + std::to_string(k));
      }
      if (uv_mode < 0) uv_mode = face_uv;
      if (uv_mode != face_uv) err("f", "some faces have texture coordinates and others do not");
      for (size_t k = 1; k + 1 < poly_v.size(); ++k) {
        mesh.faces.insert(mesh.faces.end(), {poly_v[0], poly_v[k], poly_v[k + 1]});
        if (face_uv) mesh.face_uvs.insert(mesh.face_uvs.end(), {poly_t[0], poly_t[k], poly_t[k + 1]});
      }
    }
    // Anything else (o, g, s, usemtl, mtllib, l, p, ...) carries nothing a triangle mesh needs.
  }
  mesh.validate(name);
  return mesh;
}

Mesh read_mesh_obj(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot open OBJ file for reading");
  std::ostringstream ss;
  ss << in.rdbuf();
  if (in.bad()) throw std::runtime_error(path + ": read error");
  return parse_mesh_obj(ss.str(), path);
}

void write_mesh_obj(const std::string& path, const Mesh& mesh, const std::string& comment) {
  mesh.validate(path);
  AtomicFile f(path);
  std::string buf;
  buf.reserve(1 << 20);
  char line[128];
  auto flush = [&](bool force) {
    if (force || buf.size() > (1u << 20)) {
      f.write(buf);
      buf.clear();
    }
  };
  if (!comment.empty()) {
    std::istringstream cs(comment);
    std::string c;
    while (std::getline(cs, c)) buf += "# " + c + "\n";
  }
  // %.9g round-trips float32 exactly, so a written mesh reads back bit-identical.
  for (size_t i = 0; i < mesh.num_vertices(); ++i) {
    std::snprintf(line, sizeof line, "v %.9g %.9g %.9g\n", mesh.vertices[3 * i], mesh.vertices[3 * i + 1],
                  mesh.vertices[3 * i + 2]);
    buf += line;
    flush(false);
  }
  for (size_t i = 0; i < mesh.uvs.size() / 2; ++i) {
    std::snprintf(line, sizeof line, "vt %.9g %.9g\n", mesh.uvs[2 * i], mesh.uvs[2 * i + 1]);
    buf += line;
    flush(false);
  }
  const bool with_uv = !mesh.face_uvs.empty();
  for (size_t i = 0; i < mesh.num_faces(); ++i) {
    const int32_t* v = &mesh.faces[3 * i];
    if (with_uv) {
      const int32_t* t = &mesh.face_uvs[3 * i];
      std::snprintf(line, sizeof line, "f %d/%d %d/%d %d/%d\n", v[0] + 1, t[0] + 1, v[1] + 1, t[1] + 1, v[2] + 1,
                    t[2] + 1);
    } else {
      std::snprintf(line, sizeof line, "f %d %d %d\n", v[0] + 1, v[1] + 1, v[2] + 1);
    }
    buf += line;
    flush(false);
  }
  flush(true);
  f.commit();
}

}  // namespace perm
