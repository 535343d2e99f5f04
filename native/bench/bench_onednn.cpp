// On-demand comparison of our convolution kernels with oneDNN (issue 28 item 1), on the layers of the `paper`
// networks at their shapes: G's and D's modulated 3x3 convolutions (input modulation, conv or transposed conv +
// 4x4 FIR, demodulation), F's U-Net 3x3 convolutions, the 1x1 torgb / PCA-head layers, and the plain GEMM of each
// layer's size. Built only when oneDNN is found (libdnnl-dev; native/bench/CMakeLists.txt): never part of the
// product build.
//
// Per layer and thread count the implementations run interleaved in one process (A B C ... A B C ..., --rounds
// rounds), each sample the mean of enough calls to last ~--sample-ms; min and median are printed. Columns:
//   ours       the engine's layer forward (ModulatedConv2d::forward under NoGrad, or conv2d)
//   ours-core  the engine's conv alone (conv2d, or conv_transpose2d + upfirdn2d) on pre-modulated input
//   dnnl       the same layer through oneDNN fp32: our modulation loop, oneDNN conv (blocked layouts chosen by
//              oneDNN, reorders from and to our NCHW included), demodulation as a binary post-op
//   dnnl-core  the oneDNN conv alone on its own layouts (no reorders): the figure if whole networks stayed blocked
//   bf16       as dnnl with bf16 source and weights, fp32 accumulation and fp32 output (the f32->bf16 reorder of
//              the input is counted; weights are converted once)
//   gemm/gemm-dnnl/gemm-bf16  one GEMM of the layer's size (our dispatched kernel, oneDNN matmul fp32 / bf16)
// Errors: max |a - b| / max |b| over the layer's output, b = ours (fp32 result) for dnnl and bf16.
//
// Run: build/bin/perm_bench_onednn [--threads 1,2] [--rounds 5] [--sample-ms 30] [--net G,F,D] [--only SUBSTR]
#include <oneapi/dnnl/dnnl.hpp>
#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <memory>
#include <sstream>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

#include "cpu/kernels.h"
#include "cpu/parallel_gemm.h"
#include "nn/conv_core.h"
#include "perm/nn/layers.h"
#include "perm/nn/module.h"
#include "perm/nn/ops.h"
#include "perm/system.h"

using namespace perm;
using nn::Tensor;
using Clock = std::chrono::steady_clock;
using tag = dnnl::memory::format_tag;
using dt = dnnl::memory::data_type;

static volatile float sink = 0;  // keeps the timed results alive

