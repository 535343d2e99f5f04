// Pinhole camera for the image fit: intrinsics in pixels and a world-to-camera pose.
//
// Camera frame = Blender's camera object frame: +X right, +Y up, the camera looks along its -Z. A world
// point X (metres, our frame) goes to camera coordinates c = R X + t; depth d = -c_z (> 0 in front).
// Pixel coordinates (continuous, pixels): origin at the TOP-LEFT corner of the image, u to the right,
// v DOWN; pixel (row i, column j) covers [j, j+1) x [i, i+1), its centre is (j + 0.5, i + 0.5).
//   u = cx + fx * c_x / d,   v = cy - fy * c_y / d      (the minus: image rows grow downward, camera +Y is up)
// Blender's default camera (no lens shift) has cx = width/2, cy = height/2 and, with sensor fit AUTO,
// fx = fy = lens_mm / sensor_mm * max(width, height).
//
// JSON file (`perm fit-image --camera cam.json`), one object; intrinsics as either
//   "fx", "fy", "cx", "cy"  |  "fov_deg" (full angle across the larger image side, centred)  |
//   "lens_mm" with optional "sensor_mm" (default 36, sensor fit AUTO, Blender's defaults);
// and the pose as either
//   "rotation" (3x3 rows, world-to-camera) + "translation" (3)  |  "location" + "look_at" (+ "up", default +Z)
//   |  "location" + "rotation_euler" (Blender XYZ Euler of the camera object, radians).
// "width" and "height" (pixels) are required. Unknown keys are errors (typos must not pass silently).
#pragma once

#include <string>

namespace perm::fit {

// Pinhole camera (perm/fit/camera.h). Camera frame = Blender's camera object: +X right, +Y up, looking along -Z.
// Pixels: origin at the top-left corner, u right, v down, pixel (i, j) centred at (j + 0.5, i + 0.5): u = cx + fx x_c
// / d, v = cy - fy y_c / d, d = -z_c (depth, m). R (3, 3) world-to-camera, t (3,) metres.
struct Camera {
  int width = 0, height = 0;              // pixels
  float fx = 0, fy = 0, cx = 0, cy = 0;   // pixels
  // World-to-camera rotation.
  // C++: row-major 3x3.
  // Python: (3, 3).
  float R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  // World-to-camera translation, metres.
  // Python: (3,).
  float t[3] = {0, 0, 0};
  float near = 1e-3f;                     // metres: points with depth below this are not projected

  // Camera at `eye` looking at `target` (metres, our frame) with `up` roughly up in the image; fov_deg = full field
  // of view across the larger image side. Throws std::invalid_argument (ValueError in Python) for eye == target, up
  // parallel to the view direction, fov outside (0, 179) or a size outside [1, 16384].
  static Camera look_at(const float eye[3], const float target[3], const float up[3], float fov_deg, int width,
                        int height);
  // Blender camera object: location (m), rotation_euler XYZ (radians), lens and sensor width (mm, sensor fit AUTO),
  // render resolution. Same conventions as Blender's own renders of that camera.
  static Camera from_blender(const float location[3], const float rotation_euler[3], float lens_mm, float sensor_mm,
                             int width, int height);

  // Camera centre in the world (metres): -R^T t.
  void centre(float out[3]) const;
  // Unit viewing direction in the world (the camera's -Z axis).
  void forward(float out[3]) const;
  // Projects world points (m): uv pixel coordinates, depth (metres) and J = d(u, v) / dX (2x3); a point whose depth
  // is below `near` is not valid.
  // C++: one point; returns false (outputs untouched) when not valid; depth and J (row-major) are optional.
  // Python: points (N, 3) -> (uv (N, 2), depth (N,), valid (N,) bool[, J (N, 2, 3)]); NaN where not valid.
  bool project(const float X[3], float uv[2], float* depth = nullptr, float J[6] = nullptr) const;

  // Throws std::invalid_argument naming `what` and the field if sizes, focal lengths, centre or rotation
  // (orthonormal, det +1, to 1e-3) are invalid.
  void validate(const std::string& what = "camera") const;
  // Bound in Python only (native/python/src), documented here:
  // Python Camera.from_json: Camera from JSON text (the camera file format, see docs/FIT.md).
  // Python Camera.load: Read a camera JSON file.
  // Python Camera.check_in_view: Raise ValueError if the box [lo, hi] is behind the camera or out of the image.

};

// JSON text <-> camera; `name` (a file name) prefixes every error, e.g. "cam.json: field \"fx\": expected a
// positive number". Writing always uses the explicit form (fx fy cx cy rotation translation) plus the
// derived "location" for readers.
Camera camera_from_json(const std::string& text, const std::string& name = "<camera>");
std::string camera_to_json(const Camera& camera);
Camera read_camera(const std::string& path);
void write_camera(const std::string& path, const Camera& camera);

// Clear error before long work: throws std::invalid_argument (prefixed by `what`) if the box [lo, hi]
// (metres, e.g. the head's bounds) is behind the camera ("camera looks away from the head") or projects
// entirely outside the image.
void check_in_view(const Camera& camera, const float lo[3], const float hi[3], const std::string& what = "camera");

}  // namespace perm::fit
