// Gabor orientation map by FFT: one forward transform of the padded image, one inverse per filter
// (filters built directly in the frequency domain), OpenMP over filters.
#include "perm/fit/orientation.h"
#include "perm/file.h"

#include <fftw3.h>

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstdio>
#include <fstream>
#include <mutex>
#include <stdexcept>

#include "perm/memory.h"

namespace perm::fit {
namespace {

constexpr double kPi = 3.14159265358979323846;

std::mutex& planner_mutex() {  // FFTW's planner is not thread-safe
  static std::mutex m;
  return m;
}

int smooth_size(int n) {  // next 2^a 3^b 5^c >= n (fast FFT sizes)
  for (int m = n;; ++m) {
    int r = m;
    for (int p : {2, 3, 5})
      while (r % p == 0) r /= p;
    if (r == 1) return m;
  }
}

struct FftBuf {
  fftwf_complex* p = nullptr;
  explicit FftBuf(size_t n) : p(fftwf_alloc_complex(n)) {
    if (!p) throw std::runtime_error("orientation_map: out of memory");
  }
  ~FftBuf() { fftwf_free(p); }
  FftBuf(const FftBuf&) = delete;
  FftBuf& operator=(const FftBuf&) = delete;
};

// Sum over scales of the Gabor energy, #K*H*W (orientation-major).
std::vector<float> responses(const std::vector<float>& grey, int W, int H, const OrientationOptions& o) {
  const int K = o.orientations;
  float lmax = 0;
  for (float l : o.wavelengths) lmax = std::max(lmax, l);
  const int m = int(std::ceil(3 * std::max(o.along_ratio, o.across_ratio) * lmax));
  const int Wp = smooth_size(W + 2 * m), Hp = smooth_size(H + 2 * m);
  const size_t n = size_t(Wp) * Hp;
  FftBuf spec(n);
  fftwf_plan fwd, inv;
  {
    FftBuf tmp(n);
    std::lock_guard<std::mutex> lock(planner_mutex());
    fwd = fftwf_plan_dft_2d(Hp, Wp, spec.p, spec.p, FFTW_FORWARD, FFTW_ESTIMATE);
    inv = fftwf_plan_dft_2d(Hp, Wp, tmp.p, tmp.p, FFTW_BACKWARD, FFTW_ESTIMATE);
  }
  // Edge-replicated padding (the image sits at offset (m, m)), mean removed.
  double mean = 0;
  for (float v : grey) mean += v;
  mean /= double(grey.size());
  for (int y = 0; y < Hp; ++y)
    for (int x = 0; x < Wp; ++x) {
      const int sx = std::clamp(x - m, 0, W - 1), sy = std::clamp(y - m, 0, H - 1);
      spec.p[size_t(y) * Wp + x][0] = float(grey[size_t(sy) * W + sx] - mean);
      spec.p[size_t(y) * Wp + x][1] = 0;
    }
  fftwf_execute(fwd);
  std::vector<float> out;  // 32 MB at 512^2: huge pages before the first touch (perm/memory.h)
  reserve_huge(out, size_t(K) * W * H);
  out.assign(size_t(K) * W * H, 0.0f);
  const int S = int(o.wavelengths.size());
  const float norm = 1.0f / float(n);
  // Scales one after the other, orientations in parallel: each orientation owns its slot, so the sum
  // over scales runs in a fixed order (deterministic).
  for (int s = 0; s < S; ++s) {
#pragma omp parallel if (size_t(W) * H > 65536)
    {
      FftBuf buf(n);
#pragma omp for schedule(dynamic, 1)
      for (int k = 0; k < K; ++k) {
        const double theta = kPi * k / K, lam = o.wavelengths[size_t(s)];
        const double ca = std::cos(theta), sa = std::sin(theta);
        const double sig_a = o.along_ratio * lam, sig_c = o.across_ratio * lam, f0 = 1.0 / lam;
        // The filter is negligible (exp(-12)) outside a box around its centre frequency f0 (-sin, cos).
        const double kx0 = -f0 * sa, ky0 = f0 * ca, reach = std::sqrt(12.0 / (2 * kPi * kPi)) / std::min(sig_a, sig_c);
        for (int y = 0; y < Hp; ++y) {
          const double ky = double(y < (Hp + 1) / 2 ? y : y - Hp) / Hp;  // cycles per pixel
          for (int x = 0; x < Wp; ++x) {
            const double kx = double(x < (Wp + 1) / 2 ? x : x - Wp) / Wp;
            const size_t i = size_t(y) * Wp + x;
            if (std::fabs(kx - kx0) > reach || std::fabs(ky - ky0) > reach) {
              buf.p[i][0] = buf.p[i][1] = 0;
              continue;
            }
            const double ka = kx * ca + ky * sa, kc = -kx * sa + ky * ca - f0;
            const double e = 2 * kPi * kPi * (sig_a * sig_a * ka * ka + sig_c * sig_c * kc * kc);
            const float g = e > 12 ? 0.0f : float(std::exp(-e));
            buf.p[i][0] = spec.p[i][0] * g;
            buf.p[i][1] = spec.p[i][1] * g;
          }
        }
        fftwf_execute_dft(inv, buf.p, buf.p);
        float* dst = &out[size_t(k) * W * H];
        for (int y = 0; y < H; ++y)
          for (int x = 0; x < W; ++x) {
            const fftwf_complex& c = buf.p[size_t(y + m) * Wp + (x + m)];
            dst[size_t(y) * W + x] += std::sqrt(c[0] * c[0] + c[1] * c[1]) * norm;
          }
      }
    }
  }
  {
    std::lock_guard<std::mutex> lock(planner_mutex());
    fftwf_destroy_plan(fwd);
    fftwf_destroy_plan(inv);
  }
  return out;
}

OrientationMap estimate(const std::vector<float>& F, int W, int H, int K) {
  OrientationMap map;
  map.width = W;
  map.height = H;
  const size_t np = size_t(W) * H;
  map.phi.resize(np);
  map.confidence.resize(np);
  std::vector<float> peak(np);
  std::vector<int> arg(np);
  double mean_peak = 0;
#pragma omp parallel for reduction(+ : mean_peak) schedule(static) if (np > 65536)
  for (long long p = 0; p < (long long)np; ++p) {
    int best = 0;
    float fb = F[size_t(p)];
    for (int k = 1; k < K; ++k)
      if (F[size_t(k) * np + p] > fb) { fb = F[size_t(k) * np + p]; best = k; }
    arg[p] = best;
    peak[p] = fb;
    mean_peak += fb;
  }
  const float e = float(0.1 * mean_peak / double(np)) + 1e-12f;
#pragma omp parallel for schedule(static) if (np > 65536)
  for (long long p = 0; p < (long long)np; ++p) {
    const int b = arg[p];
    const float fm = F[size_t((b + K - 1) % K) * np + p], f0 = peak[p], fp = F[size_t((b + 1) % K) * np + p];
    const float den = fm - 2 * f0 + fp;
    float off = den < 0 ? 0.5f * (fm - fp) / den : 0.0f;  // parabola vertex, in bins
    off = std::clamp(off, -0.5f, 0.5f);
    double phi = kPi * (b + off) / K;
    if (phi < 0) phi += kPi;
    if (phi >= kPi) phi -= kPi;
    map.phi[p] = float(phi);
    double num = 0, dsum = 0;
    for (int k = 0; k < K; ++k) {
      double d = std::fabs(kPi * k / K - phi);
      d = std::min(d, kPi - d);
      const double df = double(f0) - F[size_t(k) * np + p];
      num += d * d * df * df;
      dsum += d * d;
    }
    map.confidence[p] = std::clamp(float(std::sqrt(num / dsum) / (double(f0) + e)), 0.0f, 1.0f);
  }
  return map;
}

// One refinement step: confidence-weighted Gaussian smoothing (sigma px) of the doubled-angle field
// c (cos 2phi, sin 2phi); the new confidence is the coherence |sum c e^{2i phi}| / sum c of the neighbourhood
// times the old confidence (isolated, inconsistent directions lose confidence; consistent ones keep it).
void blur(std::vector<float>& img, int W, int H, float sigma) {
  const int r = std::max(1, int(std::ceil(3 * sigma)));
  std::vector<float> k(size_t(2 * r + 1));
  float sum = 0;
  for (int i = -r; i <= r; ++i) sum += k[size_t(i + r)] = std::exp(-0.5f * float(i * i) / (sigma * sigma));
  for (float& v : k) v /= sum;
  std::vector<float> tmp(img.size());
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      float a = 0;
      for (int i = -r; i <= r; ++i) a += k[size_t(i + r)] * img[size_t(y) * W + std::clamp(x + i, 0, W - 1)];
      tmp[size_t(y) * W + x] = a;
    }
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      float a = 0;
      for (int i = -r; i <= r; ++i) a += k[size_t(i + r)] * tmp[size_t(std::clamp(y + i, 0, H - 1)) * W + x];
      img[size_t(y) * W + x] = a;
    }
}