namespace {

// ---- the layers -------------------------------------------------------------------------------------------
struct Layer {
  std::string name;
  bool modulated;  // ModulatedConv2d (G, D) or a plain Conv2d (F, PCA head)
  int k, up;       // kernel (3 or 1), up-sampling (1, or 2: transposed conv + FIR)
  bool demod;
  int cin, cout, res;  // res = input resolution
  int count[3];        // uses in G, F, D
  int out_res() const { return res * up; }
  double flops() const {  // 2 per multiply-add (the transposed conv touches each input pixel with 9 taps)
    double f = 2.0 * cin * cout * k * k * double(res) * res;
    if (up == 2) f += 2.0 * cout * double(2 * res + 1) * (2 * res + 1) * 16;  // FIR on the (2r+1)² image
    return f;
  }
  // The GEMM the layer reduces to: conv M=cout, K=cin k², N=out pixels; transposed conv M=9 cout, K=cin, N=in pixels.
  void gemm_dims(int64_t& M, int64_t& K, int64_t& N) const {
    if (up == 2) M = int64_t(cout) * 9, K = cin, N = int64_t(res) * res;
    else M = cout, K = int64_t(cin) * k * k, N = int64_t(res) * res;
  }
};

// The `paper` configuration (docs/MODEL.md): G 32², C(r) = 512; D 256², C(r) = min(32768 / r, 512);
// F U-Net base 64 at 256² from 11 input channels (10 guide + mask), outc 64 -> 14.
std::vector<Layer> paper_layers() {
  std::vector<Layer> L;
  auto mc = [&](std::string n, int cin, int cout, int res, int up, int g, int d) {
    L.push_back({std::move(n), true, 3, up, true, cin, cout, res, {g, 0, d}});
  };
  mc("b4.conv1 512->512 @4", 512, 512, 4, 1, 1, 1);
  for (int r = 8; r <= 256; r *= 2) {
    const int ci = std::min(32768 / (r / 2), 512), co = std::min(32768 / r, 512), g = r <= 32 ? 1 : 0;
    mc("b" + std::to_string(r) + ".conv0 up " + std::to_string(ci) + "->" + std::to_string(co) + " @" +
           std::to_string(r / 2) + "->" + std::to_string(r),
       ci, co, r / 2, 2, g, 1);
    mc("b" + std::to_string(r) + ".conv1 " + std::to_string(co) + "->" + std::to_string(co) + " @" + std::to_string(r),
       co, co, r, 1, g, 1);
  }
  // torgb (1x1 modulated, no demodulation) where it costs something
  L.push_back({"G b32.torgb 512->10 @32 (1x1)", true, 1, 1, false, 512, 10, 32, {1, 0, 0}});
  L.push_back({"D b128.torgb 256->54 @128 (1x1)", true, 1, 1, false, 256, 54, 128, {0, 0, 1}});
  L.push_back({"D b256.torgb 128->54 @256 (1x1)", true, 1, 1, false, 128, 54, 256, {0, 0, 1}});
  L.push_back({"D pca 54->64 @256 (1x1)", false, 1, 1, false, 54, 64, 256, {0, 0, 1}});
  L.push_back({"D pca 64->55 @256 (1x1)", false, 1, 1, false, 64, 55, 256, {0, 0, 1}});
  auto cv = [&](std::string n, int cin, int cout, int res) {
    L.push_back({"F " + n + " " + std::to_string(cin) + "->" + std::to_string(cout) + " @" + std::to_string(res),
                 false, 3, 1, false, cin, cout, res, {0, 1, 0}});
  };
  const int b = 64, R = 256;
  cv("inc.0", 11, b, R), cv("inc.1", b, b, R);
  cv("down1.0", b, 2 * b, R / 2), cv("down1.1", 2 * b, 2 * b, R / 2);
  cv("down2.0", 2 * b, 4 * b, R / 4), cv("down2.1", 4 * b, 4 * b, R / 4);
  cv("down3.0", 4 * b, 8 * b, R / 8), cv("down3.1", 8 * b, 8 * b, R / 8);
  cv("down4.0", 8 * b, 8 * b, R / 16), cv("down4.1", 8 * b, 8 * b, R / 16);
  cv("up1.0", 16 * b, 8 * b, R / 8), cv("up1.1", 8 * b, 4 * b, R / 8);
  cv("up2.0", 8 * b, 4 * b, R / 4), cv("up2.1", 4 * b, 2 * b, R / 4);
  cv("up3.0", 4 * b, 2 * b, R / 2), cv("up3.1", 2 * b, b, R / 2);
  cv("up4.0", 2 * b, b, R), cv("up4.1", b, b, R);
  L.push_back({"F outc 64->14 @256 (1x1)", false, 1, 1, false, 64, 14, 256, {0, 1, 0}});
  return L;
}

// ---- helpers ---------------------------------------------------------------------------------------------
void fill(float* p, size_t n, uint64_t seed, float scale = 1.f) {
  uint64_t x = seed * 0x9E3779B97F4A7C15ull + 1;
  for (size_t i = 0; i < n; ++i) {
    x = x * 6364136223846793005ull + 1442695040888963407ull;
    p[i] = scale * (float((x >> 40) & 0xffffff) / float(1 << 24) - 0.5f) * 3.4641f;  // unit variance
  }
}

double rel_err(const float* a, const float* ref, size_t n) {
  double d = 0, m = 0;
  for (size_t i = 0; i < n; ++i) {
    d = std::max(d, double(std::fabs(a[i] - ref[i])));
    m = std::max(m, double(std::fabs(ref[i])));
  }
  return m > 0 ? d / m : d;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v[v.size() / 2];
}

// Our modulation and demodulation coefficients, computed per call the way ModulatedConv2d::forward does.
void modulate(const float* x, const float* s, int c, int64_t hw, float* u) {
#pragma omp parallel for schedule(static) if (int64_t(c) * hw >= (int64_t(1) << 15))
  for (int ch = 0; ch < c; ++ch)
    for (int64_t i = 0; i < hw; ++i) u[ch * hw + i] = x[ch * hw + i] * s[ch];
}
void demod_coeffs(const float* w, const float* s, int cout, int cin, int kk, float* d) {
  std::vector<float> w2(size_t(cout) * cin);
  for (int64_t oi = 0; oi < int64_t(cout) * cin; ++oi) {
    double acc = 0;
    for (int t = 0; t < kk; ++t) acc += double(w[oi * kk + t]) * w[oi * kk + t];
    w2[size_t(oi)] = float(acc);
  }
  for (int o = 0; o < cout; ++o) {
    double acc = 0;
    for (int i = 0; i < cin; ++i) acc += w2[size_t(o) * cin + i] * double(s[i]) * s[i];
    d[o] = float(1.0 / std::sqrt(acc + 1e-8));
  }
}

// The GEMMs of our conv_forward on its own tiling (nn::detail::pixel_chunk), on a
// prepared column buffer: the conv without its im2col, through our kernel or oneDNN's dnnl_sgemm (which runs
// serially inside our parallel region). Only for up = 1 layers (the transposed conv tiles differently).
void tile_gemms(int64_t cout, int64_t K, int64_t P, const float* w, const float* col, float* y, bool dnnl_kernel) {
  const int64_t chunk = nn::detail::pixel_chunk(K, P), tiles = (P + chunk - 1) / chunk;
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel for schedule(static) if (P * K * cout / 8 >= (int64_t(1) << 15))
  for (int64_t t = 0; t < tiles; ++t) {
    const int64_t p0 = t * chunk, L = std::min(P, p0 + chunk) - p0;
    if (dnnl_kernel) dnnl_sgemm('N', 'N', cout, L, K, 1.f, w, K, col, L, 0.f, y + p0, P);
    else sgemm(false, false, cout, L, K, 1.f, w, K, col, L, y + p0, P, false);
  }
}

// ---- oneDNN layer -------------------------------------------------------------------------------------------
struct DnnlLayer {
  dnnl::engine eng;
  dnnl::stream strm;
  const Layer& L;
  bool bf16;
  // user (NCHW fp32) memories
  dnnl::memory u_user, y_user, d_mem;
  // the conv (or deconv) and, for up = 2, the FIR as a depthwise conv
  dnnl::primitive conv, fir;
  dnnl::memory src, wei, mid, fsrc, fir_wei, dst;
  std::unique_ptr<dnnl::reorder> r_src, r_mid, r_dst;
  bool post_op_demod = false;
  std::string impl;

