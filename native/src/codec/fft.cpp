// Length-99 orthonormal real FFT of the root-relative points, in the [50, 6] feature layout (§2.2).
#include <fftw3.h>

#include <cmath>
#include <mutex>

#include "perm/codec.h"

namespace perm {

namespace {

// FFTW's planner is not thread-safe; every plan in the process should be made under one lock. The two
// plans are made once and then only executed (fftwf_execute_dft_* on other arrays is thread-safe).
std::mutex& fftw_planner_mutex() {
  static std::mutex m;
  return m;
}

struct Plans {
  fftwf_plan r2c = nullptr;  // 3 interleaved real signals of length 99 -> 3 interleaved 50-bin spectra
  fftwf_plan c2r = nullptr;  // the inverse (unnormalised)
};

const Plans& plans() {
  static const Plans p = [] {
    std::lock_guard<std::mutex> lock(fftw_planner_mutex());
    Plans q;
    const int n[1] = {kFreqLength};
    float* re = fftwf_alloc_real(kSpatialSize);
    fftwf_complex* cx = fftwf_alloc_complex(kFreqBins * 3);
    // UNALIGNED: the plans are executed on caller buffers of any alignment.
    const unsigned flags = FFTW_ESTIMATE | FFTW_UNALIGNED;
    q.r2c = fftwf_plan_many_dft_r2c(1, n, 3, re, nullptr, 3, 1, cx, nullptr, 3, 1, flags);
    q.c2r = fftwf_plan_many_dft_c2r(1, n, 3, cx, nullptr, 3, 1, re, nullptr, 3, 1, flags);
    fftwf_free(re);
    fftwf_free(cx);
    return q;
  }();
  return p;
}

const float kOrtho = float(1.0 / std::sqrt(double(kFreqLength)));

}  // namespace

void strand_features(const float* rel, float* feature) {
  float in[kSpatialSize];
  fftwf_complex out[kFreqBins * 3];
  for (int i = 0; i < kSpatialSize; ++i) in[i] = rel[i];
  fftwf_execute_dft_r2c(plans().r2c, in, out);
  for (int f = 0; f < kFreqBins; ++f)
    for (int a = 0; a < 3; ++a) {
      feature[kFeatureCols * f + a] = out[3 * f + a][0] * kOrtho;
      feature[kFeatureCols * f + 3 + a] = out[3 * f + a][1] * kOrtho;
    }
  // Im X_0 of a real signal is 0 by definition; make it exactly 0 whatever the FFT's rounding.
  feature[3] = feature[4] = feature[5] = 0.0f;
}

void strand_from_features(const float* feature, float* rel) {
  fftwf_complex in[kFreqBins * 3];
  float out[kSpatialSize];
  for (int f = 0; f < kFreqBins; ++f)
    for (int a = 0; a < 3; ++a) {
      in[3 * f + a][0] = feature[kFeatureCols * f + a];
      in[3 * f + a][1] = f == 0 ? 0.0f : feature[kFeatureCols * f + 3 + a];
    }
  fftwf_execute_dft_c2r(plans().c2r, in, out);
  for (int i = 0; i < kSpatialSize; ++i) rel[i] = out[i] * kOrtho;
}

}  // namespace perm
