// nn operators: forward against naive loop references written here, backward against central differences.
#include <gtest/gtest.h>
#include <omp.h>

#include <cmath>
#include <cstring>
#include <stdexcept>

#include "test_nn_util.h"
#include "perm/nn/ops.h"

using namespace perm::nn;
using nn_test::check_grad;
using nn_test::randn;
using nn_test::naive_conv;

namespace {

struct ConvCase {
  int cin, cout, h, w, k, s, p;
  bool bias;
};

}  // namespace

TEST(NnConv, ForwardMatchesNaiveLoops) {
  Rng rng(1);
  for (ConvCase c : {ConvCase{3, 5, 7, 6, 3, 1, 1, true}, ConvCase{4, 3, 5, 5, 1, 1, 0, false},
                     ConvCase{3, 4, 8, 7, 3, 2, 1, true}, ConvCase{2, 3, 6, 6, 1, 2, 0, false},
                     ConvCase{20, 9, 9, 9, 3, 1, 1, true}}) {
    Tensor x = randn({2, c.cin, c.h, c.w}, rng), w = randn({c.cout, c.cin, c.k, c.k}, rng);
    Tensor b = c.bias ? randn({c.cout}, rng) : Tensor();
    Tensor y = conv2d(x, w, b, c.s, c.p), ref = naive_conv(x, w, b, c.s, c.p);
    ASSERT_EQ(y.shape(), ref.shape());
    EXPECT_LT(y.max_abs_diff(ref), 1e-4f) << "conv k" << c.k << " stride " << c.s << " cin " << c.cin;
  }
}

TEST(NnConv, BackwardMatchesCentralDifferences) {
  Rng rng(2);
  for (ConvCase c : {ConvCase{3, 4, 5, 6, 3, 1, 1, true}, ConvCase{3, 2, 4, 4, 1, 1, 0, true},
                     ConvCase{2, 3, 7, 6, 3, 2, 1, false}, ConvCase{17, 3, 4, 4, 3, 1, 1, false}}) {
    Tensor x = randn({2, c.cin, c.h, c.w}, rng), w = randn({c.cout, c.cin, c.k, c.k}, rng, 0.5f);
    Tensor b = c.bias ? randn({c.cout}, rng) : Tensor();
    Tensor y = conv2d(x, w, b, c.s, c.p);
    Tensor gy = randn(y.shape(), rng);
    Tensor gw = Tensor::zeros(w.shape()), gb = c.bias ? Tensor::zeros({c.cout}) : Tensor();
    Tensor gx = conv2d_backward(gy, x, w, c.s, c.p, &gw, c.bias ? &gb : nullptr);
    auto f = [&] { return conv2d(x, w, b, c.s, c.p); };
    std::string tag = "conv k" + std::to_string(c.k) + " s" + std::to_string(c.s);
    check_grad(f, x, gx, gy, tag + " d/dx");
    check_grad(f, w, gw, gy, tag + " d/dweight");
    if (c.bias) check_grad(f, b, gb, gy, tag + " d/dbias");
  }
}

TEST(NnConv, TransposedConvMatchesScatterDefinitionAndGradients) {
  Rng rng(3);
  Tensor x = randn({2, 3, 4, 5}, rng), w = randn({4, 3, 3, 3}, rng);
  Tensor y = conv_transpose2d(x, w, 2);
  ASSERT_EQ(y.shape(), (Shape{2, 4, 9, 11}));
  Tensor ref = Tensor::zeros(y.shape());
  for (int n = 0; n < 2; ++n)
    for (int o = 0; o < 4; ++o)
      for (int i = 0; i < 3; ++i)
        for (int yy = 0; yy < 4; ++yy)
          for (int xx = 0; xx < 5; ++xx)
            for (int ky = 0; ky < 3; ++ky)
              for (int kx = 0; kx < 3; ++kx)
                ref.at({n, o, 2 * yy + ky, 2 * xx + kx}) += x.at({n, i, yy, xx}) * w.at({o, i, ky, kx});
  EXPECT_LT(y.max_abs_diff(ref), 1e-4f);
  Tensor gy = randn(y.shape(), rng), gw = Tensor::zeros(w.shape());
  Tensor gx = conv_transpose2d_backward(gy, x, w, 2, &gw);
  auto f = [&] { return conv_transpose2d(x, w, 2); };
  check_grad(f, x, gx, gy, "conv_transpose2d d/dx");
  check_grad(f, w, gw, gy, "conv_transpose2d d/dweight");
}