  DnnlLayer(dnnl::engine e, const Layer& l, bool use_bf16, const float* weights)
      : eng(e), strm(e), L(l), bf16(use_bf16) {
    using md = dnnl::memory::desc;
    const int ho = L.out_res();
    md u_md({1, L.cin, L.res, L.res}, dt::f32, tag::nchw), y_md({1, L.cout, ho, ho}, dt::f32, tag::nchw);
    u_user = dnnl::memory(u_md, eng);
    y_user = dnnl::memory(y_md, eng);
    md d_md({1, L.cout, 1, 1}, dt::f32, tag::nchw);
    d_mem = dnnl::memory(d_md, eng);
    const dt in_t = bf16 ? dt::bf16 : dt::f32;
    md src_any({1, L.cin, L.res, L.res}, in_t, tag::any), wei_any({L.cout, L.cin, L.k, L.k}, in_t, tag::any);
    dnnl::primitive_attr attr;
    if (L.demod) {
      dnnl::post_ops po;
      po.append_binary(dnnl::algorithm::binary_mul, d_md);
      attr.set_post_ops(po);
    }
    dnnl::memory::desc conv_src_md, conv_wei_md, conv_dst_md;
    if (L.up == 1) {
      md dst_any({1, L.cout, ho, ho}, dt::f32, tag::any);
      const int p = L.k / 2;
      dnnl::convolution_forward::desc cd(dnnl::prop_kind::forward_inference, dnnl::algorithm::convolution_direct,
                                         src_any, wei_any, dst_any, {1, 1}, {p, p}, {p, p});
      dnnl::convolution_forward::primitive_desc pd;
      try {
        pd = dnnl::convolution_forward::primitive_desc(cd, attr, eng);
        post_op_demod = L.demod;
      } catch (const dnnl::error&) {
        pd = dnnl::convolution_forward::primitive_desc(cd, eng);
      }
      conv = dnnl::convolution_forward(pd);
      conv_src_md = pd.src_desc(), conv_wei_md = pd.weights_desc(), conv_dst_md = pd.dst_desc();
      impl = pd.impl_info_str();
      src = dnnl::memory(conv_src_md, eng);
      dst = dnnl::memory(conv_dst_md, eng);
    } else {
      const int hz = 2 * L.res + 1;
      // Each on the layout its kernel wants (oneDNN 2.6's depthwise FIR takes nhwc, a blocked nChw16c source falls
      // back to its reference kernel; the transposed conv's jit kernel writes nChw16c, nhwc is again the reference
      // kernel), with a reorder between.
      md mid_any({1, L.cout, hz, hz}, dt::f32, tag::any);
      md fsrc_any({1, L.cout, hz, hz}, dt::f32, tag::any);
      md fw_any({L.cout, 1, 1, 4, 4}, dt::f32, tag::any), dst_any({1, L.cout, ho, ho}, dt::f32, tag::any);
      dnnl::convolution_forward::desc fd(dnnl::prop_kind::forward_inference, dnnl::algorithm::convolution_direct,
                                         fsrc_any, fw_any, dst_any, {1, 1}, {1, 1}, {1, 1});
      dnnl::convolution_forward::primitive_desc fpd;
      try {
        fpd = dnnl::convolution_forward::primitive_desc(fd, attr, eng);
        post_op_demod = L.demod;
      } catch (const dnnl::error&) {
        fpd = dnnl::convolution_forward::primitive_desc(fd, eng);
      }
      fir = dnnl::convolution_forward(fpd);
      dnnl::deconvolution_forward::desc dd(dnnl::prop_kind::forward_inference,
                                           dnnl::algorithm::deconvolution_direct, src_any, wei_any, mid_any, {2, 2},
                                           {0, 0}, {0, 0});
      dnnl::deconvolution_forward::primitive_desc dpd(dd, eng);
      conv = dnnl::deconvolution_forward(dpd);
      conv_src_md = dpd.src_desc(), conv_wei_md = dpd.weights_desc();
      impl = std::string(dpd.impl_info_str()) + " + fir " + fpd.impl_info_str();
      src = dnnl::memory(conv_src_md, eng);
      mid = dnnl::memory(dpd.dst_desc(), eng);
      if (dpd.dst_desc() != fpd.src_desc()) {
        fsrc = dnnl::memory(fpd.src_desc(), eng);
        r_mid = std::make_unique<dnnl::reorder>(mid, fsrc);
      } else {
        fsrc = mid;
      }
      // FIR taps: the 1331 outer product / 64, gain 4 (symmetric, so the true convolution's flip is moot)
      dnnl::memory fw_user(md({L.cout, 1, 1, 4, 4}, dt::f32, tag::goihw), eng);
      float* f = static_cast<float*>(fw_user.get_data_handle());
      const float k1[4] = {1, 3, 3, 1};
      for (int c = 0; c < L.cout; ++c)
        for (int i = 0; i < 4; ++i)
          for (int j = 0; j < 4; ++j) f[c * 16 + i * 4 + j] = k1[i] * k1[j] / 64.f * 4.f;
      fir_wei = dnnl::memory(fpd.weights_desc(), eng);
      dnnl::reorder(fw_user, fir_wei).execute(strm, fw_user, fir_wei);
      dst = dnnl::memory(fpd.dst_desc(), eng);
    }
    // weights: ours [Cout,Cin,k,k] is oihw; a deconv's weights are {OC, IC, KH, KW} with
    // dst[oc, s*y + ky] += src[ic, y] * w[oc, ic, ky] -- the same array as our conv_transpose2d's.
    dnnl::memory w_user(md({L.cout, L.cin, L.k, L.k}, dt::f32, tag::oihw), eng, const_cast<float*>(weights));
    wei = dnnl::memory(conv_wei_md, eng);
    dnnl::reorder(w_user, wei).execute(strm, w_user, wei);
    if (conv_src_md != u_md) r_src = std::make_unique<dnnl::reorder>(u_user, src);
    if (dst.get_desc() != y_md) r_dst = std::make_unique<dnnl::reorder>(dst, y_user);
    strm.wait();
  }

