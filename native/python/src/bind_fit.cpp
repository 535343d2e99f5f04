// Python bindings of the image side of fitting (perm/fit.h): Camera, orientation maps, the soft strand
// rasteriser with its backward pass, image losses, condition renders and the point-fitting loop.
// Arrays: float32 C-contiguous; images (H, W[, C]) top row first; metres in our frame. Heavy calls release
// the GIL.
#include <atomic>
#include <memory>

#include "bind_fit_common.h"
#include "bindings.h"
#include "perm/fit.h"
#include "perm/register.h"
#include "perm/scalp.h"

namespace perm::py {
namespace {

using FArr = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>;
using fit::Camera;

std::vector<float> image_vector(pyb::handle obj, const char* name, int h, int w, int channels) {
  FArr a = as_float_array(obj, name);
  const bool ok = channels == 1 ? (a.ndim() == 2 && a.shape(0) == h && a.shape(1) == w)
                                : (a.ndim() == 3 && a.shape(0) == h && a.shape(1) == w && a.shape(2) == channels);
  if (!ok)
    throw pyb::value_error(std::string(name) + ": expected shape (" + std::to_string(h) + ", " + std::to_string(w) +
                           (channels == 1 ? "" : ", " + std::to_string(channels)) + ")");
  return std::vector<float>(a.data(), a.data() + a.size());
}

std::array<float, 3> vec3(pyb::handle obj, const char* name) {
  FArr a = as_float_array(obj, name);
  if (a.size() != 3) throw pyb::value_error(std::string(name) + ": expected 3 numbers");
  return {a.data()[0], a.data()[1], a.data()[2]};
}

pyb::array_t<uint8_t> image_to_numpy(Image&& img) {
  std::vector<pyb::ssize_t> shape = {img.height, img.width};
  if (img.channels > 1) shape.push_back(img.channels);
  return to_numpy(std::move(img.pixels), shape);
}

fit::RasterOptions raster_options(float radius_px, float opacity) {
  fit::RasterOptions o;
  o.radius_px = radius_px;
  o.opacity = opacity;
  return o;
}

pyb::dict raster_dict(fit::RasterOutput&& r) {
  const pyb::ssize_t H = r.height, W = r.width;
  pyb::dict d;
  d["alpha"] = to_numpy(std::move(r.alpha), {H, W});
  d["orientation"] = to_numpy(std::move(r.orientation), {H, W, 2});
  d["depth"] = to_numpy(std::move(r.depth), {H, W});
  d["depth_front"] = to_numpy(std::move(r.depth_front), {H, W});
  d["weight"] = to_numpy(std::move(r.weight), {H, W});
  return d;
}


}  // namespace

void bind_fit(pyb::module_& m) {
  pyb::class_<Camera>(m, "Camera", PERM_DOC(fit, Camera))
      .def(pyb::init<>())
      .def_static("look_at", [](pyb::handle eye, pyb::handle target, pyb::handle up, float fov_deg, int width,
                                int height) {
            const auto e = vec3(eye, "eye"), t = vec3(target, "target"), u = vec3(up, "up");
            return Camera::look_at(e.data(), t.data(), u.data(), fov_deg, width, height);
          }, pyb::arg("eye"), pyb::arg("target"), pyb::arg("up") = std::vector<float>{0, 0, 1},
          pyb::arg("fov_deg") = 30.0f, pyb::arg("width") = 512, pyb::arg("height") = 512,
          PERM_DOC(Camera, look_at))
      .def_static("from_blender", [](pyb::handle location, pyb::handle rotation_euler, float lens_mm, float sensor_mm,
                                     int width, int height) {
            const auto l = vec3(location, "location"), r = vec3(rotation_euler, "rotation_euler");
            return Camera::from_blender(l.data(), r.data(), lens_mm, sensor_mm, width, height);
          }, pyb::arg("location"), pyb::arg("rotation_euler"), pyb::arg("lens_mm") = 50.0f,
          pyb::arg("sensor_mm") = 36.0f, pyb::arg("width") = 512, pyb::arg("height") = 512,
          PERM_DOC(Camera, from_blender))
      .def_static("from_json", [](const std::string& text) { return fit::camera_from_json(text, "<json>"); },
                  pyb::arg("text"), PERM_DOC(Camera, from_json))
      .def_static("load", &fit::read_camera, pyb::arg("path"), PERM_DOC(Camera, load))
      .def("to_json", &fit::camera_to_json)
      .def("save", [](const Camera& c, const std::string& path) { fit::write_camera(path, c); }, pyb::arg("path"))
      .def_readwrite("width", &Camera::width)
      .def_readwrite("height", &Camera::height)
      .def_readwrite("fx", &Camera::fx)
      .def_readwrite("fy", &Camera::fy)
      .def_readwrite("cx", &Camera::cx)
      .def_readwrite("cy", &Camera::cy)
      .def_readwrite("near", &Camera::near)
      .def_property("R", [](const Camera& c) { return to_numpy(std::vector<float>(c.R, c.R + 9), {3, 3}); },
                    [](Camera& c, pyb::handle r) {
                      FArr a = as_float_array(r, "R");
                      if (a.size() != 9) throw pyb::value_error("R: expected a 3x3 matrix");
                      std::copy(a.data(), a.data() + 9, c.R);
                    }, PERM_DOC(Camera, R))
      .def_property("t", [](const Camera& c) { return std::vector<float>(c.t, c.t + 3); },
                    [](Camera& c, pyb::handle t) { const auto v = vec3(t, "t"); std::copy(v.begin(), v.end(), c.t); },
                    PERM_DOC(Camera, t))
      .def_property_readonly("centre", [](const Camera& c) { float o[3]; c.centre(o); return std::vector<float>(o, o + 3); })
      .def_property_readonly("forward", [](const Camera& c) { float o[3]; c.forward(o); return std::vector<float>(o, o + 3); })
      .def("validate", &Camera::validate, pyb::arg("what") = "camera")
      .def("project", [](const Camera& c, pyb::handle points, bool jacobian) {
            FArr p = as_float_array(points, "points", 3);
            const size_t n = size_t(p.shape(0));
            std::vector<float> uv(2 * n, NAN), depth(n, NAN), J(jacobian ? 6 * n : 0, NAN);
            std::vector<uint8_t> ok(n);
            {
              pyb::gil_scoped_release rel;
              for (size_t i = 0; i < n; ++i)
                ok[i] = c.project(p.data() + 3 * i, &uv[2 * i], &depth[i], jacobian ? &J[6 * i] : nullptr);
            }
            pyb::object valid = to_numpy(std::move(ok), {pyb::ssize_t(n)}).attr("astype")("bool");
            if (!jacobian)
              return pyb::make_tuple(to_numpy(std::move(uv), {pyb::ssize_t(n), 2}), to_numpy(std::move(depth), {pyb::ssize_t(n)}), valid);
            return pyb::make_tuple(to_numpy(std::move(uv), {pyb::ssize_t(n), 2}), to_numpy(std::move(depth), {pyb::ssize_t(n)}), valid,
                                   to_numpy(std::move(J), {pyb::ssize_t(n), 2, 3}));
          }, pyb::arg("points"), pyb::arg("jacobian") = false,
          PERM_DOC(Camera, project))
      .def("check_in_view", [](const Camera& c, pyb::handle lo, pyb::handle hi) {
            const auto a = vec3(lo, "lo"), b = vec3(hi, "hi");
            fit::check_in_view(c, a.data(), b.data());
          }, pyb::arg("lo"), pyb::arg("hi"), PERM_DOC(Camera, check_in_view))
      .def("__repr__", [](const Camera& c) {
        return "<perm.Camera " + std::to_string(c.width) + "x" + std::to_string(c.height) + " fx " + std::to_string(c.fx) + ">";
      });

  m.def("orientation_map", [](pyb::handle image, int orientations, std::vector<float> wavelengths, int iterations) {
        FArr a = as_float_array(image, "image");
        if (a.ndim() != 2 && a.ndim() != 3) throw pyb::value_error("image: expected (H, W) grey or (H, W, C) colour");
        const int H = int(a.shape(0)), W = int(a.shape(1)), C = a.ndim() == 3 ? int(a.shape(2)) : 1;
        if (C < 1 || C > 4) throw pyb::value_error("image: expected 1..4 channels");
        // uint8 images are scaled to [0, 1]; colour -> luminance.
        const bool bytes = pyb::isinstance<pyb::array_t<uint8_t>>(image);
        std::vector<float> grey(size_t(W) * H);
        for (size_t p = 0; p < grey.size(); ++p) {
          const float* px = a.data() + p * C;
          grey[p] = (C >= 3 ? 0.2126f * px[0] + 0.7152f * px[1] + 0.0722f * px[2] : px[0]) / (bytes ? 255.0f : 1.0f);
        }
        fit::OrientationOptions o;
        o.orientations = orientations;
        o.wavelengths = std::move(wavelengths);
        o.iterations = iterations;
        fit::OrientationMap map;
        {
          pyb::gil_scoped_release rel;
          map = fit::orientation_map(grey, W, H, o);
        }
        return pyb::make_tuple(to_numpy(std::move(map.phi), {H, W}), to_numpy(std::move(map.confidence), {H, W}));
      }, pyb::arg("image"), pyb::arg("orientations") = 32, pyb::arg("wavelengths") = std::vector<float>{4, 8, 16},
      pyb::arg("iterations") = 1,
      PERM_DOC(fit, orientation_map));
  m.def("orientation_image", [](pyb::handle phi, pyb::handle confidence) {
        FArr p = as_float_array(phi, "phi");
        if (p.ndim() != 2) throw pyb::value_error("phi: expected (H, W)");
        fit::OrientationMap map;
        map.height = int(p.shape(0));
        map.width = int(p.shape(1));
        map.phi.assign(p.data(), p.data() + p.size());
        map.confidence = image_vector(confidence, "confidence", map.height, map.width, 1);
        return image_to_numpy(fit::orientation_image(map));
      }, pyb::arg("phi"), pyb::arg("confidence"), PERM_DOC(fit, orientation_image));

  m.def("rasterize", [](const Strands& s, const Camera& c, float radius_px, float opacity) {
        fit::RasterOutput r;
        {
          pyb::gil_scoped_release rel;
          r = fit::rasterize(s, c, raster_options(radius_px, opacity));
        }
        return raster_dict(std::move(r));
      }, pyb::arg("strands"), pyb::arg("camera"), pyb::arg("radius_px") = 1.5f, pyb::arg("opacity") = 0.7f,
      PERM_DOC(fit, rasterize));
  m.def("rasterize_backward", [](const Strands& s, const Camera& c, pyb::object grad_alpha, pyb::object grad_orientation,
                                 pyb::object grad_depth, float radius_px, float opacity) {
        const int H = c.height, W = c.width;
        fit::RasterGrad g;
        if (!grad_alpha.is_none()) g.alpha = image_vector(grad_alpha, "grad_alpha", H, W, 1);
        if (!grad_orientation.is_none()) g.orientation = image_vector(grad_orientation, "grad_orientation", H, W, 2);
        if (!grad_depth.is_none()) g.depth = image_vector(grad_depth, "grad_depth", H, W, 1);
        std::vector<float> out;
        {
          pyb::gil_scoped_release rel;
          const fit::RasterOptions o = raster_options(radius_px, opacity);
          const fit::RasterOutput r = fit::rasterize(s, c, o);
          fit::rasterize_backward(s, c, o, r, g, out);
        }
        return to_numpy(std::move(out), {pyb::ssize_t(s.num_points()), 3});
      }, pyb::arg("strands"), pyb::arg("camera"), pyb::arg("grad_alpha") = pyb::none(),
      pyb::arg("grad_orientation") = pyb::none(), pyb::arg("grad_depth") = pyb::none(), pyb::arg("radius_px") = 1.5f,
      pyb::arg("opacity") = 0.7f,
      PERM_DOC(fit, rasterize_backward));

  m.def("mask_iou_loss", [](pyb::handle alpha, pyb::handle target) {
        FArr a = as_float_array(alpha, "alpha"), t = as_float_array(target, "target");
        std::vector<float> av(a.data(), a.data() + a.size()), tv(t.data(), t.data() + t.size()), g;
        const float L = fit::mask_iou_loss(av, tv, &g);
        return pyb::make_tuple(L, to_numpy(std::move(g), std::vector<pyb::ssize_t>(a.shape(), a.shape() + a.ndim())));
      }, pyb::arg("alpha"), pyb::arg("target"), PERM_DOC(fit, mask_iou_loss));
  m.def("mask_bce_loss", [](pyb::handle alpha, pyb::handle target) {
        FArr a = as_float_array(alpha, "alpha"), t = as_float_array(target, "target");
        std::vector<float> av(a.data(), a.data() + a.size()), tv(t.data(), t.data() + t.size()), g;
        const float L = fit::mask_bce_loss(av, tv, &g);
        return pyb::make_tuple(L, to_numpy(std::move(g), std::vector<pyb::ssize_t>(a.shape(), a.shape() + a.ndim())));
      }, pyb::arg("alpha"), pyb::arg("target"), PERM_DOC(fit, mask_bce_loss));
  m.def("orientation_loss", [](pyb::handle orientation, pyb::handle phi, pyb::handle confidence, pyb::handle mask) {
        FArr p = as_float_array(phi, "phi");
        if (p.ndim() != 2) throw pyb::value_error("phi: expected (H, W)");
        const int H = int(p.shape(0)), W = int(p.shape(1));
        std::vector<float> o = image_vector(orientation, "orientation", H, W, 2), g;
        const float L = fit::orientation_loss(o, std::vector<float>(p.data(), p.data() + p.size()),
                                              image_vector(confidence, "confidence", H, W, 1),
                                              image_vector(mask, "mask", H, W, 1), &g);
        return pyb::make_tuple(L, to_numpy(std::move(g), {H, W, 2}));
      }, pyb::arg("orientation"), pyb::arg("phi"), pyb::arg("confidence"), pyb::arg("mask"),
      PERM_DOC(fit, orientation_loss));

  m.def("occluder_depth", [](const Head& head, const Camera& c) {
        std::vector<float> d;
        {
          pyb::gil_scoped_release rel;
          d = fit::occluder_depth(head.bvh(), c);
        }
        return to_numpy(std::move(d), {c.height, c.width});
      }, pyb::arg("head"), pyb::arg("camera"), PERM_DOC(fit, occluder_depth));
  m.def("render_conditions", [](const Strands& s, const Camera& c, float radius_px, int line_max_strands,
                                pyb::object head) {
        // The occluder: our head (perm.Head) or a user's (perm.UserHead, its mesh in its own frame).
        const MeshBVH* occluder = nullptr;
        if (!head.is_none()) {
          if (pyb::isinstance<Head>(head)) occluder = &head.cast<const Head&>().bvh();
          else if (pyb::isinstance<UserHead>(head)) occluder = &head.cast<const UserHead&>().bvh();
          else throw pyb::type_error("render_conditions: head must be a perm.Head, a perm.UserHead or None");
        }
        fit::ConditionImages im;
        {
          pyb::gil_scoped_release rel;
          fit::ConditionOptions o;
          o.raster.radius_px = radius_px;
          std::vector<float> occ;
          if (occluder) {
            occ = fit::occluder_depth(*occluder, c);
            o.raster.occluder = &occ;
          }
          o.line_max_strands = line_max_strands;
          im = fit::render_conditions(s, c, o);
        }
        pyb::dict d;
        d["mask"] = image_to_numpy(std::move(im.mask));
        d["depth"] = image_to_numpy(std::move(im.depth));
        d["lines"] = image_to_numpy(std::move(im.lines));
        d["orientation"] = image_to_numpy(std::move(im.orientation));
        d["depth_near"] = im.depth_near;
        d["depth_far"] = im.depth_far;
        return d;
      }, pyb::arg("strands"), pyb::arg("camera"), pyb::arg("radius_px") = 1.5f, pyb::arg("line_max_strands") = 1000,
      pyb::arg("head") = pyb::none(),
      PERM_DOC(fit, render_conditions));

  m.def("fit_points", [](const Strands& init, const Camera& c, pyb::handle mask, pyb::object image, int iterations,
                         float lr, float orientation_weight, float length_weight, float radius_px,
                         std::shared_ptr<Head> head, pyb::object progress) {
        const int H = c.height, W = c.width;
        fit::ImageTarget t;
        t.width = W;
        t.height = H;
        t.mask = image_vector(mask, "mask", H, W, 1);
        fit::PointFitOptions o;
        o.iterations = iterations;
        o.lr = lr;
        o.raster.radius_px = radius_px;
        o.weights.orientation = orientation_weight;
        o.weights.length = length_weight;
        Image img;
        if (!image.is_none()) {
          img = image_from_numpy(image, "image");
          if (img.width != W || img.height != H) throw pyb::value_error("image: expected the camera's size");
        }
        fit::PointFitResult r;
        {
          pyb::gil_scoped_release rel;
          if (!img.pixels.empty() && orientation_weight > 0)
            t.orientation = fit::orientation_map(fit::grey_of(img), W, H, {});
          std::function<bool(const fit::FitProgress&)> cb;
          if (!progress.is_none())
            cb = [&progress](const fit::FitProgress& p) {
              pyb::gil_scoped_acquire acq;
              pyb::object ret = progress(p.iteration, p.iterations, terms_dict(p.terms));
              return ret.is_none() || ret.cast<bool>();
            };
          std::vector<float> occ;
          if (head) {  // the head hides hair behind it, as in the photograph
            occ = fit::occluder_depth(head->bvh(), c);
            o.raster.occluder = &occ;
          }
          r = fit::fit_points(init, c, t, head ? &head->sdf_grid() : nullptr, o, cb);
        }
        pyb::list hist;
        for (const auto& h : r.history) hist.append(terms_dict(h));
        return pyb::make_tuple(r.strands, terms_dict(r.best), hist, r.cancelled);
      }, pyb::arg("strands"), pyb::arg("camera"), pyb::arg("mask"), pyb::arg("image") = pyb::none(),
      pyb::arg("iterations") = 150, pyb::arg("lr") = 1e-3f, pyb::arg("orientation_weight") = 0.0f,
      pyb::arg("length_weight") = 1.0f, pyb::arg("radius_px") = 1.5f, pyb::arg("head") = nullptr,
      pyb::arg("progress") = pyb::none(),
      PERM_DOC(fit, fit_points));
}

}  // namespace perm::py
