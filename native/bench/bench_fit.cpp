// Image-fit benchmarks: the soft rasteriser forward and forward + backward for 10k strands x 100 points at
// 512^2 (target: well under a second on 2 cores), the Gabor orientation map of a 512^2 image, and one
// image-loss evaluation with gradient. Strands: a groom grown on our head, seen from the front.
#include <benchmark/benchmark.h>

#include <random>

#include "perm/fit.h"
#include "perm/groom.h"
#include "perm/scalp.h"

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

}  // namespace

BENCHMARK(BM_RasterForward)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_RasterForwardBackward)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_OrientationMap)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ImageLossWithGradient)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_MAIN();
