// Perm model benchmark: for the `paper` and `compact` configurations, time per stage and for the full
// M(θ, β, R) at 10k roots (median of --reps runs, every stage recomputed), FLOPs per stage counted from the
// configuration, the GFLOP/s achieved beside this machine's measured GEMM rate, and the peak memory.
// Run: build/bin/perm_bench_model [--config paper|compact|tiny|all] [--reps 3] [--roots 10000] [--bf16 auto|off|on]
// Anchor (issue 4): the official PyTorch code takes ~7.3 s for one full M at 10k roots on these 2 cores.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "bench_gemm.h"
#include "perm/codec.h"
#include "perm/model/perm.h"
#include "perm/nn/module.h"
#include "perm/scalp.h"
#include "perm/system.h"

using namespace perm;
using namespace perm::model;
using Clock = std::chrono::steady_clock;

namespace {

double gemm_rate() { return bench::gemm_gflops(1024, 1024, 1024); }  // best of 5, all threads

double peak_rss_mb() {
  std::ifstream in("/proc/self/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::atof(line.c_str() + 6) / 1024.0;
  return 0;
}

// FLOPs (2 per multiply-add) of a StyleGAN2 synthesis + PCA head (+ mapping).
double synthesis_flops(const StyleGanConfig& c) {
  double f = 0;
  const double img = c.img_channels, w = c.w_dim;
  for (int r = 4; r <= c.img_resolution; r *= 2) {
    const double co = c.channels_at(r), hw = double(r) * r;
    if (r == 4) {
      f += co * co * 9 * hw * 2 + w * 3 * co * 2;
    } else {
      const double ci = c.channels_at(r / 2), hin = double(r / 2) * (r / 2);
      f += ci * co * 9 * hin * 2 + co * double(r + 1) * (r + 1) * 16 * 2;  // transposed conv + FIR
      f += co * co * 9 * hw * 2;                                           // conv1
      f += img * hw * 16 * 2;                                              // skip image up-sampling
      f += 2 * w * 3 * std::max(ci, co) * 2;
    }
    f += co * img * hw * 2 + w * 3 * co * 2;  // torgb
  }
  const double texels = double(c.img_resolution) * c.img_resolution;
  f += texels * (img * c.decoder_hidden + c.decoder_hidden * (img + 1)) * 2;
  f += double(c.mapping_layers) * c.z_dim * c.w_dim * 2;
  return f;
}

double unet_flops(const UpsamplerConfig& u) {
  const double b = u.base_channels, R = u.resolution;
  auto dc = [](double in, double mid, double out, double res) { return (in * mid + mid * out) * 9 * res * res * 2; };
  double f = dc(11, b, b, R) + dc(b, 2 * b, 2 * b, R / 2) + dc(2 * b, 4 * b, 4 * b, R / 4) +
             dc(4 * b, 8 * b, 8 * b, R / 8) + dc(8 * b, 8 * b, 8 * b, R / 16);
  f += dc(16 * b, 8 * b, 4 * b, R / 8) + dc(8 * b, 4 * b, 2 * b, R / 4) + dc(4 * b, 2 * b, b, R / 2) + dc(2 * b, b, b, R);
  f += b * (u.knn + u.guide_channels) * R * R * 2;      // outc
  f += double(u.knn) * u.guide_channels * R * R * 2;    // knn blend
  return f;
}

// A 64-coefficient codec from smooth random strands (weights are random too; only speed is measured).
StrandCodec bench_codec() {
  Strands s = Strands::uniform(300, kStrandSamples);
  uint64_t x = 1;
  auto rnd = [&] {
    x = x * 6364136223846793005ull + 1442695040888963407ull;
    return float((x >> 40) & 0xffffff) / float(1 << 24) - 0.5f;
  };
  for (size_t i = 0; i < 300; ++i) {
    float a[3][3];
    for (auto& r : a)
      for (float& v : r) v = rnd();
    for (int q = 0; q < kStrandSamples; ++q) {
      const float t = q / 99.f;
      for (int d = 0; d < 3; ++d)
        s.points[(i * kStrandSamples + q) * 3 + d] =
            0.02f * t * (a[d][0] + a[d][1] * std::sin(7 * t + d) + a[d][2] * std::cos(13 * t + 2 * d)) - (d == 2) * 0.2f * t;
    }
  }
  CodecFitter f;
  f.add(s);
  return f.finish(kMaxCoeffs);
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v[v.size() / 2];
}

void run(const std::string& name, int reps, size_t n_roots, const Head& head, const StrandCodec& codec, double rate,
         bool bf16) {
  const PermConfig cfg = config_by_name(name);
  const double rss0 = peak_rss_mb();
  PermModel m(cfg);
  m.init(1, codec);
  m.set_head(head);
  m.set_residual_bf16(bf16);
  const RootSet roots = head.sample_roots(n_roots, 2);
  auto [theta, beta] = m.sample(3, 0.7f);
  const double rss_weights = peak_rss_mb();

  std::map<std::string, std::vector<double>> ms;
  std::vector<double> total;
  bool concurrent = false;
  for (int r = 0; r <= reps; ++r) {  // run 0 warms the memory pool up and is not counted
    m.invalidate();
    auto t0 = Clock::now();
    const PermOutput& o = m.generate(theta, beta, roots.positions.data(), roots.size());
    const double t = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
    concurrent = o.branches_concurrent;
    if (r == 0) continue;
    total.push_back(t);
    for (const auto& [k, v] : o.timings_ms) ms[k].push_back(v);
  }
  // Cached updates (what a slider drag costs).
  std::vector<double> beta_only, theta_only;
  nn::Tensor cur_theta = theta;
  for (int r = 0; r < reps; ++r) {
    nn::Tensor b2 = m.sample_beta(100 + r), t2 = m.sample_theta(200 + r, 0.7f);
    auto t0 = Clock::now();
    m.generate(cur_theta, b2, roots.positions.data(), roots.size());  // θ unchanged: D + decode only
    beta_only.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
    t0 = Clock::now();
    m.generate(t2, b2, roots.positions.data(), roots.size());  // β unchanged: G + F + decode
    theta_only.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
    cur_theta = t2;
  }
  const double peak = peak_rss_mb();

  const double f_guide = synthesis_flops(cfg.guide), f_sr = unet_flops(cfg.superres),
               f_res = synthesis_flops(cfg.residual), f_dec = double(n_roots) * kMaxCoeffs * kSpatialSize * 2;
  const auto counts = m.parameter_counts();
  std::printf("\n== %s%s: guide %d², texture %d², theta W+ %dx%d, beta W+ %dx%d; parameters G %lld, F %lld, D+E %lld\n",
              name.c_str(), bf16 ? " (D in bfloat16)" : "", cfg.guide_resolution(), cfg.texture_resolution(), cfg.theta_ws(), cfg.guide.w_dim,
              cfg.beta_ws(), cfg.residual.w_dim, (long long)counts[0], (long long)counts[1], (long long)counts[2]);
  std::printf("%-14s %10s %10s %10s %8s\n", "stage", "ms", "GFLOP", "GFLOP/s", "%GEMM");
  double f_total = 0;
  for (const auto& [stage, flops] : std::vector<std::pair<std::string, double>>{
           {"guide", f_guide}, {"superres", f_sr}, {"residual", f_res}, {"roots", 0}, {"decode", f_dec}}) {
    const double t = median(ms[stage]);
    f_total += flops;
    if (flops > 0)
      std::printf("%-14s %10.1f %10.2f %10.1f %7.0f%%\n", stage.c_str(), t, flops / 1e9, flops / 1e9 / (t / 1e3),
                  100 * flops / 1e9 / (t / 1e3) / rate);
    else
      std::printf("%-14s %10.1f %10s %10s %8s\n", stage.c_str(), t, "-", "-", "-");
  }
  const double tt = median(total);
  std::printf("%-14s %10.1f %10.2f %10.1f %7.0f%%   (%zu roots)\n", "full M", tt, f_total / 1e9,
              f_total / 1e9 / (tt / 1e3), 100 * f_total / 1e9 / (tt / 1e3) / rate, n_roots);
  if (concurrent)
    std::printf("%-14s (G→F ran beside D, one thread each: the guide and superres rows overlap residual)\n", "");
  std::printf("%-14s %10.1f   (cached θ: D + decode)\n", "beta update", median(beta_only));
  std::printf("%-14s %10.1f   (cached β: G + F + decode)\n", "theta update", median(theta_only));
  std::printf("memory: peak RSS %.0f MB (weights + buffers %.0f MB, evaluation %.0f MB more)\n", peak,
              rss_weights - rss0, peak - rss_weights);
  if (bf16) {
    // What bfloat16 costs: the same (θ, β) through the float32 D, point by point (the same strands: the filter
    // reads θ's mask only, and the lengths differ by far less than the 1 cm cut).
    const nn::Tensor b2 = m.sample_beta(7);
    const std::vector<float> p16 = m.generate(theta, b2, roots.positions.data(), roots.size()).strands.points;
    m.set_residual_bf16(false);
    const std::vector<float> p32 = m.generate(theta, b2, roots.positions.data(), roots.size()).strands.points;
    if (p16.size() == p32.size() && !p16.empty()) {
      std::vector<double> d(p16.size() / 3);
      for (size_t i = 0; i < d.size(); ++i)
        d[i] = 1e3 * std::sqrt(double(p16[3 * i] - p32[3 * i]) * (p16[3 * i] - p32[3 * i]) +
                               double(p16[3 * i + 1] - p32[3 * i + 1]) * (p16[3 * i + 1] - p32[3 * i + 1]) +
                               double(p16[3 * i + 2] - p32[3 * i + 2]) * (p16[3 * i + 2] - p32[3 * i + 2]));
      std::sort(d.begin(), d.end());
      std::printf("bfloat16 D against float32 (these random weights): points differ by median %.4f mm, p99 %.4f, "
                  "max %.4f\n", d[d.size() / 2], d[size_t(0.99 * double(d.size() - 1))], d.back());
    } else {
      std::printf("bfloat16 D against float32: %zu against %zu points kept\n", p16.size() / 3, p32.size() / 3);
    }
  }
  if (name == "paper")
    std::printf("paper target: full M <= 1500 ms (official PyTorch ~7300 ms here): %s, %.1fx faster than the anchor\n",
                tt <= 1500 ? "met" : "MISSED", 7300.0 / tt);
  if (name == "compact")
    std::printf("compact target: full M <= 100 ms at 10k roots: %s\n", tt <= 100 ? "met" : "MISSED");
}

}  // namespace

int main(int argc, char** argv) {
  perm::exec_with_omp_defaults(argv);  // passive OpenMP waits unless OMP_WAIT_POLICY is set (perm/system.h)
  std::string which = "all";
  int reps = 3;
  size_t roots = 10000;
  std::string bf16 = "auto";
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string a = argv[i];
    if (a == "--config") which = argv[i + 1];
    else if (a == "--reps") reps = std::max(1, std::atoi(argv[i + 1]));
    else if (a == "--roots") roots = size_t(std::max(1, std::atoi(argv[i + 1])));
    else if (a == "--bf16" && (std::string(argv[i + 1]) == "auto" || std::string(argv[i + 1]) == "off" ||
                               std::string(argv[i + 1]) == "on"))
      bf16 = argv[i + 1];
    else {
      std::fprintf(stderr, "usage: perm_bench_model [--config paper|compact|tiny|all] [--reps N] [--roots N] "
                           "[--bf16 auto|off|on]\n");
      return 2;
    }
  }
  const Head head = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  const StrandCodec codec = bench_codec();
  const double rate = gemm_rate();
  std::printf("machine GEMM rate (1024³ float, %s kernels, all threads): %.1f GFLOP/s\n",
              system_info().kernel_isa.c_str(), rate);
  // bfloat16 D: "auto" runs each configuration in float32 and, where the CPU has AVX512-BF16, again with D in
  // bfloat16; "on" only the latter; "off" only float32.
  const bool has_bf16 = nn::bf16_convolutions_available();
  if (bf16 == "on" && !has_bf16) std::printf("this CPU has no AVX512-BF16: D runs in float32 (--bf16 on ignored)\n");
  for (const std::string name : {"compact", "paper", "tiny"}) {
    if (!(which == "all" ? name != "tiny" : which == name)) continue;
    if (bf16 != "on" || !has_bf16) run(name, reps, roots, head, codec, rate, false);
    if (bf16 != "off" && has_bf16) run(name, reps, roots, head, codec, rate, true);
  }
  return 0;
}