TEST(NnConv, SameBitsWithOneAndTwoThreads) {
  Rng rng(4);
  Tensor x = randn({2, 24, 19, 17}, rng), w = randn({16, 24, 3, 3}, rng), b = randn({16}, rng);
  int keep = omp_get_max_threads();
  Tensor y[2], gx[2], gw[2];
  for (int t = 0; t < 2; ++t) {
    omp_set_num_threads(t + 1);
    y[t] = conv2d(x, w, b, 1, 1);
    Tensor gy = y[t].clone();
    gw[t] = Tensor::zeros(w.shape());
    gx[t] = conv2d_backward(gy, x, w, 1, 1, &gw[t], nullptr);
  }
  omp_set_num_threads(keep);
  EXPECT_EQ(0, std::memcmp(y[0].data(), y[1].data(), sizeof(float) * y[0].numel())) << "forward differs";
  EXPECT_EQ(0, std::memcmp(gx[0].data(), gx[1].data(), sizeof(float) * gx[0].numel())) << "grad x differs";
  EXPECT_EQ(0, std::memcmp(gw[0].data(), gw[1].data(), sizeof(float) * gw[0].numel())) << "grad w differs";
}

TEST(NnConv, RejectsMismatchedShapes) {
  Tensor x = Tensor::zeros({1, 3, 4, 4});
  EXPECT_THROW(conv2d(x, Tensor::zeros({2, 4, 3, 3}), Tensor(), 1, 1), std::invalid_argument);
  EXPECT_THROW(conv2d(x, Tensor::zeros({2, 3, 3, 3}), Tensor::zeros({3}), 1, 1), std::invalid_argument);
  EXPECT_THROW(conv2d(x, Tensor::zeros({2, 3, 7, 7}), Tensor(), 1, 0), std::invalid_argument);
  EXPECT_THROW(conv2d(Tensor::zeros({3, 4, 4}), Tensor::zeros({2, 3, 3, 3}), Tensor(), 1, 1), std::invalid_argument);
}

// ---- FIR ---------------------------------------------------------------------------------------------------
TEST(NnFir, FilterIsNormalisedOuterProduct) {
  Tensor f = fir_filter_1331();
  EXPECT_NEAR(f.sum(), 1.0, 1e-6);
  EXPECT_FLOAT_EQ(f.at({1, 2}), 9.f / 64.f);
  EXPECT_FLOAT_EQ(f.at({0, 3}), 1.f / 64.f);
}

TEST(NnFir, Upsample2dDoublesSizeAndKeepsConstantsInside) {
  Tensor x = Tensor::full({1, 2, 5, 4}, 3.f);
  Tensor y = upsample2d(x);
  ASSERT_EQ(y.shape(), (Shape{1, 2, 10, 8}));
  for (int yy = 2; yy < 8; ++yy)
    for (int xx = 2; xx < 6; ++xx) EXPECT_NEAR(y.at({0, 1, yy, xx}), 3.f, 1e-5) << yy << "," << xx;
}

TEST(NnFir, Upfirdn2dMatchesNaiveDefinitionAndGradient) {
  Rng rng(5);
  Tensor x = randn({2, 2, 5, 4}, rng);
  Tensor f = randn({3, 4}, rng);  // asymmetric: catches a missing flip
  FirPad pad{2, 1, 1, 2};
  for (int up : {1, 2})
    for (int down : {1, 2}) {
      Tensor y = upfirdn2d(x, f, up, down, pad, 1.5f);
      // naive: zero-insert, pad, true convolution, decimate
      int H = 5 * up + pad.y0 + pad.y1, W = 4 * up + pad.x0 + pad.x1;
      int Ho = (H - 3) / down + 1, Wo = (W - 4) / down + 1;
      ASSERT_EQ(y.shape(), (Shape{2, 2, Ho, Wo}));
      for (int n = 0; n < 2; ++n)
        for (int c = 0; c < 2; ++c)
          for (int oy = 0; oy < Ho; ++oy)
            for (int ox = 0; ox < Wo; ++ox) {
              double acc = 0;
              for (int a = 0; a < 3; ++a)
                for (int b = 0; b < 4; ++b) {
                  // true convolution: out[Y] = sum_a f[a] * in[Y + (fh-1) - a]
                  int Y = oy * down + 2 - a, X = ox * down + 3 - b;
                  int uy = Y - pad.y0, ux = X - pad.x0;
                  if (uy < 0 || ux < 0 || uy >= 5 * up || ux >= 4 * up || uy % up || ux % up) continue;
                  acc += double(f.at({a, b})) * x.at({n, c, uy / up, ux / up});
                }
              EXPECT_NEAR(y.at({n, c, oy, ox}), 1.5 * acc, 1e-4) << "up " << up << " down " << down;
            }
      Tensor gy = randn(y.shape(), rng);
      Tensor gx = upfirdn2d_backward(gy, x.shape(), f, up, down, pad, 1.5f);
      check_grad([&] { return upfirdn2d(x, f, up, down, pad, 1.5f); }, x, gx, gy,
                 "upfirdn2d up " + std::to_string(up) + " down " + std::to_string(down));
    }
}

