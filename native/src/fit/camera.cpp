// Pinhole camera: projection with Jacobians, Blender conventions, JSON files, view check.
#include "perm/fit/camera.h"
#include "perm/file.h"

#include <cmath>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <stdexcept>

namespace perm::fit {
namespace {

constexpr float kPi = 3.14159265358979f;

// As images (perm/image.h's PNG reader): at most 8192 per side and 40 Mpx in all; a render or fit at more runs
// out of memory in the conditions and the rasteriser's buffers.
void check_size(int w, int h, const std::string& what) {
  if (w < 1 || w > 8192 || h < 1 || h > 8192 || int64_t(w) * h > 40000000)
    throw std::invalid_argument(what + ": image size " + std::to_string(w) + "x" + std::to_string(h) +
                                ": expected width and height in [1, 8192] and at most 40 Mpx in all");
}

void normalize(float v[3]) {
  const float n = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
  for (int k = 0; k < 3; ++k) v[k] /= n;
}

void cross(const float a[3], const float b[3], float o[3]) {
  o[0] = a[1] * b[2] - a[2] * b[1];
  o[1] = a[2] * b[0] - a[0] * b[2];
  o[2] = a[0] * b[1] - a[1] * b[0];
}

// Sets R (world-to-camera) from the camera's axes in the world (its rows) and t = -R eye.
void set_pose(Camera& c, const float x[3], const float y[3], const float z[3], const float eye[3]) {
  for (int k = 0; k < 3; ++k) { c.R[k] = x[k]; c.R[3 + k] = y[k]; c.R[6 + k] = z[k]; }
  for (int r = 0; r < 3; ++r) c.t[r] = -(c.R[3 * r] * eye[0] + c.R[3 * r + 1] * eye[1] + c.R[3 * r + 2] * eye[2]);
}

using Json = nlohmann::json;

float number(const Json& j, const char* key, const std::string& name) {
  const Json& v = j.at(key);
  if (!v.is_number() || !std::isfinite(v.get<double>()))
    throw std::invalid_argument(name + ": field \"" + key + "\": expected a finite number");
  return v.get<float>();
}

int integer(const Json& j, const char* key, const std::string& name) {
  if (!j.contains(key)) throw std::invalid_argument(name + ": missing field \"" + std::string(key) + "\"");
  const Json& v = j.at(key);
  if (!v.is_number_integer()) throw std::invalid_argument(name + ": field \"" + key + "\": expected an integer");
  const long long x = v.get<long long>();
  if (x < 1 || x > 16384)
    throw std::invalid_argument(name + ": field \"" + key + "\": expected an integer in [1, 16384], got " +
                                std::to_string(x));
  return int(x);
}

void vec3(const Json& j, const char* key, const std::string& name, float out[3]) {
  const Json& v = j.at(key);
  if (!v.is_array() || v.size() != 3)
    throw std::invalid_argument(name + ": field \"" + key + "\": expected an array of 3 numbers");
  for (int k = 0; k < 3; ++k) {
    if (!v[k].is_number() || !std::isfinite(v[k].get<double>()))
      throw std::invalid_argument(name + ": field \"" + key + "\": expected an array of 3 finite numbers");
    out[k] = v[k].get<float>();
  }
}

}  // namespace

Camera Camera::look_at(const float eye[3], const float target[3], const float up[3], float fov_deg, int width,
                       int height) {
  check_size(width, height, "look_at");
  if (!(fov_deg > 0 && fov_deg < 179))
    throw std::invalid_argument("look_at: fov_deg " + std::to_string(fov_deg) + ": expected a value in (0, 179)");
  float back[3] = {eye[0] - target[0], eye[1] - target[1], eye[2] - target[2]};  // camera +Z
  const float dist = std::sqrt(back[0] * back[0] + back[1] * back[1] + back[2] * back[2]);
  if (!(dist > 1e-6f)) throw std::invalid_argument("look_at: eye and target coincide");
  normalize(back);
  float x[3], y[3];
  cross(up, back, x);
  const float nx = std::sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
  if (!(nx > 1e-6f)) throw std::invalid_argument("look_at: up is parallel to the viewing direction");
  normalize(x);
  cross(back, x, y);
  Camera c;
  c.width = width;
  c.height = height;
  c.fx = c.fy = 0.5f * float(std::max(width, height)) / std::tan(0.5f * fov_deg * kPi / 180);
  c.cx = 0.5f * float(width);
  c.cy = 0.5f * float(height);
  set_pose(c, x, y, back, eye);
  return c;
}

Camera Camera::from_blender(const float location[3], const float rotation_euler[3], float lens_mm, float sensor_mm,
                            int width, int height) {
  check_size(width, height, "blender camera");
  if (!(lens_mm > 0) || !(sensor_mm > 0) || !std::isfinite(lens_mm) || !std::isfinite(sensor_mm))
    throw std::invalid_argument("blender camera: lens_mm and sensor_mm: expected positive numbers");
  // Blender XYZ Euler: the object's rotation matrix is Rz * Ry * Rx (camera-to-world); its columns are
  // the camera axes in the world, which become the rows of the world-to-camera rotation.
  const float cx = std::cos(rotation_euler[0]), sx = std::sin(rotation_euler[0]);
  const float cy = std::cos(rotation_euler[1]), sy = std::sin(rotation_euler[1]);
  const float cz = std::cos(rotation_euler[2]), sz = std::sin(rotation_euler[2]);
  const float M[9] = {cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
                      sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
                      -sy,     cy * sx,                cy * cx};
  const float ax[3] = {M[0], M[3], M[6]}, ay[3] = {M[1], M[4], M[7]}, az[3] = {M[2], M[5], M[8]};
  Camera c;
  c.width = width;
  c.height = height;
  c.fx = c.fy = lens_mm / sensor_mm * float(std::max(width, height));
  c.cx = 0.5f * float(width);
  c.cy = 0.5f * float(height);
  set_pose(c, ax, ay, az, location);
  return c;
}

void Camera::centre(float out[3]) const {
  for (int k = 0; k < 3; ++k) out[k] = -(R[k] * t[0] + R[3 + k] * t[1] + R[6 + k] * t[2]);
}

void Camera::forward(float out[3]) const {
  for (int k = 0; k < 3; ++k) out[k] = -R[6 + k];
}

bool Camera::project(const float X[3], float uv[2], float* depth, float J[6]) const {
  const float c0 = R[0] * X[0] + R[1] * X[1] + R[2] * X[2] + t[0];
  const float c1 = R[3] * X[0] + R[4] * X[1] + R[5] * X[2] + t[1];
  const float c2 = R[6] * X[0] + R[7] * X[1] + R[8] * X[2] + t[2];
  const float d = -c2;
  if (!(d >= near)) return false;
  const float inv = 1.0f / d;
  uv[0] = cx + fx * c0 * inv;
  uv[1] = cy - fy * c1 * inv;
  if (depth) *depth = d;
  if (J) {
    // d(u,v)/dc = [[fx/d, 0, fx c0/d^2], [0, -fy/d, -fy c1/d^2]] (dd/dc2 = -1), then times R.
    const float a0 = fx * inv, a2 = fx * c0 * inv * inv;
    const float b1 = -fy * inv, b2 = -fy * c1 * inv * inv;
    for (int k = 0; k < 3; ++k) {
      J[k] = a0 * R[k] + a2 * R[6 + k];
      J[3 + k] = b1 * R[3 + k] + b2 * R[6 + k];
    }
  }
  return true;
}

void Camera::validate(const std::string& what) const {
  check_size(width, height, what);
  auto bad = [](float v) { return !std::isfinite(v); };
  if (bad(fx) || bad(fy) || !(fx > 0) || !(fy > 0))
    throw std::invalid_argument(what + ": fx, fy: expected positive focal lengths in pixels");
  if (bad(cx) || bad(cy)) throw std::invalid_argument(what + ": cx, cy: expected finite numbers");
  for (int k = 0; k < 3; ++k)
    if (bad(t[k])) throw std::invalid_argument(what + ": translation: expected finite numbers");
  for (int r = 0; r < 3; ++r)
    for (int s = 0; s < 3; ++s) {
      float dot = 0;
      for (int k = 0; k < 3; ++k) dot += R[3 * r + k] * R[3 * s + k];
      if (!(std::fabs(dot - (r == s ? 1.f : 0.f)) < 1e-3f))
        throw std::invalid_argument(what + ": rotation: expected an orthonormal 3x3 matrix (rows " +
                                    std::to_string(r) + ", " + std::to_string(s) + " have dot " +
                                    std::to_string(dot) + ")");
    }
  const float det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
                    R[2] * (R[3] * R[7] - R[4] * R[6]);
  if (!(det > 0)) throw std::invalid_argument(what + ": rotation: expected determinant +1 (a reflection was given)");
  if (!(near > 0)) throw std::invalid_argument(what + ": near: expected a positive distance");
}

Camera camera_from_json(const std::string& text, const std::string& name) {
  Json j;
  try {
    j = Json::parse(text);
  } catch (const std::exception& e) {
    throw std::invalid_argument(name + ": not valid JSON (" + e.what() + ")");
  }
  if (!j.is_object()) throw std::invalid_argument(name + ": expected a JSON object");
  static const std::set<std::string> known = {"width", "height", "fx", "fy", "cx", "cy", "fov_deg", "lens_mm",
                                              "sensor_mm", "rotation", "translation", "location", "look_at", "up",
                                              "rotation_euler", "near", "comment"};
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!known.count(it.key()))
      throw std::invalid_argument(name + ": unknown field \"" + it.key() +
                                  "\" (expected width height fx fy cx cy | fov_deg | lens_mm sensor_mm, and "
                                  "rotation translation | location look_at [up] | location rotation_euler)");
  Camera c;
  c.width = integer(j, "width", name);
  c.height = integer(j, "height", name);
  const float big = float(std::max(c.width, c.height));
  // Intrinsics.
  const int n_intr = int(j.contains("fx")) + int(j.contains("fov_deg")) + int(j.contains("lens_mm"));
  if (n_intr != 1)
    throw std::invalid_argument(name + ": expected exactly one of \"fx\" (with fy cx cy), \"fov_deg\" or \"lens_mm\"");
  c.cx = 0.5f * float(c.width);
  c.cy = 0.5f * float(c.height);
  if (j.contains("fx")) {
    for (const char* k : {"fy", "cx", "cy"})
      if (!j.contains(k)) throw std::invalid_argument(name + ": field \"fx\" given without \"" + k + "\"");
    c.fx = number(j, "fx", name);
    c.fy = number(j, "fy", name);
    c.cx = number(j, "cx", name);
    c.cy = number(j, "cy", name);
    if (!(c.fx > 0) || !(c.fy > 0)) throw std::invalid_argument(name + ": fields \"fx\", \"fy\": expected positive pixels");
  } else if (j.contains("fov_deg")) {
    const float fov = number(j, "fov_deg", name);
    if (!(fov > 0 && fov < 179)) throw std::invalid_argument(name + ": field \"fov_deg\": expected a value in (0, 179)");
    c.fx = c.fy = 0.5f * big / std::tan(0.5f * fov * kPi / 180);
  } else {
    const float lens = number(j, "lens_mm", name);
    const float sensor = j.contains("sensor_mm") ? number(j, "sensor_mm", name) : 36.0f;
    if (!(lens > 0)) throw std::invalid_argument(name + ": field \"lens_mm\": expected a positive number");
    if (!(sensor > 0)) throw std::invalid_argument(name + ": field \"sensor_mm\": expected a positive number");
    c.fx = c.fy = lens / sensor * big;
  }
  if (j.contains("sensor_mm") && !j.contains("lens_mm"))
    throw std::invalid_argument(name + ": field \"sensor_mm\" needs \"lens_mm\"");
  // Pose.
  const bool explicit_pose = j.contains("rotation");
  const bool lookat = j.contains("look_at");
  const bool euler = j.contains("rotation_euler");
  if (int(explicit_pose) + int(lookat) + int(euler) != 1)
    throw std::invalid_argument(name + ": expected exactly one of \"rotation\" (with translation), \"look_at\" or "
                                "\"rotation_euler\" (both with location)");
  if (explicit_pose) {
    if (!j.contains("translation")) throw std::invalid_argument(name + ": field \"rotation\" given without \"translation\"");
    const Json& r = j.at("rotation");
    if (!r.is_array() || r.size() != 3)
      throw std::invalid_argument(name + ": field \"rotation\": expected 3 rows of 3 numbers");
    for (int row = 0; row < 3; ++row) {
      if (!r[row].is_array() || r[row].size() != 3)
        throw std::invalid_argument(name + ": field \"rotation\": expected 3 rows of 3 numbers");
      for (int k = 0; k < 3; ++k) {
        if (!r[row][k].is_number()) throw std::invalid_argument(name + ": field \"rotation\": expected numbers");
        c.R[3 * row + k] = r[row][k].get<float>();
      }
    }
    vec3(j, "translation", name, c.t);
  } else {
    if (!j.contains("location")) throw std::invalid_argument(name + ": missing field \"location\" (camera position, m)");
    float loc[3];
    vec3(j, "location", name, loc);
    if (lookat) {
      float target[3], up[3] = {0, 0, 1};
      vec3(j, "look_at", name, target);
      if (j.contains("up")) vec3(j, "up", name, up);
      try {
        const Camera p = Camera::look_at(loc, target, up, 60, c.width, c.height);
        std::copy(p.R, p.R + 9, c.R);
        std::copy(p.t, p.t + 3, c.t);
      } catch (const std::invalid_argument& e) {
        throw std::invalid_argument(name + ": " + e.what());
      }
    } else {
      float eul[3];
      vec3(j, "rotation_euler", name, eul);
      const Camera p = Camera::from_blender(loc, eul, 50, 36, c.width, c.height);
      std::copy(p.R, p.R + 9, c.R);
      std::copy(p.t, p.t + 3, c.t);
    }
  }
  if (j.contains("up") && !lookat) throw std::invalid_argument(name + ": field \"up\" needs \"look_at\"");
  if (j.contains("near")) c.near = number(j, "near", name);
  c.validate(name);
  return c;
}