  void run_core() {
    std::unordered_map<int, dnnl::memory> a{{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei}};
    if (L.up == 1) {
      a[DNNL_ARG_DST] = dst;
      if (post_op_demod) a[DNNL_ARG_ATTR_MULTIPLE_POST_OP(0) | DNNL_ARG_SRC_1] = d_mem;
      conv.execute(strm, a);
    } else {
      a[DNNL_ARG_DST] = mid;
      conv.execute(strm, a);
      if (r_mid) r_mid->execute(strm, mid, fsrc);
      std::unordered_map<int, dnnl::memory> b{{DNNL_ARG_SRC, fsrc}, {DNNL_ARG_WEIGHTS, fir_wei}, {DNNL_ARG_DST, dst}};
      if (post_op_demod) b[DNNL_ARG_ATTR_MULTIPLE_POST_OP(0) | DNNL_ARG_SRC_1] = d_mem;
      fir.execute(strm, b);
    }
  }
  // The whole layer from our NCHW x (and styles s, weights w for the modulated layers) to our NCHW output.
  const float* run(const float* x, const float* s, const float* w) {
    const int64_t hw = int64_t(L.res) * L.res, ohw = int64_t(L.out_res()) * L.out_res();
    const float* in = x;
    if (L.modulated) {
      ubuf.resize(size_t(L.cin * hw));
      modulate(x, s, L.cin, hw, ubuf.data());
      in = ubuf.data();
    }
    float* d = static_cast<float*>(d_mem.get_data_handle());
    if (L.demod) demod_coeffs(w, s, L.cout, L.cin, L.k * L.k, d);
    if (r_src) {
      u_user.set_data_handle(const_cast<float*>(in));
      r_src->execute(strm, u_user, src);
    } else {
      src.set_data_handle(const_cast<float*>(in));
    }
    run_core();
    if (r_dst) r_dst->execute(strm, dst, y_user);
    strm.wait();
    float* y = static_cast<float*>(r_dst ? y_user.get_data_handle() : dst.get_data_handle());
    if (L.demod && !post_op_demod)
      for (int o = 0; o < L.cout; ++o)
        for (int64_t i = 0; i < ohw; ++i) y[o * ohw + i] *= d[o];
    return y;
  }
  std::vector<float> ubuf;
};

// A row-major matmul M x K times K x N through oneDNN (plain layouts), fp32 or bf16 operands, fp32 result.
struct DnnlMatmul {
  dnnl::stream strm;
  dnnl::matmul mm;
  dnnl::memory a, b, c;
  DnnlMatmul(dnnl::engine eng, int64_t M, int64_t K, int64_t N, bool bf16, const float* A, const float* B)
      : strm(eng) {
    using md = dnnl::memory::desc;
    const dt t = bf16 ? dt::bf16 : dt::f32;
    md a_md({M, K}, t, tag::ab), b_md({K, N}, t, tag::ab), c_md({M, N}, dt::f32, tag::ab);
    dnnl::matmul::primitive_desc pd(dnnl::matmul::desc(a_md, b_md, c_md), eng);
    mm = dnnl::matmul(pd);
    a = dnnl::memory(a_md, eng), b = dnnl::memory(b_md, eng), c = dnnl::memory(c_md, eng);
    dnnl::memory af(md({M, K}, dt::f32, tag::ab), eng, const_cast<float*>(A));
    dnnl::memory bf(md({K, N}, dt::f32, tag::ab), eng, const_cast<float*>(B));
    dnnl::reorder(af, a).execute(strm, af, a);
    dnnl::reorder(bf, b).execute(strm, bf, b);
    strm.wait();
  }
  void run() {
    mm.execute(strm, {{DNNL_ARG_SRC, a}, {DNNL_ARG_WEIGHTS, b}, {DNNL_ARG_DST, c}});
    strm.wait();
  }
};

// ---- timing -----------------------------------------------------------------------------------------------
struct Impl {
  Impl(const char* n, std::function<void()> f) : name(n), fn(std::move(f)) {}
  const char* name;
  std::function<void()> fn;
  int inner = 1;
  std::vector<double> ms;
};

double time_once(const std::function<void()>& fn, int inner) {
  const auto t0 = Clock::now();
  for (int i = 0; i < inner; ++i) fn();
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count() / inner;
}

// Interleaved: warm-up, calibrate inner counts, then `rounds` rounds of every implementation in turn.
void run_interleaved(std::vector<Impl>& impls, int rounds, double sample_ms) {
  for (auto& im : impls) {
    im.fn();
    const double t = time_once(im.fn, 1);
    im.inner = std::clamp(int(sample_ms / std::max(t, 1e-3)), 1, 1000);
  }
  for (int r = 0; r < rounds; ++r)
    for (auto& im : impls) im.ms.push_back(time_once(im.fn, im.inner));
}

struct Row {
  double flops, create32 = 0, create16 = 0;
  std::map<std::string, double> med, mn;
};

std::vector<std::string> split(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string t;
  while (std::getline(ss, t, ',')) out.push_back(t);
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  perm::exec_with_omp_defaults(argv);
  std::vector<int> threads = {1, 2};
  int rounds = 5;
  double sample_ms = 30;
  std::string nets = "G,F,D", only;
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string a = argv[i], v = argv[i + 1];
    if (a == "--threads") {
      threads.clear();
      for (auto& t : split(v)) threads.push_back(std::max(1, std::atoi(t.c_str())));
    } else if (a == "--rounds") rounds = std::max(1, std::atoi(v.c_str()));
    else if (a == "--sample-ms") sample_ms = std::max(0.1, std::atof(v.c_str()));
    else if (a == "--net") nets = v;
    else if (a == "--only") only = v;
    else {
      std::fprintf(stderr,
                   "usage: perm_bench_onednn [--threads 1,2] [--rounds 5] [--sample-ms 30] [--net G,F,D] [--only SUBSTR]\n");
      return 2;
    }
  }
  const bool want[3] = {nets.find('G') != std::string::npos, nets.find('F') != std::string::npos,
                        nets.find('D') != std::string::npos};
  const char* net_name[3] = {"G", "F", "D"};
  nn::NoGrad no_grad;
  dnnl::engine eng(dnnl::engine::kind::cpu, 0);
  const dnnl_version_t* ver = dnnl_version();
  std::printf("oneDNN %d.%d.%d (%s), our kernels %s; errors are max|a-b|/max|ours| over the output\n", ver->major,
              ver->minor, ver->patch, ver->cpu_runtime == DNNL_RUNTIME_OMP ? "OpenMP" : "other runtime",
              cpu::kernels().isa);
  const std::vector<Layer> layers = paper_layers();
  std::map<std::string, std::vector<float>> first_bits;