namespace {
// Shapes of the bit-for-bit FIR tests (down 1): up 1, 2, 3, pads wider than the filter, tall planes, no pad.
struct FirCase {
  int h, w, fh, fw, up;
  FirPad pad;
};
const FirCase kFirCases[] = {{5, 4, 4, 4, 2, {2, 1, 2, 1}},  {7, 9, 4, 4, 1, {1, 1, 1, 1}}, {6, 5, 3, 4, 2, {2, 1, 1, 2}},
                             {4, 7, 4, 3, 3, {0, 3, 4, 1}},  {3, 3, 4, 4, 2, {5, 0, 0, 5}}, {33, 17, 4, 4, 2, {2, 1, 2, 1}},
                             {9, 6, 4, 4, 1, {0, 0, 0, 0}}};
}  // namespace

TEST(NnFir, Upfirdn2dIsTheZeroInsertedConvolutionBitForBit) {
  // upfirdn2d's down == 1 path skips the zero taps of the zero-inserted plane (polyphase): its floats must be
  // those of the definition computed on that plane, taps in the same order (a outer, b inner).
  Rng rng(9);
  for (const FirCase& c : kFirCases) {
    Tensor x = randn({2, 3, c.h, c.w}, rng), f = randn({c.fh, c.fw}, rng);
    const Tensor y = upfirdn2d(x, f, c.up, 1, c.pad, 1.7f);
    const int hp = c.h * c.up + c.pad.y0 + c.pad.y1, wp = c.w * c.up + c.pad.x0 + c.pad.x1;
    const int ho = hp - c.fh + 1, wo = wp - c.fw + 1;
    ASSERT_EQ(y.shape(), (Shape{2, 3, ho, wo}));
    std::vector<float> plane(size_t(hp) * wp), want(size_t(ho) * wo);
    for (int pl = 0; pl < 6; ++pl) {
      std::fill(plane.begin(), plane.end(), 0.f);
      for (int iy = 0; iy < c.h; ++iy)
        for (int ix = 0; ix < c.w; ++ix)
          plane[size_t(iy * c.up + c.pad.y0) * wp + size_t(ix * c.up + c.pad.x0)] = x[pl * c.h * c.w + iy * c.w + ix];
      std::fill(want.begin(), want.end(), 0.f);
      for (int oy = 0; oy < ho; ++oy)
        for (int a = 0; a < c.fh; ++a)
          for (int b = 0; b < c.fw; ++b) {
            const float k = f[(c.fh - 1 - a) * c.fw + (c.fw - 1 - b)] * 1.7f;
            for (int ox = 0; ox < wo; ++ox) want[size_t(oy) * wo + ox] += k * plane[size_t(oy + a) * wp + ox + b];
          }
      ASSERT_EQ(0, std::memcmp(want.data(), y.data() + int64_t(pl) * ho * wo, want.size() * sizeof(float)))
          << "up " << c.up << " " << c.h << "x" << c.w << " plane " << pl;
    }
  }
}

