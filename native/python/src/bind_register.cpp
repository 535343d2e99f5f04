// perm.UserHead: our template head registered onto any head mesh (perm/register.h).
#include <cmath>

#include "bindings.h"
#include "perm/register.h"
#include "perm/scalp.h"

namespace perm::py {

namespace {

pyb::dict registration_dict(const HeadRegistration& r) {
  pyb::dict d;
  d["units"] = r.units;
  d["up"] = r.up;
  d["body"] = r.body;
  d["scale"] = r.to_user.scale;
  d["rotation"] = std::vector<double>(r.to_user.R, r.to_user.R + 9);
  d["translation"] = std::vector<double>(r.to_user.t, r.to_user.t + 3);
  d["residual_median"] = r.residual_median;
  d["residual_p95"] = r.residual_p95;
  d["rigid_residual"] = r.rigid_residual;
  d["text"] = r.describe();
  return d;
}

}  // namespace

void bind_register(pyb::module_& m) {
  pyb::class_<UserHead, std::shared_ptr<UserHead>>(m, "UserHead", PERM_DOC(perm, UserHead))
      .def_static(
          "fit",
          [](pyb::handle vertices, pyb::handle faces, std::shared_ptr<Head> templ, const std::string& units,
             const std::string& up, pyb::object skin_faces, pyb::object facing, pyb::object progress) {
            auto v = as_float_array(vertices, "vertices", 3);
            auto f = pyb::array_t<int32_t, pyb::array::c_style | pyb::array::forcecast>::ensure(faces);
            if (!f || f.ndim() != 2 || f.shape(1) != 3) throw pyb::value_error("faces: expected an int array (F, 3)");
            Mesh mesh;
            mesh.vertices.assign(v.data(), v.data() + v.size());
            mesh.faces.assign(f.data(), f.data() + f.size());
            HeadFitOptions o;
            o.units = units;
            o.up = up;
            if (!facing.is_none()) {
              auto d = as_float_array(facing, "facing");
              if (d.size() != 3 || !std::isfinite(d.data()[0]) || !std::isfinite(d.data()[1]) || !std::isfinite(d.data()[2]))
                throw pyb::value_error("facing: expected 3 finite numbers (a direction in the mesh's frame)");
              for (int k = 0; k < 3; ++k) o.facing[k] = d.data()[k];
            }
            if (!skin_faces.is_none()) {
              auto s = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(skin_faces);
              if (!s || s.ndim() != 1) throw pyb::value_error("skin_faces: expected a bool/uint8 array (F,)");
              o.skin_faces.assign(s.data(), s.data() + s.size());
            }
            if (!progress.is_none())
              o.progress = [progress](const std::string& stage, double done) {
                pyb::gil_scoped_acquire gil;
                pyb::object r = progress(stage, done);
                return r.is_none() || r.cast<bool>();
              };
            std::shared_ptr<UserHead> h;
            {
              pyb::gil_scoped_release rel;
              h = std::make_shared<UserHead>(UserHead::fit(mesh, *templ, o));
            }
            return h;
          },
          pyb::arg("vertices"), pyb::arg("faces"), pyb::arg("template"), pyb::arg("units") = "auto",
          pyb::arg("up") = "auto", pyb::arg("skin_faces") = pyb::none(), pyb::arg("facing") = pyb::none(),
          pyb::arg("progress") = pyb::none(),
          PERM_DOC(UserHead, fit))
      .def_static("load", [](const std::string& dir, std::shared_ptr<Head> templ) {
            pyb::gil_scoped_release rel;
            return std::make_shared<UserHead>(UserHead::load(dir, *templ));
          }, pyb::arg("dir"), pyb::arg("template"), PERM_DOC(UserHead, load))
      .def("save", &UserHead::save, pyb::arg("dir"), pyb::call_guard<pyb::gil_scoped_release>(),
           PERM_DOC(UserHead, save))
      .def_static("is_user_head_dir", &UserHead::is_user_head_dir, pyb::arg("dir"))
      .def_property_readonly("registration", [](const UserHead& h) { return registration_dict(h.registration()); },
                             PERM_DOC(UserHead, registration))
      .def_property_readonly("scalp_faces", [](const UserHead& h) {
            std::vector<uint8_t> s = h.scalp_faces();
            const pyb::ssize_t n = pyb::ssize_t(s.size());
            return to_numpy(std::move(s), {n});
          }, PERM_DOC(UserHead, scalp_faces))
      .def("set_scalp_faces", [](UserHead& h, pyb::handle scalp) {
            auto s = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(scalp);
            if (!s || s.ndim() != 1) throw pyb::value_error("set_scalp_faces: expected a bool/uint8 array (F,)");
            h.set_scalp_faces(std::vector<uint8_t>(s.data(), s.data() + s.size()));
          }, pyb::arg("scalp"), PERM_DOC(UserHead, set_scalp_faces))
      .def("pull_strands", [](const UserHead& h, pyb::array_t<float, pyb::array::c_style> points) {
            if (points.ndim() != 3 || points.shape(2) != 3) throw pyb::value_error("pull_strands: points must be (N, P, 3)");
            if (!points.writeable()) throw pyb::value_error("pull_strands: points must be writeable");
            float* p = points.mutable_data();
            {
              pyb::gil_scoped_release rel;
              h.pull_strands(p, size_t(points.shape(0)), size_t(points.shape(1)));
            }
            return points;
          }, pyb::arg("points"),
          PERM_DOC(UserHead, pull_strands))
      .def_property_readonly("scalp_area", &UserHead::scalp_area, PERM_DOC(UserHead, scalp_area))
      .def("closest_point", [](const UserHead& h, pyb::handle points) { return closest_points(h.bvh(), points); },
           pyb::arg("points"),
           PERM_DOC(UserHead, closest_point))
      .def("sample_roots", [](const UserHead& h, size_t count, uint64_t seed) {
            RootSet r;
            {
              pyb::gil_scoped_release rel;
              r = h.sample_roots(count, seed);
            }
            const pyb::ssize_t n = pyb::ssize_t(r.size());
            return named("UserRootSample", "positions normals", to_numpy(std::move(r.positions), {n, 3}),
                         to_numpy(std::move(r.normals), {n, 3}));
          }, pyb::arg("count"), pyb::arg("seed") = 0,
          PERM_DOC(UserHead, sample_roots))
      .def("template_roots", [](const UserHead& h, pyb::handle roots) {
            auto r = as_float_array(roots, "roots", 3);
            std::vector<float> out;
            {
              pyb::gil_scoped_release rel;
              out = h.template_roots(r.data(), size_t(r.shape(0)));
            }
            return to_numpy(std::move(out), {r.shape(0), 3});
          }, pyb::arg("roots"), PERM_DOC(UserHead, template_roots))
      .def("to_user_frame", [](const UserHead& h, pyb::handle points) {
            auto r = as_float_array(points, "points", 3);
            std::vector<float> out(size_t(r.size()));
            h.registration().to_user_frame(r.data(), size_t(r.shape(0)), out.data());
            return to_numpy(std::move(out), {r.shape(0), 3});
          }, pyb::arg("points"), PERM_DOC(UserHead, to_user_frame))
      .def("carry_strands", [](const UserHead& h, pyb::array_t<float, pyb::array::c_style> points, pyb::handle roots) {
            auto r = as_float_array(roots, "roots", 3);
            if (points.ndim() != 3 || points.shape(2) != 3 || points.shape(0) != r.shape(0))
              throw pyb::value_error("carry_strands: points must be float32 (N, P, 3) with N = the roots' count");
            if (!points.writeable()) throw pyb::value_error("carry_strands: points must be writeable");
            float* p = points.mutable_data();
            {
              pyb::gil_scoped_release rel;
              h.carry_strands(p, size_t(points.shape(0)), size_t(points.shape(1)), r.data());
            }
            return points;
          }, pyb::arg("points"), pyb::arg("roots"),
          PERM_DOC(UserHead, carry_strands));
}

}  // namespace perm::py
