// Named frames and the transforms between them (see perm/io.h).
#include <algorithm>
#include <cctype>
#include <cmath>
#include <stdexcept>

#include "perm/io.h"

namespace perm {
namespace {

// R and scale taking a point of frame f into ours (blender): p_b = scale * R * p_f.
void to_blender(Frame f, int r[9], double& scale) {
  static const int kIdentity[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  // +Y up / face +Z  ->  +Z up / face -Y:  (x, y, z) -> (x, -z, y), a rotation of +90 degrees about x.
  static const int kYUpToZUp[9] = {1, 0, 0, 0, 0, -1, 0, 1, 0};
  switch (f) {
    case Frame::Blender: std::copy_n(kIdentity, 9, r); scale = 1.0; return;
    case Frame::Perm: std::copy_n(kYUpToZUp, 9, r); scale = 0.01; return;  // cm -> m
    case Frame::Usc: std::copy_n(kYUpToZUp, 9, r); scale = 1.0; return;
  }
  std::copy_n(kIdentity, 9, r);
  scale = 1.0;
}

}  // namespace

Frame frame_from_name(const std::string& name) {
  std::string n = name;
  std::transform(n.begin(), n.end(), n.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  if (n == "blender" || n == "ours") return Frame::Blender;
  if (n == "perm") return Frame::Perm;
  if (n == "usc" || n == "usc-hairsalon") return Frame::Usc;
  throw std::invalid_argument("unknown frame '" + name + "' (expected blender, perm or usc)");
}

const char* frame_name(Frame f) {
  switch (f) {
    case Frame::Blender: return "blender";
    case Frame::Perm: return "perm";
    case Frame::Usc: return "usc";
  }
  return "?";
}

FrameTransform frame_transform(Frame src, Frame dst) {
  int a[9], b[9];
  double sa, sb;
  to_blender(src, a, sa);
  to_blender(dst, b, sb);
  // dst <- blender is the inverse = transpose of b; compose bT * a.
  FrameTransform t;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      int v = 0;
      for (int k = 0; k < 3; ++k) v += b[3 * k + i] * a[3 * k + j];
      t.rotation[3 * i + j] = float(v);
    }
  // Ratio of the two unit scales: exactly 100, 0.01 or 1 for our frames (1 / 0.01 in double is 100).
  t.scale = sa / sb;
  return t;
}

void convert_frame(float* xyz, size_t count, Frame src, Frame dst, bool directions) {
  if (src == dst) return;
  const FrameTransform t = frame_transform(src, dst);
  const double s = directions ? 1.0 : t.scale;
  const float* R = t.rotation;
  // R is a signed permutation, so the rotation itself is exact; the scale is applied in double so that
  // cm -> m gives the correctly rounded x / 100.
  const bool div = s < 1.0;  // dividing by 100 is exact-rounded where multiplying by 0.01 is not
  const double inv = 1.0 / s;
  #pragma omp parallel for schedule(static) if (count > 65536)
  for (long long i = 0; i < (long long)count; ++i) {
    float* p = xyz + 3 * i;
    const double x = p[0], y = p[1], z = p[2];
    double q[3];
    for (int r = 0; r < 3; ++r) q[r] = R[3 * r] * x + R[3 * r + 1] * y + R[3 * r + 2] * z;
    for (int r = 0; r < 3; ++r) p[r] = float(div ? q[r] / std::round(inv) : q[r] * s);
  }
}

void convert_frame(Strands& strands, Frame src, Frame dst) {
  convert_frame(strands.points.data(), strands.points.size() / 3, src, dst, false);
}

void convert_frame(RootSet& roots, Frame src, Frame dst) {
  convert_frame(roots.positions.data(), roots.positions.size() / 3, src, dst, false);
  convert_frame(roots.normals.data(), roots.normals.size() / 3, src, dst, true);
}

}  // namespace perm