TEST(NnFir, Upfirdn2dBackwardIsTheZeroInsertedAdjointBitForBit) {
  // upfirdn2d_backward's down == 1 path gathers what the definition scatters: c_ab * gy into the zero-inserted,
  // padded plane (oy outer, then a, b, ox), kept at the input's samples. Its floats must be those.
  Rng rng(10);
  for (const FirCase& c : kFirCases) {
    const Shape xs{2, 3, c.h, c.w};
    const int hp = c.h * c.up + c.pad.y0 + c.pad.y1, wp = c.w * c.up + c.pad.x0 + c.pad.x1;
    const int ho = hp - c.fh + 1, wo = wp - c.fw + 1;
    Tensor gy = randn({2, 3, ho, wo}, rng), f = randn({c.fh, c.fw}, rng);
    const Tensor gx = upfirdn2d_backward(gy, xs, f, c.up, 1, c.pad, 1.7f);
    ASSERT_EQ(gx.shape(), xs);
    std::vector<float> plane(size_t(hp) * wp), want(size_t(c.h) * c.w);
    for (int pl = 0; pl < 6; ++pl) {
      std::fill(plane.begin(), plane.end(), 0.f);
      for (int oy = 0; oy < ho; ++oy)
        for (int a = 0; a < c.fh; ++a)
          for (int b = 0; b < c.fw; ++b) {
            const float k = f[(c.fh - 1 - a) * c.fw + (c.fw - 1 - b)] * 1.7f;
            for (int ox = 0; ox < wo; ++ox)
              plane[size_t(oy + a) * wp + ox + b] += k * gy[int64_t(pl) * ho * wo + int64_t(oy) * wo + ox];
          }
      for (int iy = 0; iy < c.h; ++iy)
        for (int ix = 0; ix < c.w; ++ix)
          want[size_t(iy) * c.w + ix] = plane[size_t(iy * c.up + c.pad.y0) * wp + size_t(ix * c.up + c.pad.x0)];
      ASSERT_EQ(0, std::memcmp(want.data(), gx.data() + int64_t(pl) * c.h * c.w, want.size() * sizeof(float)))
          << "up " << c.up << " " << c.h << "x" << c.w << " plane " << pl;
    }
  }
}

// ---- resize and sampling ---------------------------------------------------------------------------------
TEST(NnResize, BilinearKnownValuesBothConventions) {
  // x = col + 2*row on a 2x2 grid; bilinear interpolation reproduces a linear function exactly, so the
  // expected output is col_src + 2*row_src with the documented source-coordinate maps.
  Tensor x = Tensor::from({1, 1, 2, 2}, {0, 1, 2, 3});
  Tensor ya = resize_bilinear(x, 4, 4, true);
  const float ac[4] = {0.f, 1.f / 3, 2.f / 3, 1.f};      // dst * (2-1)/(4-1)
  const float hp[4] = {0.f, 0.25f, 0.75f, 1.f};           // (dst+0.5)/2-0.5, clamped to [0,1]
  Tensor yh = resize_bilinear(x, 4, 4, false);
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) {
      EXPECT_NEAR(ya.at({0, 0, r, c}), ac[c] + 2 * ac[r], 1e-6) << "align_corners=True " << r << "," << c;
      EXPECT_NEAR(yh.at({0, 0, r, c}), hp[c] + 2 * hp[r], 1e-6) << "align_corners=False " << r << "," << c;
    }
  // 32 -> 256 half-pixel: dst 0..3 sample src 0 (clamped), dst 4 -> src 0.0625.
  Tensor ramp({1, 1, 1, 32});
  for (int i = 0; i < 32; ++i) ramp[i] = float(i);
  Tensor up = resize_bilinear(ramp, 1, 256, false);
  EXPECT_NEAR(up[3], 0.f, 1e-6);
  EXPECT_NEAR(up[4], 0.0625f, 1e-6);
  EXPECT_NEAR(up[255], 31.f, 1e-6);
}

TEST(NnResize, BilinearGradients) {
  Rng rng(6);
  Tensor x = randn({2, 2, 5, 3}, rng);
  for (bool ac : {true, false})
    for (auto sz : {std::pair<int, int>{8, 7}, std::pair<int, int>{3, 2}}) {
      Tensor y = resize_bilinear(x, sz.first, sz.second, ac);
      Tensor gy = randn(y.shape(), rng);
      Tensor gx = resize_bilinear_backward(gy, x.shape(), ac);
      check_grad([&] { return resize_bilinear(x, sz.first, sz.second, ac); }, x, gx, gy, "resize_bilinear");
    }
}

