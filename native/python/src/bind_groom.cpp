// Bindings for perm/groom.h (the procedural groom engine) and perm/texture.h (geometry textures).
// Styles cross as JSON text (the package's perm.groom module turns them into dicts).
#include <memory>

#include "bindings.h"
#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/scalp.h"
#include "perm/texture.h"

namespace perm::py {
namespace {

// A groom environment that keeps its head alive (the signed-distance lookup points into it) and caches
// texel roots per texture resolution.
struct GroomEnv {
  std::shared_ptr<Head> head;  // null for the analytic sphere
  groom::Environment env;
  std::map<int, std::shared_ptr<TexelRoots>> texels;
  const TexelRoots& texel_roots_at(int resolution) {
    if (!head) throw std::invalid_argument("textures need a head environment (GroomEnvironment(head))");
    auto& t = texels[resolution];
    if (!t) t = std::make_shared<TexelRoots>(texel_roots(*head, resolution));
    return *t;
  }
};

RootSet roots_from_numpy(pyb::handle positions, pyb::handle normals) {
  auto p = as_float_array(positions, "roots", 3);
  RootSet r;
  r.positions.assign(p.data(), p.data() + p.size());
  if (!normals.is_none()) {
    auto n = as_float_array(normals, "normals", 3);
    if (n.shape(0) != p.shape(0)) throw pyb::value_error("normals: expected as many rows as roots");
    r.normals.assign(n.data(), n.data() + n.size());
  }
  return r;
}

}  // namespace

void bind_groom(pyb::module_& m) {
  m.def("groom_families", [] {
    std::vector<std::string> names;
    for (int i = 0; i < int(groom::Family::count); ++i) names.push_back(groom::family_name(groom::Family(i)));
    return names;
  }, PERM_DOC(groom, families));
  m.def(
      "groom_sample_style",
      [](uint64_t seed, const std::string& family) {
        return groom::to_json(family.empty() ? groom::sample_style(seed)
                                             : groom::sample_style(seed, groom::family_from_name(family)));
      },
      pyb::arg("seed"), pyb::arg("family") = "", PERM_DOC(groom, sample_style));
  m.def("groom_validate_style", [](const std::string& j) { return groom::to_json(groom::style_from_json(j)); },
        pyb::arg("style_json"), PERM_DOC(groom, validate_style));
  m.def("groom_with_other_curls",
        [](const std::string& j, uint64_t seed) { return groom::to_json(groom::with_other_curls(groom::style_from_json(j), seed)); },
        pyb::arg("style_json"), pyb::arg("seed"), PERM_DOC(groom, with_other_curls));
  m.def("groom_with_curl_type",
        [](const std::string& j, int curl_type, uint64_t seed) {
          groom::Style s = groom::style_from_json(j);
          s.local = groom::sample_local(seed, curl_type);
          return groom::to_json(s);
        },
        pyb::arg("style_json"), pyb::arg("curl_type"), pyb::arg("seed") = 0,
        PERM_DOC(groom, with_curl_type));
  m.def("groom_with_other_haircut",
        [](const std::string& j, uint64_t seed) { return groom::to_json(groom::with_other_haircut(groom::style_from_json(j), seed)); },
        pyb::arg("style_json"), pyb::arg("seed"), PERM_DOC(groom, with_other_haircut));

  pyb::class_<GroomEnv, std::shared_ptr<GroomEnv>>(m, "GroomEnvironment", PERM_DOC(groom, Environment))
      .def(pyb::init([](std::shared_ptr<Head> head) {
             if (!head) throw pyb::value_error("GroomEnvironment: head is None");
             auto e = std::make_shared<GroomEnv>();
             e->head = head;
             pyb::gil_scoped_release rel;
             e->env = groom::head_environment(*head);
             return e;
           }),
           pyb::arg("head"))
      .def_static("sphere", [](float radius) {
            auto e = std::make_shared<GroomEnv>();
            e->env = groom::sphere_environment(radius);
            return e;
          }, pyb::arg("radius") = 0.09f)
      .def_property_readonly("centre", [](const GroomEnv& e) {
        return std::vector<float>(e.env.centre, e.env.centre + 3);
      })
      .def_property_readonly("radius", [](const GroomEnv& e) { return e.env.radius; })
      .def(
          "grow",
          [](GroomEnv& e, const std::string& style_json, pyb::handle roots, pyb::handle normals, int points) {
            const groom::Style style = groom::style_from_json(style_json);
            const RootSet r = roots_from_numpy(roots, normals);
            std::vector<uint8_t> hair;
            Strands s;
            {
              pyb::gil_scoped_release rel;
              groom::GrowOptions opt;
              opt.points = points;
              s = groom::grow(style, e.env, r, opt, &hair);
            }
            const auto n = pyb::ssize_t(hair.size());
            return std::make_pair(std::move(s), to_numpy(std::move(hair), {n}));
          },
          pyb::arg("style_json"), pyb::arg("roots"), pyb::arg("normals") = pyb::none(), pyb::arg("points") = 100,
          PERM_DOC(Environment, grow))
      .def(
          "texture",
          [](GroomEnv& e, const std::string& style_json, const StrandCodec& codec, int resolution) {
            const groom::Style style = groom::style_from_json(style_json);
            GeometryTexture t;
            {
              pyb::gil_scoped_release rel;
              t = groom::groom_texture(style, e.env, e.texel_roots_at(resolution), codec);
            }
            const pyb::ssize_t C = t.channels, H = t.height, W = t.width;
            return std::make_pair(to_numpy(std::move(t.coeffs), {C, H, W}), to_numpy(std::move(t.mask), {H, W}));
          },
          pyb::arg("style_json"), pyb::arg("codec"), pyb::arg("resolution") = 256,
          PERM_DOC(Environment, texture))
      .def(
          "stats",
          [](GroomEnv& e, const Strands& s, pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast> hair) {
            std::vector<uint8_t> h(hair.data(), hair.data() + hair.size());
            const groom::GroomStats st = groom::groom_stats(s, h, e.env);
            pyb::dict d;
            d["length_mean"] = st.length_mean, d["length_std"] = st.length_std;
            d["curvature_mean"] = st.curvature_mean, d["curvature_std"] = st.curvature_std;
            d["penetration_rate"] = st.penetration_rate, d["bald_fraction"] = st.bald_fraction;
            return d;
          },
          pyb::arg("strands"), pyb::arg("has_hair"),
          PERM_DOC(Environment, stats))
      .def(
          "signed_distance",
          [](GroomEnv& e, pyb::handle pts) {
            auto p = as_float_array(pts, "points", 3);
            std::vector<float> out(size_t(p.shape(0)));
            for (size_t i = 0; i < out.size(); ++i) out[i] = e.env.sdf(p.data() + 3 * i, nullptr);
            return to_numpy(std::move(out), {p.shape(0)});
          },
          pyb::arg("points"), PERM_DOC(Environment, signed_distance));

  m.def("body_proxy_mesh", [] {
    const Mesh mesh = groom::body_proxy_mesh(groom::BodyProxy{});
    auto v = mesh.vertices;
    auto f = mesh.faces;
    const auto nv = pyb::ssize_t(mesh.num_vertices()), nf = pyb::ssize_t(mesh.num_faces());
    return std::make_pair(to_numpy(std::move(v), {nv, 3}), to_numpy(std::move(f), {nf, 3}));
  }, PERM_DOC(groom, body_proxy_mesh));

  m.def("write_texture", [](const std::string& path, pyb::handle coeffs, pyb::handle mask) {
    auto c = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(coeffs);
    auto k = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(mask);
    if (!c || c.ndim() != 3) throw pyb::value_error("coeffs: expected (C, H, W)");
    if (!k || k.ndim() != 2 || k.shape(0) != c.shape(1) || k.shape(1) != c.shape(2))
      throw pyb::value_error("mask: expected (H, W) matching coeffs");
    GeometryTexture t;
    t.channels = int(c.shape(0)), t.height = int(c.shape(1)), t.width = int(c.shape(2));
    t.coeffs.assign(c.data(), c.data() + c.size());
    t.mask.assign(k.data(), k.data() + k.size());
    write_texture(path, t);
  }, pyb::arg("path"), pyb::arg("coeffs"), pyb::arg("mask"), PERM_DOC(perm, write_texture));
  m.def("read_texture", [](const std::string& path) {
    std::map<std::string, std::string> meta;
    GeometryTexture t = read_texture(path, &meta);
    const pyb::ssize_t C = t.channels, H = t.height, W = t.width;
    return pyb::make_tuple(to_numpy(std::move(t.coeffs), {C, H, W}), to_numpy(std::move(t.mask), {H, W}), meta);
  }, pyb::arg("path"), PERM_DOC(perm, read_texture));
}

}  // namespace perm::py
