// Bindings for perm/io.h: hair files, root sets, frames.
#include <algorithm>
#include <array>

#include "perm/io.h"

#include "bindings.h"

namespace perm::py {
namespace {

pyb::array_t<float> copy_to_numpy(const std::vector<float>& v, std::vector<pyb::ssize_t> shape) {
  std::vector<float> c(v);
  return to_numpy(std::move(c), std::move(shape));
}

std::vector<float> from_numpy(pyb::handle obj, const char* name, size_t expected, int trailing) {
  if (obj.is_none()) return {};
  auto a = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(obj);
  if (!a) throw pyb::type_error(std::string(name) + ": expected an array of numbers");
  if (size_t(a.size()) != expected && a.size() != 0)
    throw pyb::value_error(std::string(name) + ": expected " + std::to_string(expected / size_t(trailing)) +
                           (trailing == 3 ? " x 3" : "") + " values, got " + std::to_string(a.size()));
  return std::vector<float>(a.data(), a.data() + a.size());
}

HairFormat format_from_name(const std::string& f) {
  std::string n = f;
  if (!n.empty() && n[0] == '.') n.erase(0, 1);
  if (n == "data") return HairFormat::Data;
  if (n == "hair") return HairFormat::Hair;
  if (n == "ply") return HairFormat::Ply;
  if (n == "obj") return HairFormat::Obj;
  if (n == "bin") return HairFormat::Bin;
  if (n == "npy") return HairFormat::Npy;
  if (n == "npz") return HairFormat::Npz;
  if (n == "usda" || n == "usd") return HairFormat::Usda;
  throw pyb::value_error("unknown hair format '" + f + "' (expected data, hair, ply, obj, bin, npy, npz or usda)");
}

ReadOptions read_options(int points_per_strand) {
  if (points_per_strand < 0) throw pyb::value_error("points_per_strand must be >= 0");
  ReadOptions o;
  o.points_per_strand = points_per_strand;
  return o;
}

pyb::dict info_dict(const ReadInfo& i) {
  pyb::dict d;
  d["dialect"] = i.dialect;
  d["meters_per_unit"] = i.meters_per_unit;
  d["meters_per_unit_authored"] = i.meters_per_unit_authored;
  d["up_axis"] = i.up_axis;
  d["up_axis_authored"] = i.up_axis_authored;
  return d;
}

WriteOptions write_options(bool ascii, bool obj_pairs, const HairAttributes* attributes, const std::string& comment) {
  WriteOptions o;
  o.ascii = ascii;
  o.obj_pairs = obj_pairs;
  o.attributes = attributes;
  o.comment = comment;
  return o;
}

}  // namespace

void bind_io(pyb::module_& m) {
  pyb::class_<HairAttributes>(m, "HairAttributes", PERM_DOC(perm, HairAttributes))
      .def(pyb::init<>())
      .def_readwrite("default_segments", &HairAttributes::default_segments)
      .def_readwrite("default_thickness", &HairAttributes::default_thickness)
      .def_readwrite("default_transparency", &HairAttributes::default_transparency)
      .def_property(
          "default_color",
          [](const HairAttributes& a) {
            return pyb::make_tuple(a.default_color[0], a.default_color[1], a.default_color[2]);
          },
          [](HairAttributes& a, std::array<float, 3> c) { std::copy(c.begin(), c.end(), a.default_color); },
          PERM_DOC(HairAttributes, default_color))
      .def_readwrite("info", &HairAttributes::info, PERM_DOC(HairAttributes, info))
      .def_readonly("has_segments_array", &HairAttributes::has_segments_array)
      .def_property(
          "thickness", [](const HairAttributes& a) { return copy_to_numpy(a.thickness, {pyb::ssize_t(a.thickness.size())}); },
          [](HairAttributes& a, pyb::handle v) {
            auto arr = as_float_array(v, "thickness");
            a.thickness.assign(arr.data(), arr.data() + arr.size());
          },
          PERM_DOC(HairAttributes, thickness))
      .def_property(
          "transparency",
          [](const HairAttributes& a) { return copy_to_numpy(a.transparency, {pyb::ssize_t(a.transparency.size())}); },
          [](HairAttributes& a, pyb::handle v) {
            auto arr = as_float_array(v, "transparency");
            a.transparency.assign(arr.data(), arr.data() + arr.size());
          },
          PERM_DOC(HairAttributes, transparency))
      .def_property(
          "colors", [](const HairAttributes& a) { return copy_to_numpy(a.colors, {pyb::ssize_t(a.colors.size() / 3), 3}); },
          [](HairAttributes& a, pyb::handle v) {
            auto arr = as_float_array(v, "colors");
            if (arr.size() % 3) throw pyb::value_error("colors: expected shape (P, 3)");
            a.colors.assign(arr.data(), arr.data() + arr.size());
          },
          PERM_DOC(HairAttributes, colors))
      .def("__repr__", [](const HairAttributes& a) {
        return "<perm.io.HairAttributes thickness " + std::to_string(a.thickness.size()) + ", transparency " +
               std::to_string(a.transparency.size()) + ", colors " + std::to_string(a.colors.size() / 3) +
               " per-point values>";
      });

  m.def(
      "read_hair",
      [](const std::string& path, bool attributes, int points_per_strand, bool info) -> pyb::object {
        HairAttributes a;
        ReadInfo ri;
        Strands s;
        const ReadOptions o = read_options(points_per_strand);
        {
          pyb::gil_scoped_release release;
          s = read_hair(path, &a, o, &ri);
        }
        if (attributes && info) return pyb::make_tuple(std::move(s), std::move(a), info_dict(ri));
        if (attributes) return pyb::make_tuple(std::move(s), std::move(a));
        if (info) return pyb::make_tuple(std::move(s), info_dict(ri));
        return pyb::cast(std::move(s));
      },
      pyb::arg("path"), pyb::arg("attributes") = false, pyb::arg("points_per_strand") = 0, pyb::arg("info") = false,
      PERM_DOC(perm, read_hair));
  m.def(
      "read_hair_info",
      [](const std::string& path, int points_per_strand) {
        HairAttributes a;
        ReadInfo ri;
        Strands s;
        const ReadOptions o = read_options(points_per_strand);
        {
          pyb::gil_scoped_release release;
          s = read_hair(path, &a, o, &ri);
        }
        size_t lo = 0, hi = 0;
        for (size_t i = 0; i < s.num_strands(); ++i) {
          lo = i == 0 ? s.strand_size(i) : std::min(lo, s.strand_size(i));
          hi = std::max(hi, s.strand_size(i));
        }
        pyb::dict d;
        d["format"] = hair_format_name(hair_format_from_path(path));
        d["strands"] = s.num_strands();
        d["points"] = s.num_points();
        d["min_points"] = lo;
        d["max_points"] = hi;
        d["attributes"] = std::move(a);
        for (auto kv : info_dict(ri)) d[kv.first] = kv.second;
        return d;
      },
      pyb::arg("path"), pyb::arg("points_per_strand") = 0,
      PERM_DOC(perm, read_hair_info));
  m.def(
      "write_hair",
      [](const std::string& path, const Strands& s, bool ascii, bool obj_pairs, const HairAttributes* attributes,
         const std::string& comment) {
        write_hair(path, s, write_options(ascii, obj_pairs, attributes, comment));
      },
      pyb::arg("path"), pyb::arg("strands"), pyb::arg("ascii") = false, pyb::arg("obj_pairs") = false,
      pyb::arg("attributes") = nullptr, pyb::arg("comment") = "", pyb::call_guard<pyb::gil_scoped_release>(),
      PERM_DOC(perm, write_hair));
  m.def(
      "parse_hair",
      [](pyb::bytes data, const std::string& format, const std::string& name, int points_per_strand) {
        std::string_view v = data;
        const HairFormat f = format_from_name(format);
        const ReadOptions o = read_options(points_per_strand);
        pyb::gil_scoped_release release;
        return parse_hair(reinterpret_cast<const uint8_t*>(v.data()), v.size(), f, name, nullptr, o);
      },
      pyb::arg("data"), pyb::arg("format"), pyb::arg("name") = "<memory>", pyb::arg("points_per_strand") = 0,
      PERM_DOC(perm, parse_hair));
  m.def(
      "encode_hair",
      [](const Strands& s, const std::string& format, bool ascii, bool obj_pairs, const HairAttributes* attributes,
         const std::string& comment) {
        std::vector<uint8_t> b;
        {
          pyb::gil_scoped_release release;
          b = encode_hair(s, format_from_name(format), write_options(ascii, obj_pairs, attributes, comment));
        }
        return pyb::bytes(reinterpret_cast<const char*>(b.data()), b.size());
      },
      pyb::arg("strands"), pyb::arg("format"), pyb::arg("ascii") = false, pyb::arg("obj_pairs") = false,
      pyb::arg("attributes") = nullptr, pyb::arg("comment") = "", PERM_DOC(perm, encode_hair));

  m.def(
      "read_roots",
      [](const std::string& path, bool bad_normals) {
        RootSet r;
        std::vector<size_t> bad;
        {
          pyb::gil_scoped_release release;
          r = read_roots(path, &bad);
        }
        const pyb::ssize_t n = pyb::ssize_t(r.size());
        pyb::array_t<float> pos = to_numpy(std::move(r.positions), {n, 3});
        pyb::array_t<float> nrm = to_numpy(std::move(r.normals), {n, 3});
        if (!bad_normals) return pyb::make_tuple(pos, nrm);
        pyb::array_t<int64_t> b(pyb::ssize_t(bad.size()));
        std::copy(bad.begin(), bad.end(), b.mutable_data());
        return pyb::make_tuple(pos, nrm, b);
      },
      pyb::arg("path"), pyb::arg("bad_normals") = false, PERM_DOC(perm, read_roots));
  m.def(
      "write_roots",
      [](const std::string& path, pyb::handle positions, pyb::handle normals) {
        auto p = as_float_array(positions, "positions", 3);
        RootSet r;
        r.positions.assign(p.data(), p.data() + p.size());
        r.normals = from_numpy(normals, "normals", r.positions.size(), 3);
        pyb::gil_scoped_release release;
        write_roots(path, r);
      },
      pyb::arg("path"), pyb::arg("positions"), pyb::arg("normals"),
      PERM_DOC(perm, write_roots));

  m.def(
      "frame_transform",
      [](const std::string& src, const std::string& dst) {
        const FrameTransform t = frame_transform(frame_from_name(src), frame_from_name(dst));
        std::vector<float> R(t.rotation, t.rotation + 9);
        return pyb::make_tuple(to_numpy(std::move(R), {3, 3}), t.scale);
      },
      pyb::arg("src"), pyb::arg("dst"), PERM_DOC(perm, frame_transform));
  m.def(
      "convert_frame",
      [](pyb::object obj, const std::string& src, const std::string& dst, bool directions) -> pyb::object {
        const Frame a = frame_from_name(src), b = frame_from_name(dst);
        if (pyb::isinstance<Strands>(obj)) {
          Strands s = obj.cast<const Strands&>();
          {
            pyb::gil_scoped_release release;
            convert_frame(s.points.data(), s.num_points(), a, b, directions);
          }
          return pyb::cast(std::move(s));
        }
        auto arr = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(obj);
        if (!arr || arr.ndim() < 1 || arr.shape(arr.ndim() - 1) != 3)
          throw pyb::value_error("convert_frame: expected Strands or an array of shape (..., 3)");
        std::vector<float> v(arr.data(), arr.data() + arr.size());
        std::vector<pyb::ssize_t> shape(arr.shape(), arr.shape() + arr.ndim());
        {
          pyb::gil_scoped_release release;
          convert_frame(v.data(), v.size() / 3, a, b, directions);
        }
        return to_numpy(std::move(v), std::move(shape));
      },
      pyb::arg("strands_or_array"), pyb::arg("src"), pyb::arg("dst"), pyb::arg("directions") = false, PERM_DOC(perm, convert_frame));
}

}  // namespace perm::py
