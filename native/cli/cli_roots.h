// Root files with bad normals: a warning per root, and normals from a head's surface where one is given.
#pragma once

#include <string>

#include "perm/mesh.h"
#include "perm/roots.h"

namespace perm::cli {

// The surface mesh of a head directory: ours (head.obj) or a user head (mesh.obj, `perm head fit`).
Mesh head_dir_mesh(const std::string& dir);

// read_roots(path), printing one warning per root whose normal is zero or not finite (to stderr). With `head`
// (non-null), those normals become the normal of the head's face closest to the root (faces counter-clockwise
// seen from outside); without, they stay (0, 0, 0). `bad` (optional) receives the count of such roots.
RootSet read_roots_reporting(const std::string& path, const Mesh* head, size_t* bad = nullptr);

}  // namespace perm::cli