void refine(OrientationMap& m, float sigma) {
  const size_t np = m.phi.size();
  std::vector<float> vx(np), vy(np), w = m.confidence;
  for (size_t p = 0; p < np; ++p) {
    vx[p] = m.confidence[p] * std::cos(2 * m.phi[p]);
    vy[p] = m.confidence[p] * std::sin(2 * m.phi[p]);
  }
  blur(vx, m.width, m.height, sigma);
  blur(vy, m.width, m.height, sigma);
  blur(w, m.width, m.height, sigma);
  for (size_t p = 0; p < np; ++p) {
    double phi = 0.5 * std::atan2(vy[p], vx[p]);
    if (phi < 0) phi += kPi;
    if (phi >= kPi) phi -= kPi;
    m.phi[p] = float(phi);
    const float coherence = std::sqrt(vx[p] * vx[p] + vy[p] * vy[p]) / (w[p] + 1e-12f);
    m.confidence[p] = std::clamp(m.confidence[p] * coherence, 0.0f, 1.0f);
  }
}

void hsv_to_rgb(float h, float s, float v, uint8_t* rgb) {
  h = h - std::floor(h);
  const float c = v * s, x = c * (1 - std::fabs(std::fmod(h * 6, 2.0f) - 1)), mm = v - c;
  float r = 0, g = 0, b = 0;
  const int i = int(h * 6) % 6;
  if (i == 0) { r = c; g = x; } else if (i == 1) { r = x; g = c; } else if (i == 2) { g = c; b = x; }
  else if (i == 3) { g = x; b = c; } else if (i == 4) { r = x; b = c; } else { r = c; b = x; }
  rgb[0] = uint8_t(std::lround(255 * std::clamp(r + mm, 0.f, 1.f)));
  rgb[1] = uint8_t(std::lround(255 * std::clamp(g + mm, 0.f, 1.f)));
  rgb[2] = uint8_t(std::lround(255 * std::clamp(b + mm, 0.f, 1.f)));
}

}  // namespace

