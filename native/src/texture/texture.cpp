#include "perm/texture.h"

#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "perm/safetensors.h"
#include "perm/scalp.h"

namespace perm {

size_t TexelRoots::num_valid() const {
  size_t n = 0;
  for (uint8_t v : valid) n += v;
  return n;
}

TexelRoots texel_roots(const Head& head, int resolution) {
  if (resolution < 2 || resolution > 4096)
    throw std::invalid_argument("texel_roots: resolution must be in [2, 4096], got " + std::to_string(resolution));
  const size_t n = size_t(resolution) * size_t(resolution);
  std::vector<float> uv_hat(2 * n), uv(2 * n);
  for (int row = 0; row < resolution; ++row)
    for (int col = 0; col < resolution; ++col) {
      const size_t i = size_t(row) * resolution + col;
      uv_hat[2 * i] = texel_to_uv(col, resolution);
      uv_hat[2 * i + 1] = texel_to_uv(row, resolution);
    }
  unrescale_uv(uv_hat.data(), n, head.scalp_bounds(), uv.data());
  TexelRoots t;
  t.resolution = resolution;
  t.roots.positions.resize(3 * n);
  t.roots.normals.assign(3 * n, std::numeric_limits<float>::quiet_NaN());
  t.valid.assign(n, 0);
  std::vector<uint8_t> hit(n);
  std::vector<int32_t> face(n);
  head.uv_to_points(uv.data(), n, t.roots.positions.data(), hit.data(), face.data());
  const Mesh& m = head.mesh();
  const auto& vn = head.vertex_normals();
  for (size_t i = 0; i < n; ++i) {
    if (!hit[i] || !head.is_scalp_face(face[i])) continue;
    t.valid[i] = 1;
    // Face normal-weighted average of the hit face's vertex normals (good enough for a growth direction).
    float nn[3] = {0, 0, 0};
    for (int c = 0; c < 3; ++c) {
      const int32_t v = m.faces[3 * size_t(face[i]) + c];
      for (int d = 0; d < 3; ++d) nn[d] += vn[3 * size_t(v) + d];
    }
    const float l = std::sqrt(nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]);
    for (int d = 0; d < 3; ++d) t.roots.normals[3 * i + d] = l > 0 ? nn[d] / l : 0.0f;
  }
  return t;
}

void write_texture(const std::string& path, const GeometryTexture& t, const std::map<std::string, std::string>& metadata) {
  const size_t hw = size_t(t.height) * size_t(t.width);
  if (t.channels <= 0 || t.height <= 0 || t.width <= 0 || t.coeffs.size() != size_t(t.channels) * hw ||
      t.mask.size() != hw)
    throw std::invalid_argument("write_texture " + path + ": texture sizes are inconsistent");
  TensorFile f;
  f.tensors["texture"] = Tensor::from(t.coeffs, {t.channels, t.height, t.width});
  f.tensors["mask"] = Tensor::from(t.mask, {1, t.height, t.width});
  f.metadata = metadata;
  f.metadata["format"] = "perm-texture";
  f.metadata["version"] = "1";
  write_safetensors(path, f);
}

GeometryTexture read_texture(const std::string& path, std::map<std::string, std::string>* metadata) {
  const TensorFile f = read_safetensors(path);
  auto fmt = f.metadata.find("format");
  if (fmt == f.metadata.end() || fmt->second != "perm-texture")
    throw std::invalid_argument(path + ": not a Perm geometry texture (metadata 'format' must be 'perm-texture')");
  const Tensor& tex = f.at("texture");
  if (tex.dtype != DType::F32 || tex.shape.size() != 3)
    throw std::invalid_argument(path + ": tensor 'texture' must be F32 [C, H, W]");
  GeometryTexture t;
  t.channels = int(tex.shape[0]), t.height = int(tex.shape[1]), t.width = int(tex.shape[2]);
  f.expect("mask", DType::U8, {1, tex.shape[1], tex.shape[2]});
  t.coeffs = tex.as<float>("texture");
  t.mask = f.at("mask").as<uint8_t>("mask");
  for (uint8_t m : t.mask)
    if (m > 1) throw std::invalid_argument(path + ": tensor 'mask' must hold only 0 and 1");
  if (metadata) *metadata = f.metadata;
  return t;
}

std::vector<int32_t> nearest_texels(const Head& head, const float* roots, size_t n, int resolution) {
  return nearest_texels(head.centroid(), head.scalp_bounds(), roots, n, resolution);
}

std::vector<int32_t> nearest_texels(const float* centroid, const ScalpBounds& bounds, const float* roots, size_t n,
                                    int resolution) {
  if (resolution < 2) throw std::invalid_argument("nearest_texels: resolution must be >= 2");
  std::vector<float> uvw(3 * n), uv(2 * n), uv_hat(2 * n);
  cartesian_to_spherical(roots, n, centroid, uvw.data());
  for (size_t i = 0; i < n; ++i) uv[2 * i] = uvw[3 * i], uv[2 * i + 1] = uvw[3 * i + 1];
  rescale_uv(uv.data(), n, bounds, uv_hat.data());
  std::vector<int32_t> out(n);
  for (size_t i = 0; i < n; ++i)
    out[i] = uv_to_texel(uv_hat[2 * i + 1], resolution) * resolution + uv_to_texel(uv_hat[2 * i], resolution);
  return out;
}

}  // namespace perm