TEST(NnSample, NearestAndBilinearKnownValues) {
  // 1 x 2 x 3 x 4 texture, channel c value = 100c + 10 row + col
  Tensor t({1, 2, 3, 4});
  for (int c = 0; c < 2; ++c)
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 4; ++q) t.at({0, c, r, q}) = float(100 * c + 10 * r + q);
  // u = col/3, v = row/2 (align_corners); (0.5, 0.5) -> col 1.5, row 1
  Tensor uv = Tensor::from({1, 4, 2}, {0.f, 0.f, 1.f, 1.f, 0.5f, 0.5f, 1.2f, 0.5f});
  Tensor nb = sample_nearest(t, uv), bl = sample_bilinear(t, uv);
  ASSERT_EQ(nb.shape(), (Shape{1, 4, 2}));
  EXPECT_FLOAT_EQ(nb.at({0, 0, 0}), 0.f);
  EXPECT_FLOAT_EQ(nb.at({0, 1, 1}), 123.f);
  EXPECT_FLOAT_EQ(nb.at({0, 2, 0}), 12.f);   // col 1.5 rounds half to even -> 2
  EXPECT_FLOAT_EQ(nb.at({0, 3, 1}), 0.f);    // outside -> zeros, as grid_sample
  EXPECT_NEAR(bl.at({0, 2, 0}), 11.5f, 1e-5);
  EXPECT_NEAR(bl.at({0, 2, 1}), 111.5f, 1e-5);
  EXPECT_NEAR(bl.at({0, 1, 1}), 123.f, 1e-4);
}

TEST(NnSample, Gradients) {
  Rng rng(7);
  Tensor tex = randn({2, 3, 5, 6}, rng);
  Tensor uv({2, 7, 2});
  rng.fill_uniform(uv, 0.03f, 0.97f);
  Tensor y = sample_bilinear(tex, uv);
  Tensor gy = randn(y.shape(), rng), guv;
  Tensor gt = sample_bilinear_backward(gy, tex, uv, &guv);
  check_grad([&] { return sample_bilinear(tex, uv); }, tex, gt, gy, "sample_bilinear d/dtexture");
  check_grad([&] { return sample_bilinear(tex, uv); }, uv, guv, gy, "sample_bilinear d/duv", 1e-3, 3e-2);
  Tensor gn = sample_nearest_backward(gy, tex.shape(), uv);
  check_grad([&] { return sample_nearest(tex, uv); }, tex, gn, gy, "sample_nearest d/dtexture");
}

// ---- pooling, plumbing, StyleGAN helpers ---------------------------------------------------------------
TEST(NnPool, MaxAndAdaptiveAverage) {
  Rng rng(8);
  Tensor x = randn({2, 3, 6, 5}, rng);
  std::vector<int64_t> am;
  Tensor y = max_pool2d(x, 2, &am);
  ASSERT_EQ(y.shape(), (Shape{2, 3, 3, 2}));
  float m = std::max({x.at({1, 2, 2, 2}), x.at({1, 2, 2, 3}), x.at({1, 2, 3, 2}), x.at({1, 2, 3, 3})});
  EXPECT_FLOAT_EQ(y.at({1, 2, 1, 1}), m);
  Tensor gy = randn(y.shape(), rng);
  check_grad([&] { return max_pool2d(x, 2, nullptr); }, x, max_pool2d_backward(gy, x.shape(), am), gy, "max_pool2d",
             1e-3);
  // 8x8 -> 4x4 are 2x2 block means; 5 -> 3 uses torch bins [0,2) [1,4) [3,5)
  Tensor z = randn({1, 2, 8, 8}, rng);
  Tensor p = adaptive_avg_pool2d(z, 4, 4);
  EXPECT_NEAR(p.at({0, 1, 2, 3}),
              (z.at({0, 1, 4, 6}) + z.at({0, 1, 4, 7}) + z.at({0, 1, 5, 6}) + z.at({0, 1, 5, 7})) / 4, 1e-6);
  Tensor a = adaptive_avg_pool2d(x, 3, 3);
  EXPECT_NEAR(a.at({0, 0, 0, 1}),
              (x.at({0, 0, 0, 1}) + x.at({0, 0, 0, 2}) + x.at({0, 0, 0, 3}) + x.at({0, 0, 1, 1}) +
               x.at({0, 0, 1, 2}) + x.at({0, 0, 1, 3})) / 6,
              1e-6);
  Tensor ga = randn(a.shape(), rng);
  check_grad([&] { return adaptive_avg_pool2d(x, 3, 3); }, x, adaptive_avg_pool2d_backward(ga, x.shape()), ga,
             "adaptive_avg_pool2d");
}

TEST(NnPlumbing, ConcatSliceAdd) {
  Rng rng(9);
  Tensor a = randn({2, 3, 2, 2}, rng), b = randn({2, 1, 2, 2}, rng);
  Tensor c = concat_channels(a, b);
  ASSERT_EQ(c.shape(), (Shape{2, 4, 2, 2}));
  EXPECT_EQ(c.at({1, 3, 1, 0}), b.at({1, 0, 1, 0}));
  EXPECT_EQ(c.at({1, 2, 0, 1}), a.at({1, 2, 0, 1}));
  auto [ga, gb] = concat_channels_backward(c, 3);
  EXPECT_EQ(ga.max_abs_diff(a), 0.f);
  EXPECT_EQ(gb.max_abs_diff(b), 0.f);
  EXPECT_THROW(concat_channels(a, Tensor::zeros({2, 1, 3, 2})), std::invalid_argument);
  EXPECT_NEAR(add(a, a).at({0, 1, 1, 1}), 2 * a.at({0, 1, 1, 1}), 1e-6);
}