OrientationMap orientation_map(const std::vector<float>& grey, int W, int H, const OrientationOptions& o) {
  if (W < 1 || H < 1 || W > 8192 || H > 8192)
    throw std::invalid_argument("orientation_map: image size " + std::to_string(W) + "x" + std::to_string(H) +
                                ": expected 1..8192 pixels per side");
  if (grey.size() != size_t(W) * H)
    throw std::invalid_argument("orientation_map: expected " + std::to_string(size_t(W) * H) + " grey values, got " +
                                std::to_string(grey.size()));
  if (o.orientations < 4 || o.orientations > 360)
    throw std::invalid_argument("orientation_map: orientations: expected 4..360");
  if (o.wavelengths.empty() || o.wavelengths.size() > 8)
    throw std::invalid_argument("orientation_map: wavelengths: expected 1..8 scales");
  for (float l : o.wavelengths)
    if (!(l >= 2 && l <= 256)) throw std::invalid_argument("orientation_map: wavelengths: expected values in [2, 256] px");
  if (!(o.along_ratio >= 0.1f && o.along_ratio <= 4) || !(o.across_ratio >= 0.1f && o.across_ratio <= 4))
    throw std::invalid_argument("orientation_map: along_ratio, across_ratio: expected [0.1, 4]");
  if (o.iterations < 1 || o.iterations > 10) throw std::invalid_argument("orientation_map: iterations: expected 1..10");
  for (float v : grey)
    if (!std::isfinite(v)) throw std::invalid_argument("orientation_map: non-finite grey value");
  OrientationMap map = estimate(responses(grey, W, H, o), W, H, o.orientations);
  for (int it = 1; it < o.iterations; ++it) refine(map, 0.5f * *std::min_element(o.wavelengths.begin(), o.wavelengths.end()));
  return map;
}

