// The groom engine on our head: its environment and geometry textures made directly from a style.
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/scalp.h"

namespace perm::groom {

Environment head_environment(const Head& head) {
  Environment env;
  const SdfGrid* grid = &head.sdf_grid();
  const float* c = head.centroid();
  // Pivot of the comb field and the length map: the centroid of the spherical map (at ear height, so
  // "elevation" separates the top of the head from the sides and nape); radius = mean scalp distance.
  const Mesh& m = head.mesh();
  double sum = 0;
  size_t count = 0;
  for (size_t f = 0; f < head.num_scalp_faces(); ++f)
    for (int k = 0; k < 3; ++k) {
      const float* v = &m.vertices[3 * size_t(m.faces[3 * f + k])];
      sum += std::sqrt(double(v[0] - c[0]) * (v[0] - c[0]) + double(v[1] - c[1]) * (v[1] - c[1]) +
                       double(v[2] - c[2]) * (v[2] - c[2]));
      ++count;
    }
  env.centre[0] = c[0], env.centre[1] = c[1], env.centre[2] = c[2];
  env.radius = count ? float(sum / double(count)) : 0.09f;
  const BodyProxy body = env.body;
  env.sdf = [grid, body](const float* p, float* grad) {
    float gh[3], gb[3];
    const float dh = grid->sample(p, gh);
    const float db = body_proxy_sdf(body, p, gb);
    const float* g = dh <= db ? gh : gb;
    const float l = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    if (grad) {
      for (int d = 0; d < 3; ++d) grad[d] = l > 0 ? g[d] / l : (d == 2 ? 1.0f : 0.0f);
    }
    return std::fmin(dh, db);
  };
  return env;
}

GeometryTexture groom_texture(const Style& style, const Environment& env, const TexelRoots& texels,
                              const StrandCodec& codec) {
  if (codec.num_coeffs() == 0) throw std::invalid_argument("groom_texture: the codec is empty");
  const int R = texels.resolution;
  const size_t n = size_t(R) * size_t(R);
  if (texels.valid.size() != n || texels.roots.size() != n)
    throw std::invalid_argument("groom_texture: texel roots do not match their resolution");
  std::vector<size_t> index;  // valid texels
  for (size_t i = 0; i < n; ++i)
    if (texels.valid[i]) index.push_back(i);
  const int K = codec.num_coeffs();
  GeometryTexture t;
  t.channels = K, t.height = R, t.width = R;
  t.coeffs.resize(size_t(K) * n);
  t.mask.assign(n, 0);
  const Eigen::VectorXf& zero_code = codec.encode_offset();  // the code of an all-zero strand
  for (int k = 0; k < K; ++k)
    for (size_t i = 0; i < n; ++i) t.coeffs[size_t(k) * n + i] = zero_code[k];
  // Grow and encode in chunks: a few MB of strands at a time stay in the allocator's reused heap (a single
  // 50 MB buffer would be fresh pages, whose first touch costs more than growing them on these machines).
  GrowOptions opt;
  opt.points = kStrandSamples;
  constexpr size_t kChunk = 4096;
  RootSet roots;
  std::vector<uint8_t> has_hair;
  for (size_t begin = 0; begin < index.size(); begin += kChunk) {
    const size_t end = std::min(index.size(), begin + kChunk);
    roots.positions.clear();
    roots.normals.clear();
    for (size_t j = begin; j < end; ++j) {
      const size_t i = index[j];
      roots.positions.insert(roots.positions.end(), &texels.roots.positions[3 * i], &texels.roots.positions[3 * i] + 3);
      roots.normals.insert(roots.normals.end(), &texels.roots.normals[3 * i], &texels.roots.normals[3 * i] + 3);
    }
    const Strands strands = grow(style, env, roots, opt, &has_hair);
    const RowMatrixXf code = codec.encode(strands);  // #chunk by K
    for (size_t j = begin; j < end; ++j) {
      if (!has_hair[j - begin]) continue;
      const size_t i = index[j];
      t.mask[i] = 1;
      for (int k = 0; k < K; ++k) t.coeffs[size_t(k) * n + i] = code(Eigen::Index(j - begin), k);
    }
  }
  return t;
}

}  // namespace perm::groom