TEST(NnStyleGan, Normalize2ndMoment) {
  Rng rng(10);
  Tensor z = randn({3, 16}, rng, 3.f);
  Tensor y = normalize_2nd_moment(z);
  for (int n = 0; n < 3; ++n) {
    double ms = 0;
    for (int j = 0; j < 16; ++j) ms += double(y.at({n, j})) * y.at({n, j});
    EXPECT_NEAR(ms / 16, 1.0, 1e-5);
  }
  Tensor gy = randn(y.shape(), rng);
  check_grad([&] { return normalize_2nd_moment(z); }, z, normalize_2nd_moment_backward(gy, z), gy,
             "normalize_2nd_moment");
}

TEST(NnStyleGan, MinibatchStddev) {
  Rng rng(11);
  Tensor x = randn({4, 3, 2, 2}, rng);
  Tensor y = minibatch_stddev(x, 2);  // M = 2 groups-slots: samples {0,2} and {1,3}
  ASSERT_EQ(y.shape(), (Shape{4, 4, 2, 2}));
  double acc = 0;
  for (int c = 0; c < 3; ++c)
    for (int h = 0; h < 2; ++h)
      for (int w = 0; w < 2; ++w) {
        double a = x.at({1, c, h, w}), b = x.at({3, c, h, w}), mu = (a + b) / 2;
        acc += std::sqrt(((a - mu) * (a - mu) + (b - mu) * (b - mu)) / 2 + 1e-8);
      }
  EXPECT_NEAR(y.at({3, 3, 1, 0}), acc / 12, 1e-5);
  EXPECT_NEAR(y.at({1, 3, 0, 1}), acc / 12, 1e-5);
  EXPECT_EQ(y.at({2, 1, 1, 1}), x.at({2, 1, 1, 1}));
  Tensor gy = randn(y.shape(), rng);
  check_grad([&] { return minibatch_stddev(x, 2); }, x, minibatch_stddev_backward(gy, x, 2), gy, "minibatch_stddev",
             1e-3);
  EXPECT_THROW(minibatch_stddev(Tensor::zeros({3, 1, 2, 2}), 2), std::invalid_argument);
}

// ---- tensor basics -------------------------------------------------------------------------------------
TEST(NnTensor, StorageViewsAndChecks) {
  Tensor t = Tensor::zeros({2, 3, 4});
  EXPECT_EQ(reinterpret_cast<uintptr_t>(t.data()) % 64, 0u) << "storage must be 64-byte aligned";
  Tensor v = t.reshape({6, -1});
  EXPECT_TRUE(v.shares_storage(t));
  EXPECT_EQ(v.shape(), (Shape{6, 4}));
  v.at({5, 3}) = 7.f;
  EXPECT_EQ(t.at({1, 2, 3}), 7.f);
  Tensor c = t.clone();
  EXPECT_FALSE(c.shares_storage(t));
  EXPECT_THROW(t.reshape({5, -1}), std::invalid_argument);
  EXPECT_THROW(t.at({2, 0, 0}), std::out_of_range);
  EXPECT_THROW(Tensor({1, 2, 3, 4, 5}), std::invalid_argument);
  EXPECT_THROW(Tensor({-1, 2}), std::invalid_argument);
  EXPECT_THROW(t.expect_shape({2, 3, 5}, "thing"), std::invalid_argument);
}

TEST(NnTensor, RngSameSeedSameBits) {
  Rng a(42), b(42), c(43);
  Tensor x({1000}), y({1000}), z({1000});
  a.fill_normal(x);
  b.fill_normal(y);
  c.fill_normal(z);
  EXPECT_EQ(0, std::memcmp(x.data(), y.data(), 4000));
  EXPECT_NE(0, std::memcmp(x.data(), z.data(), 4000));
  double m = x.sum() / 1000, v = 0;
  for (float f : x) v += (f - m) * (f - m);
  EXPECT_NEAR(m, 0.0, 0.12);
  EXPECT_NEAR(v / 1000, 1.0, 0.15);
}
