// Triangle meshes and their OBJ files (the head, the scalp).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace perm {

struct Mesh {
  std::vector<float> vertices;    // #V*3 positions
  std::vector<int32_t> faces;     // #F*3 vertex indices (0-based), counter-clockwise seen from outside
  std::vector<float> uvs;         // #T*2 texture coordinates (may be empty)
  std::vector<int32_t> face_uvs;  // #F*3 indices into uvs, or empty when the mesh has no uvs

  size_t num_vertices() const { return vertices.size() / 3; }
  size_t num_faces() const { return faces.size() / 3; }
  // Throws std::invalid_argument naming the first inconsistency (index out of range, sizes).
  void validate(const std::string& what = "mesh") const;
};

// Wavefront OBJ: `v`, `vt`, `f` (triangles; polygons are fan-triangulated; negative indices allowed).
// Errors name the file, the line number and the field.
Mesh read_mesh_obj(const std::string& path);
Mesh parse_mesh_obj(const std::string& text, const std::string& name = "<memory>");
void write_mesh_obj(const std::string& path, const Mesh& mesh, const std::string& comment = "");

}  // namespace perm
