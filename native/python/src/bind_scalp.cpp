// Python bindings of the scalp area: Head (mesh, scalp map, ray casting, signed distance, roots, mask)
// and the free spherical-map functions. Arrays: float32, C-contiguous; metres in our frame.
#include <memory>

#include "bindings.h"
#include "perm/scalp.h"

namespace perm::py {
namespace {

using FArr = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>;

FArr centroid_arg(pyb::handle c) {
  FArr a = as_float_array(c, "centroid");
  if (a.size() != 3) throw pyb::value_error("centroid: expected 3 numbers");
  return a;
}

pyb::array_t<float> copy_floats(const std::vector<float>& v, std::vector<pyb::ssize_t> shape) {
  return to_numpy(std::vector<float>(v), std::move(shape));
}

}  // namespace

pyb::object closest_points(const MeshBVH& bvh, pyb::handle points) {
  FArr p = as_float_array(points, "points", 3);
  const size_t n = size_t(p.shape(0));
  std::vector<float> q(n * 3), dist(n);
  std::vector<int32_t> face(n);
  {
    pyb::gil_scoped_release rel;
#pragma omp parallel for schedule(dynamic, 256)
    for (long long i = 0; i < (long long)n; ++i) {
      const ClosestPoint c = bvh.closest_point(p.data() + 3 * i);
      for (int k = 0; k < 3; ++k) q[3 * i + k] = c.point[k];
      dist[i] = c.distance;
      face[i] = c.face;
    }
  }
  return named("ClosestPoints", "points distances faces", to_numpy(std::move(q), {pyb::ssize_t(n), 3}),
               to_numpy(std::move(dist), {pyb::ssize_t(n)}), to_numpy(std::move(face), {pyb::ssize_t(n)}));
}

void bind_scalp(pyb::module_& m) {
  m.def("cartesian_to_spherical",
        [](pyb::handle points, pyb::handle centroid) {
          FArr p = as_float_array(points, "points", 3);
          FArr c = centroid_arg(centroid);
          const size_t n = size_t(p.shape(0));
          std::vector<float> out(n * 3);
          {
            pyb::gil_scoped_release rel;
            cartesian_to_spherical(p.data(), n, c.data(), out.data());
          }
          return to_numpy(std::move(out), {pyb::ssize_t(n), 3});
        },
        pyb::arg("points"), pyb::arg("centroid"),
        PERM_DOC(perm, cartesian_to_spherical));
  m.def("spherical_to_cartesian",
        [](pyb::handle uvw, pyb::handle centroid) {
          FArr a = as_float_array(uvw, "uvw", 3);
          FArr c = centroid_arg(centroid);
          const size_t n = size_t(a.shape(0));
          std::vector<float> out(n * 3);
          {
            pyb::gil_scoped_release rel;
            spherical_to_cartesian(a.data(), n, c.data(), out.data());
          }
          return to_numpy(std::move(out), {pyb::ssize_t(n), 3});
        },
        pyb::arg("uvw"), pyb::arg("centroid"), PERM_DOC(perm, spherical_to_cartesian));
  auto bounds_of = [](pyb::handle b) {
    FArr a = as_float_array(b, "bounds");
    if (a.size() != 4) throw pyb::value_error("bounds: expected [u_min, u_max, v_min, v_max]");
    if (!(a.data()[1] > a.data()[0] && a.data()[3] > a.data()[2]))
      throw pyb::value_error("bounds: expected u_min < u_max and v_min < v_max");
    return ScalpBounds{a.data()[0], a.data()[1], a.data()[2], a.data()[3]};
  };
  m.def("rescale_uv",
        [bounds_of](pyb::handle uv, pyb::handle bounds) {
          FArr a = as_float_array(uv, "uv", 2);
          const ScalpBounds b = bounds_of(bounds);
          std::vector<float> out(size_t(a.shape(0)) * 2);
          rescale_uv(a.data(), size_t(a.shape(0)), b, out.data());
          return to_numpy(std::move(out), {a.shape(0), 2});
        },
        pyb::arg("uv"), pyb::arg("bounds"),
        PERM_DOC(perm, rescale_uv));
  m.def("unrescale_uv",
        [bounds_of](pyb::handle uv, pyb::handle bounds) {
          FArr a = as_float_array(uv, "uv_hat", 2);
          const ScalpBounds b = bounds_of(bounds);
          std::vector<float> out(size_t(a.shape(0)) * 2);
          unrescale_uv(a.data(), size_t(a.shape(0)), b, out.data());
          return to_numpy(std::move(out), {a.shape(0), 2});
        },
        pyb::arg("uv_hat"), pyb::arg("bounds"), PERM_DOC(perm, unrescale_uv));
  m.def("uv_to_texel", &uv_to_texel, pyb::arg("x"), pyb::arg("size"),
        PERM_DOC(perm, uv_to_texel));
  m.def("texel_to_uv", &texel_to_uv, pyb::arg("j"), pyb::arg("size"), PERM_DOC(perm, texel_to_uv));
  m.attr("OFFICIAL_SCALP_BOUNDS") = std::vector<float>{0.1870f, 0.8018f, 0.4011f, 0.8047f};

  pyb::class_<Head, std::shared_ptr<Head>>(m, "Head",
      PERM_DOC(perm, Head))
      .def_static("generate", [](float cell, size_t target_triangles) {
            HeadParams p;
            p.cell = cell;
            p.target_triangles = target_triangles;
            pyb::gil_scoped_release rel;
            return std::make_shared<Head>(Head::generate(p));
          }, pyb::arg("cell") = HeadParams{}.cell, pyb::arg("target_triangles") = HeadParams{}.target_triangles,
          PERM_DOC(Head, generate))
      .def_static("load", [](const std::string& dir) {
            pyb::gil_scoped_release rel;
            return std::make_shared<Head>(Head::load(dir));
          }, pyb::arg("dir"), PERM_DOC(Head, load))
      .def("save", &Head::save, pyb::arg("dir"), pyb::call_guard<pyb::gil_scoped_release>(),
           PERM_DOC(Head, save))
      .def_property_readonly("vertices", [](const Head& h) {
            return copy_floats(h.mesh().vertices, {pyb::ssize_t(h.mesh().num_vertices()), 3}); },
          PERM_DOC(Head, vertices))
      .def_property_readonly("faces", [](const Head& h) {
            return to_numpy(std::vector<int32_t>(h.mesh().faces), {pyb::ssize_t(h.mesh().num_faces()), 3}); },
          PERM_DOC(Head, faces))
      .def_property_readonly("vertex_normals", [](const Head& h) {
            return copy_floats(h.vertex_normals(), {pyb::ssize_t(h.mesh().num_vertices()), 3}); }, PERM_DOC(Head, vertex_normals))
      .def_property_readonly("num_scalp_faces", &Head::num_scalp_faces)
      .def_property_readonly("centroid", [](const Head& h) {
            return std::vector<float>(h.centroid(), h.centroid() + 3); }, PERM_DOC(Head, centroid))
      .def_property_readonly("scalp_bounds", [](const Head& h) {
            const ScalpBounds& b = h.scalp_bounds();
            return std::vector<float>{b.u_min, b.u_max, b.v_min, b.v_max}; }, PERM_DOC(Head, scalp_bounds))
      .def_property_readonly("scalp_area", &Head::scalp_area, PERM_DOC(Head, scalp_area))
      .def("measure", [](const Head& h) {
            const HeadMeasurements m = h.measure();
            pyb::dict d;
            d["head_length"] = m.head_length; d["head_breadth"] = m.head_breadth; d["head_height"] = m.head_height;
            d["face_width"] = m.face_width; d["ear_to_ear"] = m.ear_to_ear;
            d["neck_circumference"] = m.neck_circumference; d["volume"] = m.volume; d["area"] = m.area;
            d["scalp_area"] = m.scalp_area;
            return d; }, PERM_DOC(Head, measure))
      .def("cartesian_to_spherical", [](const Head& h, pyb::handle points) {
            FArr p = as_float_array(points, "points", 3);
            const size_t n = size_t(p.shape(0));
            std::vector<float> out(n * 3);
            { pyb::gil_scoped_release rel; cartesian_to_spherical(p.data(), n, h.centroid(), out.data()); }
            return to_numpy(std::move(out), {pyb::ssize_t(n), 3}); }, pyb::arg("points"),
          PERM_DOC(Head, cartesian_to_spherical))
      .def("spherical_to_cartesian", [](const Head& h, pyb::handle uv) {
            FArr a = as_float_array(uv, "uv");
            if (a.ndim() != 2 || (a.shape(1) != 2 && a.shape(1) != 3))
              throw pyb::value_error("uv: expected shape (N,2) or (N,3)");
            const size_t n = size_t(a.shape(0));
            std::vector<float> out(n * 3);
            std::vector<uint8_t> hit(n, 1);
            {
              pyb::gil_scoped_release rel;
              if (a.shape(1) == 3) spherical_to_cartesian(a.data(), n, h.centroid(), out.data());
              else h.uv_to_points(a.data(), n, out.data(), hit.data());
            }
            return pyb::make_tuple(to_numpy(std::move(out), {pyb::ssize_t(n), 3}),
                                   to_numpy(std::move(hit), {pyb::ssize_t(n)}).attr("astype")("bool")); },
          pyb::arg("uv"),
          PERM_DOC(Head, spherical_to_cartesian))
      .def("raycast", [](const Head& h, pyb::handle origins, pyb::handle dirs) {
            FArr o = as_float_array(origins, "origins", 3), d = as_float_array(dirs, "dirs", 3);
            if (o.shape(0) != d.shape(0)) throw pyb::value_error("origins and dirs: different lengths");
            const size_t n = size_t(o.shape(0));
            std::vector<RayHit> hits(n);
            std::vector<float> t(n);
            std::vector<int32_t> face(n);
            {
              pyb::gil_scoped_release rel;
              h.bvh().raycast(o.data(), d.data(), n, hits.data());
            }
            for (size_t i = 0; i < n; ++i) { t[i] = hits[i].hit() ? hits[i].t : INFINITY; face[i] = hits[i].face; }
            return pyb::make_tuple(to_numpy(std::move(t), {pyb::ssize_t(n)}), to_numpy(std::move(face), {pyb::ssize_t(n)})); },
          pyb::arg("origins"), pyb::arg("dirs"),
          PERM_DOC(Head, raycast))
      .def("closest_point", [](const Head& h, pyb::handle points) { return closest_points(h.bvh(), points); },
          pyb::arg("points"), PERM_DOC(Head, closest_point))
      .def("signed_distance", [](const Head& h, pyb::handle points, bool exact) {
            FArr p = as_float_array(points, "points", 3);
            const size_t n = size_t(p.shape(0));
            std::vector<float> out(n);
            {
              pyb::gil_scoped_release rel;
              if (exact) h.bvh().signed_distance(p.data(), n, out.data());
              else h.sdf_grid().sample(p.data(), n, out.data());
            }
            return to_numpy(std::move(out), {pyb::ssize_t(n)}); },
          pyb::arg("points"), pyb::arg("exact") = true,
          PERM_DOC(Head, signed_distance))
      .def("sdf_gradient", [](const Head& h, pyb::handle points) {
            FArr p = as_float_array(points, "points", 3);
            const size_t n = size_t(p.shape(0));
            std::vector<float> out(n), g(n * 3);
            { pyb::gil_scoped_release rel; h.sdf_grid().sample(p.data(), n, out.data(), g.data()); }
            return named("SdfSample", "distances gradients", to_numpy(std::move(out), {pyb::ssize_t(n)}),
                         to_numpy(std::move(g), {pyb::ssize_t(n), 3})); },
          pyb::arg("points"), PERM_DOC(Head, sdf_gradient))
      .def("sample_roots", [](const Head& h, size_t count, uint64_t seed, bool poisson, pyb::object mask) {
            Image img;
            const Image* mp = nullptr;
            if (!mask.is_none()) {
              auto a = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(mask);
              if (!a || a.ndim() != 2) throw pyb::value_error("mask: expected a (H,W) uint8 array");
              img.height = int(a.shape(0)); img.width = int(a.shape(1)); img.channels = 1;
              img.pixels.assign(a.data(), a.data() + a.size());
              mp = &img;
            }
            RootSet r;
            float spacing = 0;
            { pyb::gil_scoped_release rel; r = h.sample_roots(count, seed, poisson, mp, &spacing); }
            const pyb::ssize_t n = pyb::ssize_t(r.size());
            return named("RootSample", "positions normals spacing", to_numpy(std::move(r.positions), {n, 3}),
                         to_numpy(std::move(r.normals), {n, 3}), spacing); },
          pyb::arg("count"), pyb::arg("seed") = 0, pyb::arg("poisson") = false, pyb::arg("mask") = pyb::none(),
          PERM_DOC(Head, sample_roots))
      .def("scalp_mask", [](const Head& h, int size) {
            Image img;
            { pyb::gil_scoped_release rel; img = h.scalp_mask(size); }
            return to_numpy(std::move(img.pixels), {size, size}); },
          pyb::arg("size") = 256, PERM_DOC(Head, scalp_mask));
}

}  // namespace perm::py
