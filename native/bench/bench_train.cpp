// Benchmarks of the training data side: texture fitting (its parts: decode GEMM, L_geo with gradient,
// the gradient GEMM) and the codec trainer. Figures: strands/s and seconds per fit.
#include <benchmark/benchmark.h>

#include <memory>

#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/hair.h"
#include "perm/scalp.h"
#include "perm/train/codec_train.h"
#include "perm/texture_fit.h"
#include "bench_main.h"

namespace {

struct Fixture {
  perm::Head head = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  perm::StrandCodec codec;
  perm::Strands strands;
  Fixture() {
    perm::train::CodecTrainOptions o;
    o.styles = 16, o.strands_per_style = 2000;
    codec = perm::train::train_codec(head, o);
    const perm::groom::Environment env = perm::groom::head_environment(head);
    strands = perm::train::groom_strands(head, env, perm::groom::sample_style(perm::train::held_out_seed(1)), 10000);
  }
};
Fixture& fixture() {
  static Fixture f;
  return f;
}

void BM_GeoLossWithGradient(benchmark::State& state) {
  Fixture& f = fixture();
  perm::Strands pred = f.strands;
  for (float& x : pred.points) x += 1e-4f;
  std::vector<float> grad(pred.points.size());
  for (auto _ : state) benchmark::DoNotOptimize(perm::geo_loss(pred, f.strands, grad.data()));
  state.SetItemsProcessed(state.iterations() * int64_t(f.strands.num_strands()));
}
BENCHMARK(BM_GeoLossWithGradient)->Unit(benchmark::kMillisecond);

void BM_DecodeInto(benchmark::State& state) {
  Fixture& f = fixture();
  const perm::RowMatrixXf c = f.codec.encode(f.strands);
  perm::Strands out = perm::Strands::uniform(f.strands.num_strands(), 100);
  for (auto _ : state) f.codec.decode_into(c.data(), 64, f.strands.num_strands(), 64, nullptr, out.points.data());
  state.SetItemsProcessed(state.iterations() * int64_t(f.strands.num_strands()));
}
BENCHMARK(BM_DecodeInto)->Unit(benchmark::kMillisecond);

// One 256x256 fit of a 10k-strand groom with state.range(0) Adam steps.
void BM_FitTexture(benchmark::State& state) {
  Fixture& f = fixture();
  perm::TextureFitOptions o;
  o.iterations = int(state.range(0));
  double before = 0, after = 0;
  for (auto _ : state) {
    const perm::TextureFit fit = perm::fit_texture(f.strands, f.head, f.codec, o);
    before = fit.position_error_initial, after = fit.position_error_final;
  }
  state.counters["pos_err_before_mm"] = 1e3 * before;
  state.counters["pos_err_after_mm"] = 1e3 * after;
  state.SetItemsProcessed(state.iterations() * int64_t(f.strands.num_strands()) * std::max<int64_t>(1, state.range(0)));
}
BENCHMARK(BM_FitTexture)->Arg(0)->Arg(20)->Unit(benchmark::kMillisecond)->Iterations(1);

void BM_TrainCodec(benchmark::State& state) {
  Fixture& f = fixture();
  perm::train::CodecTrainOptions o;
  o.styles = 8, o.strands_per_style = 2000;
  for (auto _ : state) benchmark::DoNotOptimize(perm::train::train_codec(f.head, o));
  state.SetItemsProcessed(state.iterations() * 8 * 2000);
}
BENCHMARK(BM_TrainCodec)->Unit(benchmark::kMillisecond)->Iterations(1);

}  // namespace

PERM_BENCHMARK_MAIN()