std::string camera_to_json(const Camera& c) {
  Json j;
  j["width"] = c.width;
  j["height"] = c.height;
  j["fx"] = c.fx;
  j["fy"] = c.fy;
  j["cx"] = c.cx;
  j["cy"] = c.cy;
  j["rotation"] = {{c.R[0], c.R[1], c.R[2]}, {c.R[3], c.R[4], c.R[5]}, {c.R[6], c.R[7], c.R[8]}};
  j["translation"] = {c.t[0], c.t[1], c.t[2]};
  j["near"] = c.near;
  float o[3];
  c.centre(o);
  j["comment"] = "world-to-camera pose, Blender camera axes (looks along -Z, +Y up); pixels from the top-left, "
                 "y down; camera centre " + std::to_string(o[0]) + " " + std::to_string(o[1]) + " " +
                 std::to_string(o[2]) + " m";
  return j.dump(2) + "\n";
}

Camera read_camera(const std::string& path) {
  return camera_from_json(read_file(path, size_t(1) << 20, "camera file"), path);
}

void write_camera(const std::string& path, const Camera& camera) {
  camera.validate(path);
  write_file_atomic(path, camera_to_json(camera));
}

void check_in_view(const Camera& camera, const float lo[3], const float hi[3], const std::string& what) {
  camera.validate(what);
  const float centre[3] = {0.5f * (lo[0] + hi[0]), 0.5f * (lo[1] + hi[1]), 0.5f * (lo[2] + hi[2])};
  float uv[2], depth;
  if (!camera.project(centre, uv, &depth)) {
    float eye[3], fwd[3];
    camera.centre(eye);
    camera.forward(fwd);
    std::ostringstream os;
    os << what << ": the camera looks away from the head (head centre " << centre[0] << " " << centre[1] << " "
       << centre[2] << " m is behind the camera at " << eye[0] << " " << eye[1] << " " << eye[2]
       << " m, viewing direction " << fwd[0] << " " << fwd[1] << " " << fwd[2] << ")";
    throw std::invalid_argument(os.str());
  }
  // Bounding box of the projected corners (those in front); the head must overlap the image.
  float umin = std::numeric_limits<float>::max(), vmin = umin, umax = -umin, vmax = -umin;
  for (int k = 0; k < 8; ++k) {
    const float p[3] = {(k & 1) ? hi[0] : lo[0], (k & 2) ? hi[1] : lo[1], (k & 4) ? hi[2] : lo[2]};
    if (!camera.project(p, uv)) continue;
    umin = std::min(umin, uv[0]); umax = std::max(umax, uv[0]);
    vmin = std::min(vmin, uv[1]); vmax = std::max(vmax, uv[1]);
  }
  if (umax < 0 || vmax < 0 || umin > float(camera.width) || vmin > float(camera.height)) {
    std::ostringstream os;
    os << what << ": the head is outside the image (it projects to u [" << umin << ", " << umax << "], v [" << vmin
       << ", " << vmax << "] px, image " << camera.width << "x" << camera.height << ")";
    throw std::invalid_argument(os.str());
  }
}

}  // namespace perm::fit
