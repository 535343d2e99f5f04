// Bindings for perm/strands.h and perm/hair.h.
#include "perm/hair.h"

#include "bindings.h"

namespace perm::py {

static Strands strands_from_numpy(pyb::handle points_obj, pyb::handle offsets_obj) {
  auto pts = as_float_array(points_obj, "points", 3);
  auto off = pyb::array_t<int64_t, pyb::array::c_style | pyb::array::forcecast>::ensure(offsets_obj);
  if (!off || off.ndim() != 1) throw pyb::value_error("offsets: expected a 1-D integer array of length C+1");
  Strands s;
  s.points.assign(pts.data(), pts.data() + pts.size());
  s.offsets.resize(size_t(off.size()));
  for (pyb::ssize_t i = 0; i < off.size(); ++i) {
    if (off.data()[i] < 0 || off.data()[i] > INT32_MAX) throw pyb::value_error("offsets: value out of range");
    s.offsets[size_t(i)] = int32_t(off.data()[i]);
  }
  s.validate("Strands(points, offsets)");
  return s;
}

void bind_hair(pyb::module_& m) {
  pyb::class_<Strands>(m, "Strands", PERM_DOC(perm, Strands))
      .def(pyb::init<>())
      .def(pyb::init(&strands_from_numpy), pyb::arg("points"), pyb::arg("offsets"),
           PERM_DOC(Strands, init))
      .def_static(
          "from_array",
          [](pyb::handle arr) {
            auto a = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(arr);
            if (!a || a.ndim() != 3 || a.shape(2) != 3)
              throw pyb::value_error("from_array: expected an array of shape (C, N, 3)");
            Strands s = Strands::uniform(size_t(a.shape(0)), size_t(a.shape(1)));
            std::copy(a.data(), a.data() + a.size(), s.points.begin());
            return s;
          },
          pyb::arg("array"), PERM_DOC(Strands, from_array))
      .def_property_readonly(
          "points",
          [](pyb::object self) {
            auto& s = self.cast<Strands&>();
            return view<float>(s.points.data(), {pyb::ssize_t(s.num_points()), 3}, self);
          },
          PERM_DOC(Strands, points))
      .def_property_readonly(
          "offsets",
          [](pyb::object self) {
            auto& s = self.cast<Strands&>();
            // Read-only: every native function trusts validated offsets (a wrong one would read out of bounds).
            auto a = view<int32_t>(s.offsets.data(), {pyb::ssize_t(s.offsets.size())}, self);
            a.attr("setflags")(pyb::arg("write") = false);
            return a;
          },
          PERM_DOC(Strands, offsets))
      .def_property_readonly("num_strands", &Strands::num_strands)
      .def_property_readonly("num_points", &Strands::num_points)
      .def_property_readonly("uniform_size", &Strands::uniform_size,
                             PERM_DOC(Strands, uniform_size))
      .def(
          "as_array",
          [](pyb::object self) {
            auto& s = self.cast<Strands&>();
            const size_t n = s.uniform_size();
            if (n == 0) throw pyb::value_error("as_array: strands have different point counts; resample first");
            return view<float>(s.points.data(), {pyb::ssize_t(s.num_strands()), pyb::ssize_t(n), 3}, self);
          },
          PERM_DOC(Strands, as_array))
      .def("validate", &Strands::validate, pyb::arg("what") = "strands")
      .def("__len__", &Strands::num_strands)
      .def("__eq__", &Strands::operator==)
      .def("copy", [](const Strands& s) { return Strands(s); })
      .def("__repr__", [](const Strands& s) {
        return "<perm.Strands " + std::to_string(s.num_strands()) + " strands, " + std::to_string(s.num_points()) +
               " points>";
      });

  pyb::class_<SanitizeReport>(m, "SanitizeReport")
      .def_readonly("kept", &SanitizeReport::kept)
      .def_readonly("dropped_too_few_points", &SanitizeReport::dropped_too_few_points)
      .def_readonly("dropped_non_finite", &SanitizeReport::dropped_non_finite)
      .def_readonly("dropped_zero_length", &SanitizeReport::dropped_zero_length)
      .def_property_readonly("dropped", &SanitizeReport::dropped)
      .def("__repr__", &SanitizeReport::summary);

  m.def(
      "sanitize",
      [](const Strands& s, float min_length) {
        SanitizeReport r;
        Strands out;
        {
          pyb::gil_scoped_release rel;
          out = sanitize(s, min_length, &r);
        }
        return named("Sanitized", "strands report", std::move(out), r);
      },
      pyb::arg("strands"), pyb::arg("min_length") = 0.0f,
      PERM_DOC(perm, sanitize));
  m.def("resample", &resample, pyb::arg("strands"), pyb::arg("n") = 100,
        pyb::call_guard<pyb::gil_scoped_release>(), PERM_DOC(perm, resample));
  m.def("strand_lengths", [](const Strands& s) {
    std::vector<float> l(s.num_strands());
    for (size_t i = 0; i < l.size(); ++i) l[i] = strand_length(s, i);
    return to_numpy(std::move(l), {pyb::ssize_t(s.num_strands())});
  }, PERM_DOC(perm, strand_lengths));
  pyb::class_<StrandStats>(m, "StrandStats")
      .def_readonly("strands", &StrandStats::strands)
      .def_readonly("points", &StrandStats::points)
      .def_readonly("min_points", &StrandStats::min_points)
      .def_readonly("max_points", &StrandStats::max_points)
      .def_readonly("length_min", &StrandStats::length_min)
      .def_readonly("length_mean", &StrandStats::length_mean)
      .def_readonly("length_max", &StrandStats::length_max)
      .def_readonly("segment_mean", &StrandStats::segment_mean)
      .def("__repr__", [](const StrandStats& s) { return s.to_string(); });
  m.def("strand_stats", &strand_stats, pyb::arg("strands"));
  m.def("position_error", &position_error, pyb::arg("a"), pyb::arg("b"),
        pyb::call_guard<pyb::gil_scoped_release>(), PERM_DOC(perm, position_error));
  m.def("curvature_error", &curvature_error, pyb::arg("a"), pyb::arg("b"),
        pyb::call_guard<pyb::gil_scoped_release>(), PERM_DOC(perm, curvature_error));
  m.def(
      "geo_loss",
      [](const Strands& pred, const Strands& target) {
        std::vector<float> g(pred.points.size());
        GeoLoss l;
        {
          pyb::gil_scoped_release release;
          l = geo_loss(pred, target, g.data());
        }
        pyb::dict d;
        d["pos"] = l.pos;
        d["rot"] = l.rot;
        d["cur"] = l.cur;
        d["total"] = l.total();
        d["grad"] = to_numpy(std::move(g), {pyb::ssize_t(pred.num_points()), 3});
        return d;
      },
      pyb::arg("pred"), pyb::arg("target"),
      PERM_DOC(perm, geo_loss));
}

}  // namespace perm::py
