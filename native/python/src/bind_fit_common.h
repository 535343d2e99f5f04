// Helpers shared by the fitting bindings (bind_fit.cpp: the point fit; bind_model.cpp: PermModel.fit_image).
#pragma once

#include <string>

#include "bindings.h"
#include "perm/fit/image_fit.h"
#include "perm/image.h"

namespace perm::py {

// uint8 numpy (H, W) or (H, W, 1..4), H, W >= 1 -> Image (a copy); `name` in the errors.
inline Image image_from_numpy(pyb::handle obj, const char* name) {
  if (!pyb::isinstance<pyb::array_t<uint8_t>>(obj))
    throw pyb::type_error(std::string(name) + ": expected a uint8 array (H, W) or (H, W, 1..4)");
  auto a = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(obj);
  if (!a || (a.ndim() != 2 && a.ndim() != 3) || (a.ndim() == 3 && (a.shape(2) < 1 || a.shape(2) > 4)) ||
      a.shape(0) < 1 || a.shape(1) < 1)
    throw pyb::value_error(std::string(name) + ": expected a uint8 array (H, W) or (H, W, 1..4)");
  Image img;
  img.height = int(a.shape(0));
  img.width = int(a.shape(1));
  img.channels = a.ndim() == 3 ? int(a.shape(2)) : 1;
  img.pixels.assign(a.data(), a.data() + a.size());
  return img;
}

// The image-loss terms as a dict (total, mask_iou, mask_bce, orientation, penetration, length, iou).
inline pyb::dict terms_dict(const fit::ImageLossTerms& t) {
  pyb::dict d;
  d["total"] = t.total;
  d["mask_iou"] = t.mask_iou;
  d["mask_bce"] = t.mask_bce;
  d["orientation"] = t.orientation;
  d["penetration"] = t.penetration;
  d["length"] = t.length;
  d["iou"] = t.iou;
  return d;
}

}  // namespace perm::py