std::vector<float> grey_of(const Image& img) {
  if (img.width < 1 || img.height < 1 || img.channels < 1 || img.channels > 4 ||
      img.pixels.size() != size_t(img.width) * img.height * img.channels)
    throw std::invalid_argument("grey_of: inconsistent image");
  const size_t np = size_t(img.width) * img.height;
  std::vector<float> g(np);
  const int c = img.channels;
  for (size_t p = 0; p < np; ++p) {
    const uint8_t* px = &img.pixels[p * c];
    g[p] = (c >= 3 ? 0.2126f * px[0] + 0.7152f * px[1] + 0.0722f * px[2] : float(px[0])) / 255.0f;
  }
  return g;
}

Image orientation_image(const OrientationMap& map, const std::vector<float>* mask) {
  const size_t np = size_t(map.width) * map.height;
  if (map.phi.size() != np || map.confidence.size() != np || (mask && mask->size() != np))
    throw std::invalid_argument("orientation_image: inconsistent map or mask size");
  Image img;
  img.width = map.width;
  img.height = map.height;
  img.channels = 3;
  img.pixels.resize(3 * np);
  for (size_t p = 0; p < np; ++p)
    hsv_to_rgb(float(map.phi[p] / kPi), 1.0f, map.confidence[p] * (mask ? (*mask)[p] : 1.0f), &img.pixels[3 * p]);
  return img;
}

Image orientation_image(const std::vector<float>& v, const std::vector<float>& alpha, int W, int H) {
  const size_t np = size_t(W) * H;
  if (W < 1 || H < 1 || v.size() != 2 * np || alpha.size() != np)
    throw std::invalid_argument("orientation_image: expected vectors #H*W*2 and alpha #H*W");
  Image img;
  img.width = W;
  img.height = H;
  img.channels = 3;
  img.pixels.resize(3 * np);
  for (size_t p = 0; p < np; ++p) {
    const float len = std::sqrt(v[2 * p] * v[2 * p] + v[2 * p + 1] * v[2 * p + 1]);
    double h = std::atan2(v[2 * p + 1], v[2 * p]) / (2 * kPi);  // = phi / pi
    if (h < 0) h += 1;
    hsv_to_rgb(float(h), 1.0f, std::min(1.0f, len) * alpha[p], &img.pixels[3 * p]);
  }
  return img;
}

void write_orientation_npy(const std::string& path, const OrientationMap& map) {
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (" + std::to_string(map.height) + ", " +
                       std::to_string(map.width) + ", 2), }";
  while ((10 + header.size() + 1) % 64 != 0) header += ' ';
  header += '\n';
  AtomicFile f(path);
  f.write("\x93NUMPY\x01\x00", 8);
  const uint16_t len = uint16_t(header.size());
  const char lb[2] = {char(len & 0xff), char(len >> 8)};
  f.write(lb, 2);
  f.write(header);
  std::vector<float> data(2 * map.phi.size());
  for (size_t p = 0; p < map.phi.size(); ++p) { data[2 * p] = map.phi[p]; data[2 * p + 1] = map.confidence[p]; }
  f.write(data.data(), data.size() * sizeof(float));
  f.commit();
}

}  // namespace perm::fit