  for (int nt : threads) {
    omp_set_num_threads(nt);
    // The machine's GEMM rate at this thread count: 1024³ fp32, ours / oneDNN matmul / oneDNN bf16, interleaved.
    std::vector<float> A(1024 * 1024), B(1024 * 1024), C(1024 * 1024);
    fill(A.data(), A.size(), 1), fill(B.data(), B.size(), 2);
    DnnlMatmul g32(eng, 1024, 1024, 1024, false, A.data(), B.data()), g16(eng, 1024, 1024, 1024, true, A.data(), B.data());
    std::vector<Impl> gi = {
        {"gemm", [&] { cpu::parallel_sgemm(false, false, 1024, 1024, 1024, 1.f, A.data(), 1024, B.data(), 1024, C.data(), 1024, false); }},
        {"gemm-dnnl", [&] { g32.run(); }},
        {"gemm-bf16", [&] { g16.run(); }}};
    run_interleaved(gi, std::max(rounds, 5), 50);
    const double f1024 = 2.0 * 1024 * 1024 * 1024;
    double rate = 0;
    std::printf("\n=== %d thread%s: 1024³ GEMM GFLOP/s (best / median of %zu):", nt, nt > 1 ? "s" : "", gi[0].ms.size());
    for (auto& im : gi) {
      const double best = *std::min_element(im.ms.begin(), im.ms.end());
      if (!std::strcmp(im.name, "gemm")) rate = f1024 / best / 1e6;
      std::printf("  %s %.1f / %.1f", im.name, f1024 / best / 1e6, f1024 / median(im.ms) / 1e6);
    }
    std::printf("\n    (%%GEMM below: share of our best 1024³ rate at %d thread%s, %.1f GFLOP/s; ms are median "
                "[min])\n", nt, nt > 1 ? "s" : "", rate);
    std::printf("%-34s %7s | %15s %15s %15s %15s %15s | %9s %9s %9s | %5s %5s %5s | %7s %7s\n", "layer", "GFLOP",
                "ours", "ours-core", "dnnl", "dnnl-core", "bf16", "gemm", "gemm-dnnl", "gemm-bf16", "%ours",
                "%dnnl", "%bf16", "err-f32", "err-bf16");
    std::map<std::string, Row> rows;
    for (const Layer& L : layers) {
      bool used = false;
      for (int n = 0; n < 3; ++n) used |= want[n] && L.count[n] > 0;
      if (!used || (!only.empty() && L.name.find(only) == std::string::npos)) continue;
      const int64_t hw = int64_t(L.res) * L.res, ohw = int64_t(L.out_res()) * L.out_res();
      Tensor x({1, L.cin, L.res, L.res}), s({1, L.cin});
      fill(x.data(), size_t(x.numel()), 11);
      fill(s.data(), size_t(s.numel()), 12, 0.5f);
      for (float& v : s) v += 1.f;  // styles around 1 (bias_init 1)
      nn::ModulatedConv2d mc(L.cin, L.cout, L.k, L.demod, L.up);
      Tensor w({L.cout, L.cin, L.k, L.k});
      fill(w.data(), size_t(w.numel()), 13, L.modulated ? 1.f : 1.f / std::sqrt(float(L.cin * L.k * L.k)));
      mc.weight.value = w.clone();
      Tensor u({1, L.cin, L.res, L.res});
      modulate(x.data(), s.data(), L.cin, hw, u.data());
      const Tensor fir = nn::fir_filter_1331();
      // reference (ours) output
      Tensor y_ours = L.modulated ? mc.forward(x, s) : nn::conv2d(x, w, Tensor(), 1, L.k / 2);
      auto tc0 = Clock::now();
      DnnlLayer d32(eng, L, false, w.data());
      auto tc1 = Clock::now();
      DnnlLayer d16(eng, L, true, w.data());
      const double create32 = std::chrono::duration<double, std::milli>(tc1 - tc0).count(),
                   create16 = std::chrono::duration<double, std::milli>(Clock::now() - tc1).count();
      const float* yd = d32.run(x.data(), s.data(), w.data());
      const double e32 = rel_err(yd, y_ours.data(), size_t(L.cout) * ohw);
      const float* yb = d16.run(x.data(), s.data(), w.data());
      const double e16 = rel_err(yb, y_ours.data(), size_t(L.cout) * ohw);
      // bits at this thread count against the first one's
      bool same_ours = true, same_dnnl = true;
      {
        const size_t ny = size_t(L.cout) * ohw;
        auto& ro = first_bits[L.name + "/ours"];
        auto& rd = first_bits[L.name + "/dnnl"];
        if (ro.empty()) ro.assign(y_ours.data(), y_ours.data() + ny), rd.assign(yd, yd + ny);
        same_ours = !std::memcmp(ro.data(), y_ours.data(), ny * 4);
        same_dnnl = !std::memcmp(rd.data(), yd, ny * 4);
      }
      // GEMM operands of the layer's size
      int64_t M, K, N;
      L.gemm_dims(M, K, N);
      std::vector<float> ga(size_t(M * K)), gb(size_t(K * N)), gc(size_t(M * N));
      fill(ga.data(), ga.size(), 21), fill(gb.data(), gb.size(), 22);
      DnnlMatmul m32(eng, M, K, N, false, ga.data(), gb.data()), m16(eng, M, K, N, true, ga.data(), gb.data());
      std::vector<Impl> impls;
      impls.push_back({"ours", [&] {
                         Tensor y = L.modulated ? mc.forward(x, s) : nn::conv2d(x, w, Tensor(), 1, L.k / 2);
                         sink = y[0];
                       }});
      if (L.modulated)
        impls.push_back({"ours-core", [&] {
                           if (L.up == 1) {
                             Tensor y = nn::conv2d(u, w, Tensor(), 1, L.k / 2);
                             sink = y[0];
                           } else {
                             Tensor t = nn::conv_transpose2d(u, w, 2);
                             Tensor y = nn::upfirdn2d(t, fir, 1, 1, {1, 1, 1, 1}, 4.f);
                             sink = y[0];
                           }
                         }});
      impls.push_back({"dnnl", [&] { d32.run(x.data(), s.data(), w.data()); }});
      impls.push_back({"dnnl-core", [&] {
                         d32.run_core();
                         d32.strm.wait();
                       }});
      impls.push_back({"bf16", [&] { d16.run(x.data(), s.data(), w.data()); }});
      impls.push_back({"gemm", [&] {
                         cpu::parallel_sgemm(false, false, M, N, K, 1.f, ga.data(), K, gb.data(), N, gc.data(), N, false);
                       }});
      impls.push_back({"gemm-dnnl", [&] { m32.run(); }});
      impls.push_back({"gemm-bf16", [&] { m16.run(); }});
      // our conv's own tile GEMMs (no im2col), our kernel against dnnl_sgemm
      const int64_t TK = int64_t(L.cin) * L.k * L.k, TP = int64_t(L.res) * L.res;
      std::vector<float> tw, tcol, ty;
      if (L.up == 1) {
        tw.resize(size_t(L.cout * TK)), tcol.resize(size_t(TK * TP)), ty.resize(size_t(L.cout * TP));
        fill(tw.data(), tw.size(), 31), fill(tcol.data(), tcol.size(), 32);
        impls.push_back({"tiles", [&] { tile_gemms(L.cout, TK, TP, tw.data(), tcol.data(), ty.data(), false); }});
        impls.push_back({"tiles-dnnl", [&] { tile_gemms(L.cout, TK, TP, tw.data(), tcol.data(), ty.data(), true); }});
      }
      run_interleaved(impls, rounds, sample_ms);
      Row row;
      row.flops = L.flops();
      for (auto& im : impls) {
        row.med[im.name] = median(im.ms);
        row.mn[im.name] = *std::min_element(im.ms.begin(), im.ms.end());
      }
      if (!L.modulated) row.med["ours-core"] = row.med["ours"], row.mn["ours-core"] = row.mn["ours"];
      row.create32 = create32, row.create16 = create16;
      const bool tiles = L.up == 1;
      const double gfl = row.flops / 1e9, gemm_fl = 2.0 * M * K * N / 1e9;
      auto cell = [&](const char* k) {
        char b[32];
        std::snprintf(b, sizeof b, "%7.2f [%6.2f]", row.med[k], row.mn[k]);
        return std::string(b);
      };
      auto pct = [&](const char* k) { return 100.0 * gfl / (row.mn[k] / 1e3) / rate; };
      std::printf("%-34s %7.3f | %s %s %s %s %s | %9.1f %9.1f %9.1f | %4.0f%% %4.0f%% %4.0f%% | %7.1e %7.1e\n",
                  L.name.c_str(), gfl, cell("ours").c_str(), cell("ours-core").c_str(), cell("dnnl").c_str(),
                  cell("dnnl-core").c_str(), cell("bf16").c_str(), gemm_fl / (row.mn["gemm"] / 1e3),
                  gemm_fl / (row.mn["gemm-dnnl"] / 1e3), gemm_fl / (row.mn["gemm-bf16"] / 1e3), pct("ours"),
                  pct("dnnl"), pct("bf16"), e32, e16);
      std::printf("%-34s   oneDNN fp32: %s%s | bf16: %s | created in %.1f / %.1f ms\n", "", d32.impl.c_str(),
                  d32.post_op_demod || !L.demod ? "" : " (demod as a loop)", d16.impl.c_str(), create32, create16);
      if (tiles)
        std::printf("%-34s   our conv's tile GEMMs: ours %.2f [%.2f] ms, dnnl_sgemm %.2f [%.2f] ms (%.2fx)", "",
                    row.med["tiles"], row.mn["tiles"], row.med["tiles-dnnl"], row.mn["tiles-dnnl"],
                    row.med["tiles"] / row.med["tiles-dnnl"]);
      else
        std::printf("%-34s  ", "");
      std::printf("  bits as at %d thread%s: ours %s, oneDNN %s\n", threads[0], threads[0] > 1 ? "s" : "",
                  same_ours ? "same" : "DIFFER", same_dnnl ? "same" : "DIFFER");
      std::fflush(stdout);
      rows[L.name] = row;
    }
    // Per network: the layers' times summed with their use counts (medians; GEMM columns in ms).
    std::printf("\n%d thread%s, per network (sum of the layers above x uses; median ms, GFLOP/s, %%GEMM):\n", nt,
                nt > 1 ? "s" : "");
    std::printf("%-4s %7s | %-20s %-20s %-20s %-20s %-20s | %8s %8s %8s | %s\n", "net", "GFLOP", "ours", "ours-core",
                "dnnl", "dnnl-core", "bf16", "gemm", "gemm-dnnl", "gemm-bf16", "dnnl/ours bf16/ours (speed-up)");
    const char* cols[] = {"ours", "ours-core", "dnnl", "dnnl-core", "bf16", "gemm", "gemm-dnnl", "gemm-bf16"};
    for (int n = 0; n < 3; ++n) {
      if (!want[n]) continue;
      double fl = 0, c32 = 0, c16 = 0, tl = 0, tld = 0;
      std::map<std::string, double> t;
      for (const Layer& L : layers) {
        if (!L.count[n] || !rows.count(L.name)) continue;
        Row& r = rows[L.name];
        fl += L.count[n] * r.flops;
        for (const char* c : cols) t[c] += L.count[n] * r.med[c];
        c32 += r.create32, c16 += r.create16;
        if (L.up == 1) tl += L.count[n] * r.med["tiles"], tld += L.count[n] * r.med["tiles-dnnl"];
      }
      if (fl == 0) continue;
      std::printf("%-4s %7.2f |", net_name[n], fl / 1e9);
      for (int c = 0; c < 5; ++c) {
        const double ms = t[cols[c]], gf = fl / 1e9 / (ms / 1e3);
        std::printf(" %7.1f %5.1f %4.0f%%", ms, gf, 100 * gf / rate);
      }
      std::printf(" | %8.1f %8.1f %8.1f | %.2fx %.2fx\n", t["gemm"], t["gemm-dnnl"], t["gemm-bf16"],
                  t["ours"] / t["dnnl"], t["ours"] / t["bf16"]);
      std::printf("     up = 1 layers' tile GEMMs: ours %.1f ms, dnnl_sgemm %.1f ms (%.2fx); oneDNN primitive creation "
                  "(first, with JIT) fp32 %.0f ms, bf16 %.0f ms\n", tl, tld, tl / std::max(tld, 1e-9), c32, c16);
    }
  }
  return 0;
}
