// Image-fit benchmarks: the soft rasteriser forward and forward + backward for 10k strands x 100 points at
// 512^2 (target: well under a second on 2 cores), the Gabor orientation map of a 512^2 image, and one
// image-loss evaluation with gradient. Strands: a groom grown on our head, seen from the front.
// Whole fits, one run each (issue 7 targets, printed, never asserted): fit_3d of a held-out groom-engine
// style on the compact model at 10k roots (target <= 60 s on 2 cores) and the model-side image fit at 512^2
// (target <= 3 min), both with their default options. The model is the random compact one (seed 0, the
// shipped codec) until a trained one exists: the time per step does not depend on the weights.
#include <benchmark/benchmark.h>

#include <chrono>
#include <ctime>
#include <random>

#include "perm/codec.h"
#include "perm/fit.h"
#include "perm/fit/fit3d.h"
#include "perm/fit/image_fit_model.h"
#include "perm/groom.h"
#include "perm/hair.h"
#include "perm/model/perm.h"
#include "perm/scalp.h"
#include "perm/train/dataset.h"
#include "bench_main.h"

namespace {

const perm::Head& head() {
  static const perm::Head h = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

const perm::Strands& groom_10k() {
  static const perm::Strands s = [] {
    const perm::RootSet roots = head().sample_roots(10000, 1);
    const perm::groom::Style style = perm::groom::sample_style(3, perm::groom::Family::long_straight);
    return perm::groom::grow(style, perm::groom::head_environment(head()), roots, perm::groom::GrowOptions{});
  }();
  return s;
}

perm::fit::Camera front(int size) {
  const float eye[3] = {0, -0.75f, 0.0f}, target[3] = {0, 0, -0.02f}, up[3] = {0, 0, 1};
  return perm::fit::Camera::look_at(eye, target, up, 35, size, size);
}

void BM_RasterForward(benchmark::State& state) {
  const perm::Strands& s = groom_10k();
  const perm::fit::Camera c = front(int(state.range(0)));
  for (auto _ : state) {
    perm::fit::RasterOutput r = perm::fit::rasterize(s, c);
    benchmark::DoNotOptimize(r.alpha.data());
  }
  state.counters["strands"] = double(s.num_strands());
  state.counters["points"] = double(s.num_points());
}

void BM_RasterForwardBackward(benchmark::State& state) {
  const perm::Strands& s = groom_10k();
  const perm::fit::Camera c = front(int(state.range(0)));
  const size_t np = size_t(c.width) * c.height;
  perm::fit::RasterGrad g;
  g.alpha.assign(np, 0.1f);
  g.orientation.assign(2 * np, 0.05f);
  std::vector<float> grad;
  for (auto _ : state) {
    const perm::fit::RasterOutput r = perm::fit::rasterize(s, c);
    perm::fit::rasterize_backward(s, c, {}, r, g, grad);
    benchmark::DoNotOptimize(grad.data());
  }
}

void BM_OrientationMap(benchmark::State& state) {
  const int n = int(state.range(0));
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(0, 1);
  std::vector<float> img(size_t(n) * n);
  for (float& v : img) v = u(rng);
  for (auto _ : state) {
    perm::fit::OrientationMap m = perm::fit::orientation_map(img, n, n);
    benchmark::DoNotOptimize(m.phi.data());
  }
}

void BM_ImageLossWithGradient(benchmark::State& state) {
  const perm::Strands& s = groom_10k();
  const perm::fit::Camera c = front(512);
  perm::fit::ImageTarget t;
  t.width = t.height = 512;
  const perm::fit::RasterOutput r = perm::fit::rasterize(s, c);
  t.mask = r.alpha;
  for (float& v : t.mask) v = v > 0.5f ? 1.0f : 0.0f;
  t.orientation.width = t.orientation.height = 512;
  t.orientation.phi.assign(t.mask.size(), 1.5f);
  t.orientation.confidence.assign(t.mask.size(), 0.8f);
  const std::vector<float> rest = perm::fit::rest_lengths(s);
  std::vector<float> grad;
  for (auto _ : state) {
    const perm::fit::ImageLossTerms L = perm::fit::image_loss(s, c, t, {}, {}, &head().sdf_grid(), &rest, &grad);
    benchmark::DoNotOptimize(L.total);
  }
}

perm::model::PermModel& compact_model() {
  static perm::model::PermModel m = [] {
    // As `perm model random --config compact --seed 0 --codec assets/models/codec.safetensors`.
    perm::model::PermModel pm(perm::model::config_by_name("compact"));
    pm.init(0, perm::StrandCodec::load(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors"));
    pm.set_head(head());
    return pm;
  }();
  return m;
}

// Held-out groom-engine style 0 (never in training), 10k roots x 100 points.
const perm::Strands& held_out_10k() {
  static const perm::Strands s = [] {
    const perm::RootSet roots = head().sample_roots(10000, 0);
    const perm::groom::Style style = perm::groom::sample_style(perm::train::held_out_seed(0));
    perm::groom::GrowOptions go;
    go.points = 100;
    return perm::groom::grow(style, perm::groom::head_environment(head()), roots, go);
  }();
  return s;
}

void BM_Fit3DCompact10k(benchmark::State& state) {
  perm::model::PermModel& m = compact_model();
  const perm::Strands& target = held_out_10k();
  const perm::fit::Fit3DOptions opt;
  perm::fit::Fit3DResult r;
  const std::clock_t c0 = std::clock();  // process CPU time: wall on this shared machine is mostly waiting
  for (auto _ : state) r = perm::fit::fit_3d(m, head(), target, opt);
  state.counters["cpu_s_per_fit"] = double(std::clock() - c0) / CLOCKS_PER_SEC;
  state.counters["roots"] = double(target.num_strands());
  state.counters["steps"] = double(opt.warmup_steps + opt.steps);
  state.counters["s_per_fit"] = r.seconds;
  state.counters["ms_per_step"] = 1e3 * r.seconds / double(opt.warmup_steps + opt.steps);
  state.counters["pos_err_mm"] = 1e3 * r.position_error;
}

void BM_ImageFitModel512(benchmark::State& state) {
  perm::model::PermModel& m = compact_model();
  const int n = 512;
  const perm::fit::Camera c = front(n);
  // Target: the held-out groom's visible hair (mask) and the Gabor map of its coverage image.
  const std::vector<float> occ = perm::fit::occluder_depth(head().bvh(), c);
  perm::fit::RasterOptions ro;
  ro.occluder = &occ;
  const perm::fit::RasterOutput t = perm::fit::rasterize(held_out_10k(), c, ro);
  perm::fit::ImageTarget target;
  target.width = target.height = n;
  target.mask.resize(t.alpha.size());
  for (size_t i = 0; i < t.alpha.size(); ++i) target.mask[i] = t.alpha[i] > 0.5f ? 1.0f : 0.0f;
  target.orientation = perm::fit::orientation_map(t.alpha, n, n);
  const perm::RootSet roots = head().sample_roots(4000, 0);  // perm fit-image --model's default
  perm::fit::LatentImageFitOptions opt;
  opt.raster.occluder = &occ;
  perm::fit::LatentImageFitResult r;
  const std::clock_t c0 = std::clock();
  for (auto _ : state)
    r = perm::fit::fit_image_latents(m, roots.positions, c, target, &head().sdf_grid(), opt);
  state.counters["cpu_s_per_fit"] = double(std::clock() - c0) / CLOCKS_PER_SEC;
  state.counters["roots"] = double(roots.positions.size() / 3);
  state.counters["steps"] = double(opt.warmup_steps + opt.steps);
  state.counters["s_per_fit"] = r.seconds;
  state.counters["ms_per_step"] = 1e3 * r.seconds / double(opt.warmup_steps + opt.steps);
  state.counters["iou_before"] = r.initial.iou;
  state.counters["iou_after"] = r.best.iou;
}

}  // namespace

BENCHMARK(BM_RasterForward)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_RasterForwardBackward)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_OrientationMap)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ImageLossWithGradient)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_Fit3DCompact10k)->Iterations(1)->Unit(benchmark::kSecond)->UseRealTime();
BENCHMARK(BM_ImageFitModel512)->Iterations(1)->Unit(benchmark::kSecond)->UseRealTime();
PERM_BENCHMARK_MAIN()
