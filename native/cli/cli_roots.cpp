// Root files with bad normals (cli_roots.h).
#include "cli_roots.h"

#include <cmath>
#include <cstdio>
#include <vector>

#include "perm/bvh.h"
#include "perm/io.h"
#include "perm/register.h"

namespace perm::cli {

Mesh head_dir_mesh(const std::string& dir) {
  return read_mesh_obj(dir + (UserHead::is_user_head_dir(dir) ? "/mesh.obj" : "/head.obj"));
}

RootSet read_roots_reporting(const std::string& path, const Mesh* head, size_t* bad_count) {
  std::vector<size_t> bad;
  RootSet r = read_roots(path, &bad);
  if (bad_count) *bad_count = bad.size();
  for (size_t i : bad)
    // Line numbers as the format lays them out: N on line 1, root i's normal on line 2i + 3.
    std::fprintf(stderr, "warning: %s: root %zu (line %zu): normal is zero or not finite; %s\n", path.c_str(), i,
                 2 * i + 3, head ? "taken from the head's closest face" : "left (0, 0, 0) (--head DIR recomputes it)");
  if (!head || bad.empty()) return r;
  const MeshBVH bvh(*head);
  fill_root_normals(r, bad, [&](const float* p, float* n) {
    const ClosestPoint c = bvh.closest_point(p);
    if (c.face < 0) return;
    const float* v[3];
    for (int k = 0; k < 3; ++k) v[k] = head->vertices.data() + 3 * size_t(head->faces[3 * size_t(c.face) + k]);
    const float e1[3] = {v[1][0] - v[0][0], v[1][1] - v[0][1], v[1][2] - v[0][2]};
    const float e2[3] = {v[2][0] - v[0][0], v[2][1] - v[0][1], v[2][2] - v[0][2]};
    n[0] = e1[1] * e2[2] - e1[2] * e2[1];
    n[1] = e1[2] * e2[0] - e1[0] * e2[2];
    n[2] = e1[0] * e2[1] - e1[1] * e2[0];
  });
  return r;
}

}  // namespace perm::cli
