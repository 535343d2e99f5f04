// Bindings for perm/codec.h (StrandCodec, fitting) and perm/safetensors.h (dicts of numpy arrays).
#include <cstring>

#include "bindings.h"
#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/safetensors.h"

namespace perm::py {

namespace {

using FloatArray = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>;

// An Eigen matrix moved into a numpy array (the matrix lives in a capsule; no element copy).
pyb::array_t<float> matrix_to_numpy(RowMatrixXf&& m, std::vector<pyb::ssize_t> shape) {
  auto* heap = new RowMatrixXf(std::move(m));
  pyb::capsule owner(heap, [](void* p) { delete static_cast<RowMatrixXf*>(p); });
  return pyb::array_t<float>(shape, heap->data(), owner);
}

// Strands, or an array (C, N, 3) of uniform strands.
Strands strands_arg(pyb::handle obj, const char* name) {
  if (pyb::isinstance<Strands>(obj)) return obj.cast<Strands>();
  auto a = FloatArray::ensure(obj);
  if (!a || a.ndim() != 3 || a.shape(2) != 3)
    throw pyb::type_error(std::string(name) + ": expected perm.Strands or a float array of shape (C, 100, 3)");
  Strands s = Strands::uniform(size_t(a.shape(0)), size_t(a.shape(1)));
  std::copy(a.data(), a.data() + a.size(), s.points.begin());
  return s;
}

// A (rows, cols) float32 matrix from any array-like; cols < 0 accepts any.
FloatArray matrix_arg(pyb::handle obj, const char* name, pyb::ssize_t cols) {
  auto a = FloatArray::ensure(obj);
  if (!a) throw pyb::type_error(std::string(name) + ": expected an array of numbers");
  if (a.ndim() != 2 || (cols >= 0 && a.shape(1) != cols))
    throw pyb::value_error(std::string(name) + ": expected a 2-D array of shape (C, " +
                           (cols >= 0 ? std::to_string(cols) : std::string("K")) + "), got ndim " +
                           std::to_string(a.ndim()));
  return a;
}

Eigen::Map<const RowMatrixXf> as_matrix(const FloatArray& a) {
  return Eigen::Map<const RowMatrixXf>(a.data(), a.shape(0), a.shape(1));
}

pyb::array_t<float> copy_shaped(const std::vector<float>& v, std::vector<pyb::ssize_t> shape) {
  pyb::array_t<float> a(shape);
  std::memcpy(a.mutable_data(), v.data(), v.size() * sizeof(float));
  return a;
}

// ---- safetensors <-> numpy ----

pyb::dtype numpy_dtype(DType t) {
  switch (t) {
    case DType::BOOL: return pyb::dtype("bool");
    case DType::U8: return pyb::dtype("uint8");
    case DType::I8: return pyb::dtype("int8");
    case DType::I16: return pyb::dtype("<i2");
    case DType::U16: return pyb::dtype("<u2");
    case DType::I32: return pyb::dtype("<i4");
    case DType::U32: return pyb::dtype("<u4");
    case DType::I64: return pyb::dtype("<i8");
    case DType::U64: return pyb::dtype("<u8");
    case DType::F16: return pyb::dtype("<f2");
    case DType::BF16: return pyb::dtype("<u2");  // numpy has no bfloat16: raw bits
    case DType::F32: return pyb::dtype("<f4");
    case DType::F64: return pyb::dtype("<f8");
  }
  throw pyb::value_error("unknown dtype");
}

DType dtype_from_numpy(const pyb::array& a, const std::string& name) {
  const char kind = a.dtype().kind();
  const pyb::ssize_t size = a.dtype().itemsize();
  if (kind == 'b') return DType::BOOL;
  if (kind == 'f' && size == 2) return DType::F16;
  if (kind == 'f' && size == 4) return DType::F32;
  if (kind == 'f' && size == 8) return DType::F64;
  if (kind == 'i' && size == 1) return DType::I8;
  if (kind == 'i' && size == 2) return DType::I16;
  if (kind == 'i' && size == 4) return DType::I32;
  if (kind == 'i' && size == 8) return DType::I64;
  if (kind == 'u' && size == 1) return DType::U8;
  if (kind == 'u' && size == 2) return DType::U16;
  if (kind == 'u' && size == 4) return DType::U32;
  if (kind == 'u' && size == 8) return DType::U64;
  throw pyb::type_error("write_safetensors: tensor '" + name + "' has unsupported numpy dtype " +
                        std::string(pyb::str(a.dtype())));
}

}  // namespace

void bind_codec(pyb::module_& m) {
  m.attr("STRAND_SAMPLES") = kStrandSamples;
  m.attr("MAX_COEFFS") = kMaxCoeffs;
  m.attr("GUIDE_COEFFS") = kGuideCoeffs;
  m.attr("RESIDUAL_BEGIN") = kResidualBegin;

  m.def(
      "strand_features",
      [](pyb::handle rel_obj) {
        auto rel = FloatArray::ensure(rel_obj);
        if (!rel || rel.ndim() != 3 || rel.shape(1) != kFreqLength || rel.shape(2) != 3)
          throw pyb::value_error("strand_features: expected root-relative points of shape (C, 99, 3)");
        const pyb::ssize_t C = rel.shape(0);
        pyb::array_t<float> out({C, pyb::ssize_t(kFreqBins), pyb::ssize_t(kFeatureCols)});
        const float* in = rel.data();
        float* o = out.mutable_data();
        {
          pyb::gil_scoped_release release;
          for (pyb::ssize_t i = 0; i < C; ++i) strand_features(in + i * kSpatialSize, o + i * kFeatureSize);
        }
        return out;
      },
      pyb::arg("relative"),
      PERM_DOC(perm, strand_features));

  pyb::class_<StrandCodec>(m, "StrandCodec", PERM_DOC(perm, StrandCodec))
      .def(pyb::init<>(), PERM_DOC(StrandCodec, empty))
      .def(pyb::init([](pyb::handle mean, pyb::handle blend, pyb::object ratio, std::string frame, std::string units) {
             auto mean_a = FloatArray::ensure(mean);
             auto b = FloatArray::ensure(blend);
             if (!mean_a || mean_a.size() != kFeatureSize)
               throw pyb::value_error("StrandCodec: mean_shape must have 300 values (1, 50, 6)");
             if (!b || b.size() % kFeatureSize != 0)
               throw pyb::value_error("StrandCodec: blend_shapes must have shape (K, 50, 6)");
             std::vector<double> r;
             if (!ratio.is_none()) {
               auto ra = pyb::array_t<double, pyb::array::c_style | pyb::array::forcecast>::ensure(ratio);
               if (!ra) throw pyb::type_error("StrandCodec: variance_ratio must be an array of numbers");
               r.assign(ra.data(), ra.data() + ra.size());
             }
             CodecInfo info;
             info.frame = std::move(frame);
             info.units = std::move(units);
             return StrandCodec(std::vector<float>(mean_a.data(), mean_a.data() + mean_a.size()),
                                std::vector<float>(b.data(), b.data() + b.size()), std::move(r), info);
           }),
           pyb::arg("mean_shape"), pyb::arg("blend_shapes"), pyb::arg("variance_ratio") = pyb::none(),
           pyb::arg("frame") = "blender", pyb::arg("units") = "m",
           PERM_DOC(StrandCodec, StrandCodec))
      .def_static(
          "fit",
          [](pyb::object data, int num_coeffs, bool resample_strands, std::string frame, std::string units) {
            CodecFitter fitter;
            auto add = [&](pyb::handle item) {
              Strands s = strands_arg(item, "StrandCodec.fit");
              pyb::gil_scoped_release release;
              if (resample_strands) s = resample(sanitize(s), kStrandSamples);
              fitter.add(s);
            };
            if (pyb::isinstance<Strands>(data) || pyb::isinstance<pyb::array>(data)) {
              add(data);
            } else {
              for (pyb::handle item : data) add(item);
            }
            CodecInfo info;
            info.frame = std::move(frame);
            info.units = std::move(units);
            pyb::gil_scoped_release release;
            return fitter.finish(num_coeffs, info);
          },
          pyb::arg("strands"), pyb::arg("num_coeffs") = kMaxCoeffs, pyb::arg("resample") = false,
          pyb::arg("frame") = "blender", pyb::arg("units") = "m",
          PERM_DOC(StrandCodec, fit))
      .def_property_readonly("num_coeffs", &StrandCodec::num_coeffs)
      .def_property_readonly("frame", [](const StrandCodec& c) { return c.info().frame; })
      .def_property_readonly("units", [](const StrandCodec& c) { return c.info().units; })
      .def_property_readonly("num_strands_fitted", [](const StrandCodec& c) { return c.info().num_strands_fitted; })
      .def_property_readonly(
          "mean_shape", [](const StrandCodec& c) { return copy_shaped(c.mean_shape(), {1, kFreqBins, kFeatureCols}); },
          PERM_DOC(StrandCodec, mean_shape))
      .def_property_readonly(
          "blend_shapes",
          [](const StrandCodec& c) {
            return copy_shaped(c.blend_shapes(), {pyb::ssize_t(c.num_coeffs()), kFreqBins, kFeatureCols});
          },
          PERM_DOC(StrandCodec, blend_shapes))
      .def_property_readonly(
          "variance_ratio",
          [](const StrandCodec& c) {
            pyb::array_t<double> a(pyb::ssize_t(c.variance_ratio().size()));
            std::copy(c.variance_ratio().begin(), c.variance_ratio().end(), a.mutable_data());
            return a;
          },
          PERM_DOC(StrandCodec, variance_ratio))
      .def_property_readonly(
          "decode_basis",
          [](const StrandCodec& c) {
            RowMatrixXf d = c.decode_basis();
            return matrix_to_numpy(std::move(d), {pyb::ssize_t(c.num_coeffs()), kFreqLength, 3});
          },
          PERM_DOC(StrandCodec, decode_basis))
      .def_property_readonly(
          "decode_offset",
          [](const StrandCodec& c) {
            RowMatrixXf d = c.decode_offset().transpose();
            return matrix_to_numpy(std::move(d), {kFreqLength, 3});
          },
          PERM_DOC(StrandCodec, decode_offset))
      .def(
          "encode",
          [](const StrandCodec& c, pyb::handle strands) {
            Strands s = strands_arg(strands, "StrandCodec.encode");
            RowMatrixXf out;
            {
              pyb::gil_scoped_release release;
              out = c.encode(s);
            }
            const pyb::ssize_t C = out.rows(), K = out.cols();
            return matrix_to_numpy(std::move(out), {C, K});
          },
          pyb::arg("strands"),
          PERM_DOC(StrandCodec, encode))
      .def(
          "decode",
          [](const StrandCodec& c, pyb::handle coeffs, pyb::handle roots) {
            auto ca = matrix_arg(coeffs, "coeffs", -1);
            auto ra = matrix_arg(roots, "roots", 3);
            pyb::gil_scoped_release release;
            return c.decode(as_matrix(ca), as_matrix(ra));
          },
          pyb::arg("coeffs"), pyb::arg("roots"),
          PERM_DOC(StrandCodec, decode))
      .def(
          "decode_relative",
          [](const StrandCodec& c, pyb::handle coeffs) {
            auto ca = matrix_arg(coeffs, "coeffs", -1);
            const pyb::ssize_t C = ca.shape(0);
            std::vector<float> out(size_t(C) * 3 * kStrandSamples);
            {
              pyb::gil_scoped_release release;
              c.decode_relative(as_matrix(ca), out.data());
            }
            return to_numpy(std::move(out), {C, kStrandSamples, 3});
          },
          pyb::arg("coeffs"), PERM_DOC(StrandCodec, decode_relative))
      .def("truncate", &StrandCodec::truncate, pyb::arg("k"),
           PERM_DOC(StrandCodec, truncate))
      .def("save", &StrandCodec::save, pyb::arg("path"), pyb::call_guard<pyb::gil_scoped_release>(),
           PERM_DOC(StrandCodec, save))
      .def_static("load", &StrandCodec::load, pyb::arg("path"), pyb::call_guard<pyb::gil_scoped_release>(),
                  PERM_DOC(StrandCodec, load))
      .def("__repr__", [](const StrandCodec& c) {
        return "<perm.StrandCodec K=" + std::to_string(c.num_coeffs()) + " frame=" + c.info().frame +
               " units=" + c.info().units + " fitted on " + std::to_string(c.info().num_strands_fitted) +
               " strands>";
      });

  m.def(
      "read_safetensors",
      [](const std::string& path) {
        TensorFile f;
        {
          pyb::gil_scoped_release release;
          f = read_safetensors(path);
        }
        pyb::dict tensors;
        for (auto& [name, t] : f.tensors) {
          std::vector<pyb::ssize_t> shape(t.shape.begin(), t.shape.end());
          pyb::array a(numpy_dtype(t.dtype), shape);
          if (!t.data.empty()) std::memcpy(a.mutable_data(), t.data.data(), t.data.size());
          tensors[pyb::str(name)] = a;
        }
        pyb::dict meta;
        for (auto& [k, v] : f.metadata) meta[pyb::str(k)] = pyb::str(v);
        return pyb::make_tuple(tensors, meta);
      },
      pyb::arg("path"),
      PERM_DOC(perm, read_safetensors));

  m.def(
      "write_safetensors",
      [](const std::string& path, pyb::dict tensors, pyb::object metadata) {
        TensorFile f;
        f.source = path;
        auto np = pyb::module_::import("numpy");
        for (auto item : tensors) {
          const std::string name = pyb::str(item.first);
          pyb::array a = np.attr("ascontiguousarray")(item.second);
          if (a.dtype().attr("byteorder").cast<std::string>() == ">")
            a = a.attr("astype")(a.dtype().attr("newbyteorder")("<"));
          Tensor t;
          t.dtype = dtype_from_numpy(a, name);
          for (pyb::ssize_t d = 0; d < a.ndim(); ++d) t.shape.push_back(int64_t(a.shape(d)));
          const auto* p = static_cast<const uint8_t*>(a.data());
          t.data.assign(p, p + a.nbytes());
          f.tensors.emplace(name, std::move(t));
        }
        if (!metadata.is_none()) {
          for (auto item : metadata.cast<pyb::dict>()) {
            if (!pyb::isinstance<pyb::str>(item.second))
              throw pyb::type_error("write_safetensors: metadata value of '" + std::string(pyb::str(item.first)) +
                                    "' must be a str (store JSON text for structured values)");
            f.metadata[pyb::str(item.first)] = item.second.cast<std::string>();
          }
        }
        pyb::gil_scoped_release release;
        write_safetensors(path, f);
      },
      pyb::arg("path"), pyb::arg("tensors"), pyb::arg("metadata") = pyb::none(),
      PERM_DOC(perm, write_safetensors));
}

}  // namespace perm::py
