// model: the assembled Perm model. Configurations (paper counts, JSON), model files (round trip, every
// kind of bad file), M(θ, β, R) against a straightforward re-computation, cache correctness, filtering,
// gradients of the whole M against central differences, latent sampling incl. numpy's legacy stream.
#include <gtest/gtest.h>

#include <filesystem>

#include <algorithm>
#include <array>
#include <numeric>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <omp.h>
#include <string>
#include <vector>

#include "test_util.h"
#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "perm/texture.h"

using namespace perm;
using namespace perm::model;

namespace {

const Head& head() {
  static Head h = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

// A 64-coefficient codec fitted on smooth random strands hanging from the origin (~15 cm, wavy).
const StrandCodec& test_codec() {
  static StrandCodec c = [] {
    nn::Rng rng(7);
    const size_t n = 400;
    Strands s = Strands::uniform(n, kStrandSamples);
    for (size_t i = 0; i < n; ++i) {
      float a[3][4];
      for (auto& row : a)
        for (float& v : row) v = rng.normal();
      for (int q = 0; q < kStrandSamples; ++q) {
        const float t = q / 99.f;
        float* p = s.points.data() + (i * kStrandSamples + q) * 3;
        for (int d = 0; d < 3; ++d)
          p[d] = 0.01f * t * (a[d][0] + a[d][1] * std::sin(6.f * t) + a[d][2] * std::cos(11.f * t) +
                              0.3f * a[d][3] * std::sin(29.f * t));
        p[2] -= 0.15f * t;
      }
    }
    CodecFitter f;
    f.add(s);
    return f.finish(kMaxCoeffs);
  }();
  return c;
}

PermModel tiny_model(uint64_t seed = 1) {
  PermModel m(tiny_config());
  m.init(seed, test_codec());
  m.set_head(head());
  return m;
}

std::vector<float> test_roots(size_t n, uint64_t seed = 3) { return head().sample_roots(n, seed).positions; }

std::string tmp_path(const std::string& name) { return ::testing::TempDir() + "perm_model_" + name; }

// θ as W+ [theta_ws, w_dim] (a copy).
nn::Tensor theta_wplus_of(const PermModel& m, const nn::Tensor& theta) { return m.theta_wplus(theta); }

std::vector<uint8_t> file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

using perm_test::error_of;

}  // namespace

// ---- configurations -----------------------------------------------------------------------------------------

TEST(ModelPerm, PaperConfigurationHasThePublishedParameterCounts) {
  PermModel m(paper_config());
  auto c = m.parameter_counts();
  EXPECT_EQ(c[0], 26267066);
  EXPECT_EQ(c[1], 17268430);
  EXPECT_EQ(c[2], 55061694);
  EXPECT_EQ(m.config().theta_ws(), 8);
  EXPECT_EQ(m.config().beta_ws(), 14);
  // The loader's size check is a true lower bound (and not a trivial one).
  const double lb = min_parameter_count(paper_config()), n = double(c[0] + c[1] + c[2]);
  EXPECT_LE(lb, n);
  EXPECT_GT(lb, 0.7 * n);
  for (const auto& cfg : {compact_config(), tiny_config()}) {
    PermModel small(cfg);
    auto k = small.parameter_counts();
    EXPECT_LE(min_parameter_count(cfg), double(k[0] + k[1] + k[2])) << cfg.name;
  }
}

TEST(ModelPerm, AConfigurationTooBigForItsFileIsRefusedBeforeAllocating) {
  PermModel m = tiny_model();
  const std::string path = tmp_path("grow.safetensors");
  m.save(path);
  TensorFile f = read_safetensors(path);
  auto j = nlohmann::json::parse(f.metadata["config"]);
  j["residual"]["img_resolution"] = 4096;
  j["superres"]["resolution"] = 4096;
  j["residual"]["channel_max"] = 4096;
  j["residual"]["channel_base"] = 1 << 24;
  f.metadata["config"] = j.dump();
  const auto bytes = serialize_safetensors(f);
  const std::string e = error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "big.safetensors"); });
  EXPECT_NE(e.find("needs at least"), std::string::npos) << e;
  std::remove(path.c_str());
}

TEST(ModelPerm, CompactAndTinyScalpMapsAreOurHeads) {
  for (const auto& cfg : {compact_config(), tiny_config()}) {
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(cfg.centroid[k], head().centroid()[k], 1e-6) << cfg.name;
    EXPECT_NEAR(cfg.bounds.u_min, head().scalp_bounds().u_min, 1e-6);
    EXPECT_NEAR(cfg.bounds.u_max, head().scalp_bounds().u_max, 1e-6);
    EXPECT_NEAR(cfg.bounds.v_min, head().scalp_bounds().v_min, 1e-6);
    EXPECT_NEAR(cfg.bounds.v_max, head().scalp_bounds().v_max, 1e-6);
  }
}

TEST(ModelPerm, ConfigJsonRoundTripsAndBadFieldsAreNamed) {
  for (const auto& cfg : {paper_config(), compact_config(), tiny_config()}) {
    PermConfig back = PermConfig::from_json(cfg.to_json());
    EXPECT_EQ(back.to_json(), cfg.to_json());
  }
  auto j = nlohmann::json::parse(tiny_config().to_json());
  j["guide"]["w_dim"] = "wide";
  EXPECT_NE(error_of([&] { PermConfig::from_json(j.dump()); }).find("config.guide.w_dim"), std::string::npos);
  j = nlohmann::json::parse(tiny_config().to_json());
  j["superres"]["resolution"] = 64;  // != residual.img_resolution
  EXPECT_NE(error_of([&] { PermConfig::from_json(j.dump()); }).find("superres.resolution"), std::string::npos);
  j = nlohmann::json::parse(tiny_config().to_json());
  j["residual"]["img_channels"] = 53;
  EXPECT_NE(error_of([&] { PermConfig::from_json(j.dump()); }).find("residual.img_channels"), std::string::npos);
  EXPECT_NE(error_of([&] { PermConfig::from_json("{not json"); }).find("not valid JSON"), std::string::npos);
  EXPECT_THROW(config_by_name("huge"), std::invalid_argument);
}

// ---- M(θ, β, R) ---------------------------------------------------------------------------------------------

// The output against a re-computation written here from the networks' own outputs: nearest texel by the
// spherical map, 64 coefficients = [F(G(θ)) | D(β)], decode with the codec, add the root.
TEST(ModelPerm, GenerateMatchesAStraightforwardAssembly) {
  PermModel m = tiny_model();
  auto [theta, beta] = m.sample(5);
  const auto roots = test_roots(300);
  FilterOptions off;
  off.enabled = false;
  const PermOutput& out = m.generate(theta, beta, roots.data(), 300, off);
  ASSERT_EQ(out.strands.num_strands(), 300u);

  const PermConfig& cfg = m.config();
  const int R = cfg.texture_resolution();
  auto gt = model::PermNetworks::guide(m).synthesize(theta.reshape({1, cfg.theta_ws(), cfg.guide.w_dim}));
  nn::Tensor low = model::PermNetworks::superres(m).forward(gt.image, gt.mask);
  nn::Tensor high = model::PermNetworks::residual(m).synthesize(beta.reshape({1, cfg.beta_ws(), cfg.residual.w_dim})).image;
  // Our head's scalp map = the tiny config's, so the texture module's nearest_texels must agree.
  const auto texel = nearest_texels(head(), roots.data(), 300, R);
  float worst = 0;
  for (size_t i = 0; i < 300; ++i) {
    ASSERT_EQ(m.root_texels()[i], texel[i]);
    std::vector<float> c(kMaxCoeffs);
    for (int k = 0; k < kGuideCoeffs; ++k) c[k] = low[int64_t(k) * R * R + texel[i]];
    for (int k = 0; k < kResidualCoeffs; ++k) c[kGuideCoeffs + k] = high[int64_t(k) * R * R + texel[i]];
    std::vector<float> pts(kStrandSamples * 3);
    m.codec().decode_into(c.data(), kMaxCoeffs, 1, kMaxCoeffs, roots.data() + 3 * i, pts.data());
    for (int q = 0; q < kStrandSamples * 3; ++q)
      worst = std::max(worst, std::fabs(pts[q] - out.strands.points[i * kStrandSamples * 3 + q]));
  }
  EXPECT_LT(worst, 1e-5f);
  // Guide strands: one per guide texel, rooted on the head.
  EXPECT_EQ(out.guide_strands.num_strands(), size_t(cfg.guide_resolution() * cfg.guide_resolution()));
  EXPECT_EQ(m.guide_misses(), 0u);
}

TEST(ModelPerm, CachedStagesGiveTheUncachedResult) {
  PermModel a = tiny_model(), b = tiny_model();
  auto [t1, b1] = a.sample(1);
  auto [t2, b2] = a.sample(2);
  const auto r1 = test_roots(200, 1), r2 = test_roots(250, 2);
  a.generate(t1, b1, r1.data(), 200);
  // β only: G and F must not rerun.
  const PermOutput& o1 = a.generate(t1, b2, r1.data(), 200);
  EXPECT_EQ(o1.timings_ms.count("guide"), 0u);
  EXPECT_EQ(o1.timings_ms.count("residual"), 1u);
  const std::vector<float> beta_only = o1.strands.points;
  // θ only.
  const PermOutput& o2 = a.generate(t2, b2, r1.data(), 200);
  EXPECT_EQ(o2.timings_ms.count("guide"), 1u);
  EXPECT_EQ(o2.timings_ms.count("residual"), 0u);
  const std::vector<float> theta_only = o2.strands.points;
  // Roots only.
  const PermOutput& o3 = a.generate(t2, b2, r2.data(), 250);
  EXPECT_EQ(o3.timings_ms.count("guide") + o3.timings_ms.count("residual"), 0u);
  EXPECT_EQ(o3.timings_ms.count("roots"), 1u);
  const std::vector<float> roots_only = o3.strands.points;

  EXPECT_EQ(b.generate(t1, b2, r1.data(), 200).strands.points, beta_only);
  b.invalidate();
  EXPECT_EQ(b.generate(t2, b2, r1.data(), 200).strands.points, theta_only);
  b.invalidate();
  EXPECT_EQ(b.generate(t2, b2, r2.data(), 250).strands.points, roots_only);
}

TEST(ModelPerm, Bf16ResidualStaysCloseToFloat32AndBackwardIsTheFloat32Ones) {
  // residual_bf16: D's inference in bfloat16 where the CPU has AVX512-BF16. Off: the float32 bits. On: close to
  // them but not equal (it ran), switching drops the cached β stage, θ's branch is untouched, and backward()
  // differentiates the float32 D (the decode is linear, so its gradients are those after a float32 generate).
  PermModel a = tiny_model(), b = tiny_model();
  auto [t1, b1] = a.sample(1);
  const auto r = test_roots(300, 1);
  FilterOptions all;
  all.enabled = false;  // the same strands in both precisions
  const std::vector<float> f32 = b.generate(t1, b1, r.data(), 300, all).strands.points;
  const std::vector<float> guides = b.last_output().guide_strands.points;
  EXPECT_FALSE(a.residual_bf16());
  EXPECT_EQ(a.generate(t1, b1, r.data(), 300, all).strands.points, f32);
  a.set_residual_bf16(true);
  EXPECT_TRUE(a.residual_bf16());
  const PermOutput& o = a.generate(t1, b1, r.data(), 300, all);
  EXPECT_EQ(o.timings_ms.count("residual"), 1u) << "switching must rerun D";
  EXPECT_EQ(o.timings_ms.count("guide"), 0u) << "and only D";
  EXPECT_EQ(o.guide_strands.points, guides);
  ASSERT_EQ(o.strands.points.size(), f32.size());
  double worst = 0;
  for (size_t i = 0; i < f32.size(); ++i) worst = std::max(worst, std::fabs(double(o.strands.points[i]) - f32[i]));
  if (nn::bf16_convolutions_available()) {
    EXPECT_GT(worst, 0.0) << "bfloat16 D gave the float32 bits: it did not run";
    EXPECT_LT(worst, 1e-3) << "a point moved more than 1 mm";
  } else {
    EXPECT_EQ(worst, 0.0) << "without AVX512-BF16 the setting must change nothing";
  }
  std::vector<float> g(f32.size());
  for (size_t i = 0; i < g.size(); ++i) g[i] = 0.01f * float(int(i % 7) - 3);
  const auto from16 = a.backward(g.data());
  const auto from32 = b.backward(g.data());
  EXPECT_EQ(std::vector<float>(from16.second.begin(), from16.second.end()),
            std::vector<float>(from32.second.begin(), from32.second.end()));
  EXPECT_EQ(std::vector<float>(from16.first.begin(), from16.first.end()),
            std::vector<float>(from32.first.begin(), from32.first.end()));
  a.set_residual_bf16(false);
  EXPECT_EQ(a.generate(t1, b1, r.data(), 300, all).strands.points, f32) << "back to the float32 bits";
}

TEST(ModelPerm, TakenStrandsAreTheOutputsAndReusedStorageGivesTheSameStrands) {
  // take_strands() moves the strands out (front ends hand them over without a copy); reuse_strands() gives
  // the model a used buffer to decode the next call into. The floats must be those of a fresh model.
  PermModel a = tiny_model(), b = tiny_model();
  auto [t1, b1] = a.sample(1);
  auto [t2, b2] = a.sample(2);
  const auto r1 = test_roots(300, 1);
  const std::vector<float> want1 = b.generate(t1, b1, r1.data(), 300).strands.points;
  const std::vector<float> want2 = b.generate(t1, b2, r1.data(), 300).strands.points;
  const std::vector<int32_t> kept2 = b.last_output().kept;
  ASSERT_NE(want1, want2);

  a.generate(t1, b1, r1.data(), 300);
  Strands first = a.take_strands();
  EXPECT_EQ(first.points, want1);
  EXPECT_EQ(first.num_strands(), a.last_output().kept.size());
  EXPECT_TRUE(a.last_output().strands.points.empty());  // moved out, not copied
  EXPECT_FALSE(a.last_output().kept.empty());           // the rest of the output stays
  const float* storage = first.points.data();
  EXPECT_EQ(a.reuse_strands(std::move(first)).points.capacity(), 0u);  // kept: nothing comes back
  const PermOutput& o = a.generate(t1, b2, r1.data(), 300);
  EXPECT_EQ(o.strands.points, want2);
  EXPECT_EQ(o.kept, kept2);
  EXPECT_EQ(o.strands.points.data(), storage);  // decoded into the given buffer's pages
  // backward() needs only what stays: the same gradients with or without the strands taken.
  std::vector<float> g(o.strands.points.size(), 0.01f);
  const auto with = a.backward(g.data());
  (void)a.take_strands();
  const auto without = a.backward(g.data());
  EXPECT_EQ(std::vector<float>(with.first.begin(), with.first.end()),
            std::vector<float>(without.first.begin(), without.first.end()));
  // A smaller buffer than the model's own is not taken in place of it.
  a.generate(t1, b1, r1.data(), 300);
  const float* own = a.last_output().strands.points.data();
  Strands small = Strands::uniform(1, kStrandSamples);
  const float* small_data = small.points.data();
  EXPECT_EQ(a.reuse_strands(std::move(small)).points.data(), small_data);  // handed back, not kept
  a.generate(t1, b2, r1.data(), 300);
  EXPECT_EQ(a.last_output().strands.points.data(), own);
  EXPECT_EQ(a.last_output().strands.points, want2);
}

TEST(ModelPerm, BranchesSideBySideGiveTheSequentialResult) {
  // With 2–3 threads generate() runs G→F and D concurrently, one thread each; with 1 or >= 4 it runs them in
  // turn over every thread. Every output must be the same floats.
  PermModel m = tiny_model(5);
  auto [theta, beta] = m.sample(11);
  auto [theta2, beta2] = m.sample(12);
  const auto roots = test_roots(400);
  const int keep = omp_get_max_threads();
  auto run = [&](int threads, const nn::Tensor& t, const nn::Tensor& b) {
    omp_set_num_threads(threads);
    m.invalidate();
    PermOutput o = m.generate(t, b, roots.data(), 400);
    omp_set_num_threads(keep);
    return o;
  };
  const PermOutput one = run(1, theta, beta), two = run(2, theta, beta), three = run(3, theta, beta),
                   four = run(4, theta, beta);
  EXPECT_FALSE(one.branches_concurrent);
  EXPECT_TRUE(two.branches_concurrent);
  EXPECT_TRUE(three.branches_concurrent);
  EXPECT_FALSE(four.branches_concurrent);
  for (const PermOutput* r : {&two, &three, &four}) {
    EXPECT_EQ(r->strands.points, one.strands.points);
    EXPECT_EQ(r->guide_strands.points, one.guide_strands.points);
    EXPECT_EQ(r->texture.max_abs_diff(one.texture), 0.f);
    EXPECT_EQ(r->mask.max_abs_diff(one.mask), 0.f);
    EXPECT_EQ(r->kept, one.kept);
    EXPECT_EQ(r->timings_ms.count("guide") + r->timings_ms.count("superres") + r->timings_ms.count("residual"), 3u);
  }
  // Only one latent changed: no side by side, and the caches still give the uncached result.
  omp_set_num_threads(2);
  m.invalidate();
  m.generate(theta, beta, roots.data(), 400);
  const PermOutput& beta_only = m.generate(theta, beta2, roots.data(), 400);
  EXPECT_FALSE(beta_only.branches_concurrent);
  const std::vector<float> cached = beta_only.strands.points;
  const PermOutput& theta_step = m.generate(theta2, beta2, roots.data(), 400);
  EXPECT_FALSE(theta_step.branches_concurrent);
  const std::vector<float> theta_only = theta_step.strands.points;
  omp_set_num_threads(keep);
  EXPECT_EQ(run(1, theta, beta2).strands.points, cached);
  EXPECT_EQ(run(1, theta2, beta2).strands.points, theta_only);
}

TEST(ModelPerm, DeterministicAndSeedsDiffer) {
  PermModel a = tiny_model(3), b = tiny_model(3), c = tiny_model(4);
  auto [ta, ba] = a.sample(9, 0.7f);
  auto [tb, bb] = b.sample(9, 0.7f);
  EXPECT_EQ(ta.max_abs_diff(tb), 0.f);
  EXPECT_EQ(ba.max_abs_diff(bb), 0.f);
  const auto roots = test_roots(100);
  EXPECT_EQ(a.generate(ta, ba, roots.data(), 100).strands.points, b.generate(tb, bb, roots.data(), 100).strands.points);
  auto [tc, bc] = c.sample(9, 0.7f);
  EXPECT_NE(c.generate(tc, bc, roots.data(), 100).strands.points, a.generate(ta, ba, roots.data(), 100).strands.points);
  // θ and β come from independent streams by default, from one shared vector in the official mode.
  EXPECT_GT(a.sample_beta(9).reshape({-1}).max_abs_diff(a.sample_beta(10).reshape({-1})), 0.1f);
}

TEST(ModelPerm, TruncationPullsThetaTowardTheAverage) {
  PermModel m = tiny_model();
  nn::Tensor avg = m.theta_avg(), t1 = m.sample_theta(4, 1.f), t0 = m.sample_theta(4, 0.f), th = m.sample_theta(4, 0.5f);
  EXPECT_LT(t0.max_abs_diff(avg), 1e-6f);
  for (int64_t i = 0; i < th.numel(); ++i) EXPECT_NEAR(th[i], 0.5f * (avg[i] + t1[i]), 1e-5f);
}

TEST(ModelPerm, LegacyRandnIsNumpysStream) {
  // np.random.RandomState(0).randn(4) and RandomState(42).randn(2) (published in countless tutorials).
  auto r0 = legacy_randn(0, 4);
  EXPECT_NEAR(r0[0], 1.764052345967664, 1e-12);
  EXPECT_NEAR(r0[1], 0.4001572083672233, 1e-12);
  EXPECT_NEAR(r0[2], 0.9787379841057392, 1e-12);
  EXPECT_NEAR(r0[3], 2.240893199201458, 1e-12);
  auto r42 = legacy_randn(42, 2);
  EXPECT_NEAR(r42[0], 0.4967141530112327, 1e-12);
  EXPECT_NEAR(r42[1], -0.13826430117118466, 1e-12);
}

TEST(ModelPerm, SharedDrawUsesOneVectorForThetaAndBeta) {
  PermModel m = tiny_model();
  auto [theta, beta] = m.sample(11, 1.f, true);
  const auto r = legacy_randn(11, 32);
  for (int w = 0; w < m.config().beta_ws(); ++w)
    for (int i = 0; i < 32; ++i) EXPECT_EQ(beta.at({w, i}), float(r[i]));
  nn::Tensor z({1, 32});
  for (int i = 0; i < 32; ++i) z[i] = float(r[i]);
  nn::Tensor w = m.map(z);
  for (int i = 0; i < 32; ++i) EXPECT_EQ(theta.at({0, i}), w[i]);
}

TEST(ModelPerm, LatentShapesAreValidated) {
  PermModel m = tiny_model();
  auto [t, b] = m.sample(0);
  const auto roots = test_roots(10);
  EXPECT_NE(error_of([&] { m.generate(nn::Tensor::zeros({3, 32}), b, roots.data(), 10); }).find("theta"), std::string::npos);
  nn::Tensor bad = b.clone();
  bad[5] = NAN;
  EXPECT_NE(error_of([&] { m.generate(t, bad, roots.data(), 10); }).find("beta"), std::string::npos);
  std::vector<float> r = roots;
  r[4] = INFINITY;
  EXPECT_NE(error_of([&] { m.generate(t, b, r.data(), 10); }).find("root 1"), std::string::npos);
  // W (one vector) is accepted and broadcast.
  nn::Tensor w = nn::Tensor::zeros({32});
  EXPECT_NO_THROW(m.generate(w, w, roots.data(), 10));
}

TEST(ModelPerm, FilteringDropsBaldAndShortStrandsAndReportsThem) {
  PermModel m = tiny_model();
  auto [t, b] = m.sample(2);
  const auto roots = test_roots(400);
  FilterOptions f;
  f.min_length = 0;
  f.mask_threshold = -1.f;  // nothing is bald
  EXPECT_EQ(m.generate(t, b, roots.data(), 400, f).report.kept, 400u);
  f.mask_threshold = 2.f;  // everything is bald
  const PermOutput& all_bald = m.generate(t, b, roots.data(), 400, f);
  EXPECT_EQ(all_bald.report.bald, 400u);
  EXPECT_EQ(all_bald.strands.num_strands(), 0u);
  // A threshold between the mask's extremes keeps exactly the roots whose nearest guide texel passes.
  f.mask_threshold = 0.5f;
  const PermOutput& half = m.generate(t, b, roots.data(), 400, f);
  size_t expect_bald = 0;
  for (size_t i = 0; i < 400; ++i) {
    const int64_t tex = m.root_texels()[i];
    const int64_t gi = model::PermNetworks::superres(m).knn_index()[size_t(tex) * m.config().superres.knn];
    expect_bald += half.mask[gi] < 0.5f;
  }
  EXPECT_EQ(half.report.bald, expect_bald);
  EXPECT_EQ(half.report.kept + half.report.bald, 400u);
  // Short strands: a minimum length above every strand's drops them all, and kept[] indexes the roots.
  f.mask_threshold = -1.f;
  f.min_length = 0.f;
  const PermOutput& all = m.generate(t, b, roots.data(), 400, f);
  std::vector<double> lengths;
  for (size_t i = 0; i < 400; ++i) {
    const float* p = all.strands.points.data() + i * kStrandSamples * 3;
    double len = 0;
    for (int q = 1; q < kStrandSamples; ++q)
      len += std::hypot(double(p[3 * q]) - p[3 * q - 3], double(p[3 * q + 1]) - p[3 * q - 2],
                        double(p[3 * q + 2]) - p[3 * q - 1]);
    lengths.push_back(len);
  }
  std::vector<double> sorted = lengths;
  std::sort(sorted.begin(), sorted.end());
  // A threshold between two distinct lengths near the median (roots sharing a texel have equal lengths).
  size_t k = 200;
  while (k < 399 && sorted[k] - sorted[k - 1] < 1e-6) ++k;
  ASSERT_GT(sorted[k] - sorted[k - 1], 1e-6);
  f.min_length = float(0.5 * (sorted[k - 1] + sorted[k]));
  const PermOutput& longer = m.generate(t, b, roots.data(), 400, f);
  EXPECT_EQ(longer.report.short_strands, k);
  for (size_t j = 0; j < longer.kept.size(); ++j) EXPECT_GE(lengths[longer.kept[j]], f.min_length);
  EXPECT_EQ(longer.strands.points[0], roots[3 * longer.kept[0]]);
}

// d loss / d θ and d loss / d β (W+) of L = Σ a·points + Σ b·texture, against central differences.
TEST(ModelPerm, GradientsOfTheWholeModelMatchFiniteDifferences) {
  PermModel m = tiny_model(8);
  auto [theta, beta] = m.sample(3);
  const auto roots = test_roots(120);
  FilterOptions off;
  off.enabled = false;
  const PermOutput& o = m.generate(theta, beta, roots.data(), 120, off);
  nn::Rng rng(5);
  nn::Tensor a({int64_t(o.strands.points.size())}), bt(o.texture.shape());
  rng.fill_normal(a);
  rng.fill_normal(bt, 0.f, 0.1f);
  auto loss = [&](const nn::Tensor& th, const nn::Tensor& be) {
    const PermOutput& out = m.generate(th, be, roots.data(), 120, off);
    double l = 0;
    for (size_t i = 0; i < out.strands.points.size(); ++i) l += double(a[int64_t(i)]) * out.strands.points[i];
    for (int64_t i = 0; i < bt.numel(); ++i) l += double(bt[i]) * out.texture[i];
    return l;
  };
  loss(theta, beta);
  auto [gt, gb] = m.backward(a.data(), bt);
  ASSERT_EQ(gt.shape(), theta.shape());
  ASSERT_EQ(gb.shape(), beta.shape());
  const float eps = 1e-3f;  // the nets are curved enough that 1e-2 is off by ~10 %
  int checked = 0;
  for (int trial = 0; trial < 12; ++trial) {
    const bool th = trial % 2 == 0;
    nn::Tensor& x = th ? theta : beta;
    const int64_t i = int64_t(rng.next_u64() % uint64_t(x.numel()));
    const float x0 = x[i];
    x[i] = x0 + eps;
    const double lp = loss(theta, beta);
    x[i] = x0 - eps;
    const double lm = loss(theta, beta);
    x[i] = x0;
    const double fd = (lp - lm) / (2 * eps), an = th ? gt[i] : gb[i];
    EXPECT_NEAR(an, fd, 0.03 * std::max(1.0, std::fabs(fd))) << (th ? "theta" : "beta") << " index " << i;
    ++checked;
  }
  EXPECT_EQ(checked, 12);
}

// ---- model files --------------------------------------------------------------------------------------------

TEST(ModelPerm, SaveLoadRoundTripIsExact) {
  PermModel m = tiny_model(6);
  const std::string path = tmp_path("roundtrip.safetensors");
  m.save(path, {{"licence", "test"}, {"metrics", "{\"x\": 1}"}});
  PermModel back = PermModel::load(path);
  back.set_head(head());
  EXPECT_EQ(back.config().to_json(), m.config().to_json());
  EXPECT_EQ(back.metadata().at("licence"), "test");
  EXPECT_EQ(back.metadata().at("format"), "perm-model");
  EXPECT_EQ(model::PermNetworks::superres(back).knn_index(), model::PermNetworks::superres(m).knn_index());
  auto [t, b] = m.sample(4);
  auto [t2, b2] = back.sample(4);
  EXPECT_EQ(t.max_abs_diff(t2), 0.f);
  const auto roots = test_roots(150);
  EXPECT_EQ(back.generate(t, b, roots.data(), 150).strands.points, m.generate(t, b, roots.data(), 150).strands.points);
  std::remove(path.c_str());
}

// A model saved with F16 weights is about half the file and generates nearly the same hair.
TEST(ModelPerm, F16WeightsHalveTheFileAndKeepTheHair) {
  PermModel m = tiny_model(6);
  const std::string p32 = tmp_path("w32.safetensors"), p16 = tmp_path("w16.safetensors");
  m.save(p32);
  m.save(p16, {}, DType::F16);
  PermModel h = PermModel::load(p16);
  h.set_head(head());
  EXPECT_EQ(h.metadata().at("weights_dtype"), "F16");
  EXPECT_LT(std::filesystem::file_size(p16), 0.7 * std::filesystem::file_size(p32));
  auto [t, b] = m.sample(4);
  const auto roots = test_roots(150);
  const Strands a = m.generate(t, b, roots.data(), 150, {.enabled = false}).strands;
  const Strands c = h.generate(t, b, roots.data(), 150, {.enabled = false}).strands;
  ASSERT_EQ(a.points.size(), c.points.size());
  double worst = 0, mean = 0;
  for (size_t i = 0; i < a.points.size(); ++i) {
    worst = std::max(worst, double(std::abs(a.points[i] - c.points[i])));
    mean += std::abs(a.points[i] - c.points[i]);
  }
  mean /= double(a.points.size());
  EXPECT_GT(worst, 0.0) << "F16 storage changed nothing: were the weights written as F32?";
  EXPECT_LT(mean, 1e-4);  // metres: < 0.1 mm on average
  std::remove(p32.c_str());
  std::remove(p16.c_str());
}

TEST(ModelPerm, BadModelFilesFailWithTheFirstMismatchNamed) {
  PermModel m = tiny_model(6);
  const std::string path = tmp_path("bad.safetensors");
  m.save(path);
  const TensorFile good = read_safetensors(path);
  auto load_of = [&](TensorFile f) {
    f.source = "bad.safetensors";
    const auto bytes = serialize_safetensors(f);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "bad.safetensors"); });
  };
  {
    TensorFile f = good;
    f.tensors.erase("guide.backbone.mapping.fc1.weight");
    EXPECT_NE(load_of(f).find("missing tensor 'guide.backbone.mapping.fc1.weight'"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.tensors["residual.mean"] = perm::Tensor::from<float>(std::vector<float>(53, 0.f), {1, 53, 1, 1});
    EXPECT_NE(load_of(f).find("residual.mean"), std::string::npos);
  }
  {
    TensorFile f = good;
    const auto knn = f.tensors["superres.knn_index"].as<int64_t>();
    std::vector<int32_t> k32(knn.begin(), knn.end());
    f.tensors["superres.knn_index"] = perm::Tensor::from<int32_t>(k32, {int64_t(k32.size())});
    EXPECT_NE(load_of(f).find("superres.knn_index"), std::string::npos);
  }
  {
    TensorFile f = good;
    auto knn = f.tensors["superres.knn_index"].as<int64_t>();
    knn[17] = 9999;
    f.tensors["superres.knn_index"] = perm::Tensor::from<int64_t>(knn, {int64_t(knn.size())});
    EXPECT_NE(load_of(f).find("entry 17"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.tensors["guide.extra"] = perm::Tensor::from<float>({1.f}, {1});
    EXPECT_NE(load_of(f).find("unexpected tensor 'guide.extra'"), std::string::npos);
  }
  {
    TensorFile f = good;
    auto v = f.tensors["residual.decoder.net.0.weight"].as<float>();
    v[3] = NAN;
    f.tensors["residual.decoder.net.0.weight"] = perm::Tensor::from<float>(v, f.tensors["residual.decoder.net.0.weight"].shape);
    EXPECT_NE(load_of(f).find("non-finite"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.metadata["format"] = "perm-codec";
    EXPECT_NE(load_of(f).find("expected 'perm-model'"), std::string::npos);
    f.metadata.erase("format");
    EXPECT_NE(load_of(f).find("not a Perm model file"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.metadata["frame"] = "perm";
    EXPECT_NE(load_of(f).find("perm.convert"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.metadata["config"] = "{\"name\": \"tiny\"}";
    EXPECT_NE(load_of(f).find("config.guide"), std::string::npos);
  }
  {
    TensorFile f = good;
    auto v = f.tensors["residual.strand_codec.blend_shapes"].as<float>();
    v[0] += 0.5f;  // rows no longer orthonormal
    f.tensors["residual.strand_codec.blend_shapes"] = perm::Tensor::from<float>(v, f.tensors["residual.strand_codec.blend_shapes"].shape);
    EXPECT_NE(load_of(f).find("residual.strand_codec"), std::string::npos);
  }
  // Truncated files: every prefix fails cleanly.
  const auto bytes = file_bytes(path);
  for (size_t cut : {size_t(0), size_t(7), size_t(100), bytes.size() / 2, bytes.size() - 1})
    EXPECT_THROW(PermModel::load_memory(bytes.data(), cut, "cut.safetensors"), std::invalid_argument) << cut;
  EXPECT_THROW(PermModel::load(tmp_path("does_not_exist.safetensors")), std::runtime_error);
  std::remove(path.c_str());
}

TEST(ModelPerm, EncodeBetaGivesWPlusOfTheMean) {
  PermModel m = tiny_model();
  const int R = m.config().texture_resolution();
  nn::Tensor res({1, kResidualCoeffs, R, R}), mask = nn::Tensor::full({1, 1, R, R}, 1.f);
  nn::Rng rng(2);
  rng.fill_normal(res, 0.f, 0.01f);
  nn::Tensor b = m.encode_beta(res, mask);
  ASSERT_EQ(b.shape(), (nn::Shape{m.config().beta_ws(), 32}));
  for (int i = 0; i < 32; ++i) EXPECT_EQ(b.at({0, i}), b.at({m.config().beta_ws() - 1, i}));
  EXPECT_THROW(m.encode_beta(res, nn::Tensor::full({1, 1, R, R + 1}, 1.f)), std::invalid_argument);
}

// The β prior: sample_beta(seed) = mean + Σ_i z_i axes_i with z the draw N(0, I) sampling would use without
// it; saved, reloaded and validated; removing it gives N(0, I) again.
TEST(ModelPerm, BetaPriorShapesSampledBetaAndRoundTrips) {
  PermModel m = tiny_model(6);
  const int wd = m.config().residual.w_dim, k = 3;
  ASSERT_FALSE(m.priors().has_beta_prior());
  const nn::Tensor z = m.sample_beta(11);  // [beta_ws, wd], every row the same draw
  std::vector<float> mean(static_cast<size_t>(wd)), axes(static_cast<size_t>(k * wd));
  for (int j = 0; j < wd; ++j) mean[size_t(j)] = 0.1f * float(j % 5) - 0.2f;
  for (size_t i = 0; i < axes.size(); ++i) axes[i] = 0.01f * float(int(i * 7919 % 201) - 100);
  m.priors().set_beta_prior(mean, axes);
  ASSERT_EQ(m.priors().beta_prior_components(), k);
  const nn::Tensor b = m.sample_beta(11);
  ASSERT_EQ(b.shape(), z.shape());
  for (int r = 0; r < m.config().beta_ws(); ++r)
    for (int j = 0; j < wd; ++j) {
      double want = mean[size_t(j)];
      for (int i = 0; i < k; ++i) want += double(z.at({0, i})) * axes[size_t(i) * wd + j];
      ASSERT_NEAR(b.at({r, j}), want, 1e-5) << "ws " << r << " dim " << j;
    }
  const std::string path = tmp_path("prior.safetensors");
  m.save(path, {}, DType::F16);  // the prior stays F32 beside half-float weights
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("residual.beta_prior.axes").dtype, DType::F32);
  EXPECT_EQ(f.at("residual.beta_prior.axes").shape, (std::vector<int64_t>{k, wd}));
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().beta_prior_mean(), mean);
  EXPECT_EQ(back.priors().beta_prior_axes(), axes);
  EXPECT_EQ(back.sample_beta(11).max_abs_diff(b), 0.f);
  // The official draw (shared_draw) does not use it.
  EXPECT_EQ(back.sample(5, 1.f, true).second.max_abs_diff(m.sample(5, 1.f, true).second), 0.f);
  m.priors().set_beta_prior({}, {});
  EXPECT_FALSE(m.priors().has_beta_prior());
  EXPECT_EQ(m.sample_beta(11).max_abs_diff(z), 0.f);
  m.save(path);
  EXPECT_FALSE(read_safetensors(path).has("residual.beta_prior.mean"));
  std::remove(path.c_str());
  // Bad priors are refused with what is wrong.
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior(std::vector<float>(size_t(wd) - 1), axes); }).find("mean has"),
            std::string::npos);
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior(mean, std::vector<float>(size_t(wd) + 1)); }).find("axes must be"),
            std::string::npos);
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior(mean, std::vector<float>(size_t(wd + 1) * wd)); }).find("axes must be"),
            std::string::npos);
  std::vector<float> nan_axes = axes;
  nan_axes[4] = std::nanf("");
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior(mean, nan_axes); }).find("non-finite"), std::string::npos);
  EXPECT_FALSE(m.priors().has_beta_prior());  // a refused prior changes nothing
}

// A mixture β prior: sample_beta(seed) picks Gaussian c by the weights from the stream's next value after the
// draw z, then w = mean_c + Σ_i z_i axes_c,i; the draw frequencies follow the weights; saved, reloaded, refused
// when malformed; K = 1 is the one-Gaussian prior (same file layout and draws).
TEST(ModelPerm, ThetaPriorReplacesTheMappingAndRoundTrips) {
  PermModel m = tiny_model(6);
  const int64_t wd = m.config().guide.w_dim, nws = m.config().theta_ws(), D = nws * wd;
  ASSERT_GT(nws, 1);
  const nn::Tensor mapped = m.sample_theta(7, 0.8f);
  // W+: mean 5 + layer; axes along flattened dimensions 0 and D - 1 (so each draw's z can be read back).
  std::vector<float> mean(static_cast<size_t>(D)), axes(static_cast<size_t>(2 * D), 0.f);
  for (int64_t l = 0; l < nws; ++l)
    for (int64_t j = 0; j < wd; ++j) mean[size_t(l * wd + j)] = 5.f + float(l);
  axes[0] = 2.f, axes[size_t(2 * D - 1)] = 3.f;
  m.priors().set_theta_prior(mean, axes);
  ASSERT_TRUE(m.priors().has_theta_prior());
  EXPECT_TRUE(m.priors().theta_prior_in_wplus());
  EXPECT_EQ(m.priors().theta_prior_components(), 2);
  double s0 = 0, s00 = 0, s1 = 0, s11 = 0;
  const int n = 2000;
  for (uint64_t seed = 0; seed < uint64_t(n); ++seed) {
    const nn::Tensor t = m.sample_theta(seed), h = m.sample_theta(seed, 0.5f);
    ASSERT_EQ(t.shape(), (nn::Shape{nws, wd}));
    const double z0 = (t[0] - mean[0]) / 2.0, z1 = (t[D - 1] - mean[size_t(D - 1)]) / 3.0;
    s0 += z0, s00 += z0 * z0, s1 += z1, s11 += z1 * z1;
    // Off the axes, θ is the mean; ψ scales the deviation from it.
    ASSERT_EQ(t[1], mean[1]);
    ASSERT_EQ(t[D - 2], mean[size_t(D - 2)]);
    ASSERT_NEAR(h[0] - mean[0], 0.5 * (t[0] - mean[0]), 1e-5);
    ASSERT_NEAR(h[D - 1] - mean[size_t(D - 1)], 0.5 * (t[D - 1] - mean[size_t(D - 1)]), 1e-5);
  }
  // The draws are N(0, 1): mean within 5 standard errors, variance within 10 %.
  EXPECT_NEAR(s0 / n, 0, 5 / std::sqrt(double(n)));
  EXPECT_NEAR(s1 / n, 0, 5 / std::sqrt(double(n)));
  EXPECT_NEAR(s00 / n, 1, 0.1);
  EXPECT_NEAR(s11 / n, 1, 0.1);

  const std::string path = tmp_path("theta_prior.safetensors");
  m.save(path, {}, DType::F16);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("guide.theta_prior.mean").shape, (std::vector<int64_t>{nws, wd}));
  EXPECT_EQ(f.at("guide.theta_prior.axes").shape, (std::vector<int64_t>{2, nws, wd}));
  EXPECT_EQ(f.at("guide.theta_prior.axes").dtype, DType::F32);
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().theta_prior_mean(), mean);
  EXPECT_EQ(back.priors().theta_prior_axes(), axes);
  for (uint64_t seed : {0ull, 5ull, 99ull}) EXPECT_EQ(back.sample_theta(seed, 0.7f).max_abs_diff(m.sample_theta(seed, 0.7f)), 0.f);

  // W: one mean for every layer.
  std::vector<float> wmean(size_t(wd), 1.f), waxes(size_t(wd), 0.f);
  waxes[3] = 1.f;
  m.priors().set_theta_prior(wmean, waxes);
  EXPECT_FALSE(m.priors().theta_prior_in_wplus());
  const nn::Tensor t = m.sample_theta(3);
  for (int64_t l = 0; l < nws; ++l) {
    ASSERT_EQ(t[l * wd + 3], t[3]);
    ASSERT_EQ(t[l * wd + 4], 1.f);
  }
  // Refused priors change nothing; removing one brings the mapping back, draw for draw.
  EXPECT_THROW(m.priors().set_theta_prior(std::vector<float>(size_t(wd) + 1), waxes), std::invalid_argument);
  EXPECT_THROW(m.priors().set_theta_prior(wmean, std::vector<float>(size_t(wd) * size_t(m.config().guide.z_dim + 1))),
               std::invalid_argument);
  std::vector<float> nan_axes = waxes;
  nan_axes[0] = std::nanf("");
  EXPECT_THROW(m.priors().set_theta_prior(wmean, nan_axes), std::invalid_argument);
  EXPECT_EQ(m.priors().theta_prior_mean(), wmean);
  m.priors().set_theta_prior({}, {});
  EXPECT_FALSE(m.priors().has_theta_prior());
  EXPECT_EQ(m.sample_theta(7, 0.8f).max_abs_diff(mapped), 0.f);

  // Z: z' = mean + Σ u_i axes_i goes through the mapping (truncation as published) and round-trips.
  {
    const int64_t zd = m.config().guide.z_dim;
    std::vector<float> zmean(static_cast<size_t>(zd), 0.5f), zaxes(static_cast<size_t>(zd), 0.f);
    zaxes[0] = 1.f;
    EXPECT_THROW(m.priors().set_theta_prior(std::vector<float>(size_t(zd) + 1), zaxes, true), std::invalid_argument);
    m.priors().set_theta_prior(zmean, zaxes, true);
    EXPECT_TRUE(m.priors().theta_prior_in_z());
    const nn::Tensor t = m.sample_theta(11, 0.6f);
    // ψ = 0 truncates every mapping output to w_avg.
    EXPECT_LT(m.sample_theta(11, 0.f).max_abs_diff(m.theta_avg()), 1e-5f);
    const std::string zpath = tmp_path("theta_prior_z.safetensors");
    m.save(zpath);
    const TensorFile zf = read_safetensors(zpath);
    EXPECT_EQ(zf.at("guide.theta_prior.z_mean").shape, (std::vector<int64_t>{zd}));
    EXPECT_FALSE(zf.has("guide.theta_prior.mean"));
    PermModel zb = PermModel::load(zpath);
    EXPECT_TRUE(zb.priors().theta_prior_in_z());
    EXPECT_EQ(zb.sample_theta(11, 0.6f).max_abs_diff(t), 0.f);
    // The θ is a mapping output: every layer holds the same truncated w (cutoff -1: all layers).
    for (int64_t l = 1; l < nws; ++l)
      for (int64_t j = 0; j < wd; ++j) ASSERT_EQ(t[l * wd + j], t[j]);
    std::remove(zpath.c_str());
    TensorFile both = zf;
    both.tensors["guide.theta_prior.mean"] = f.at("guide.theta_prior.mean");
    both.tensors["guide.theta_prior.axes"] = f.at("guide.theta_prior.axes");
    const auto bytes = serialize_safetensors(both);
    EXPECT_NE(error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); }).find("two theta priors"),
              std::string::npos);
    m.priors().set_theta_prior({}, {});
  }

  // Malformed files are named.
  auto load_of = [&](TensorFile g) {
    const auto bytes = serialize_safetensors(g);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile g = f;
    g.tensors.erase("guide.theta_prior.axes");
    EXPECT_NE(load_of(g).find("needs both 'guide.theta_prior.mean'"), std::string::npos) << load_of(g);
  }
  {
    TensorFile g = f;
    g.tensors["guide.theta_prior.axes"] = perm::Tensor::from<float>(std::vector<float>(size_t(2 * wd)), {2, wd});
    EXPECT_NE(load_of(g).find("'guide.theta_prior.axes' must be [k, "), std::string::npos) << load_of(g);
  }
  {
    TensorFile g = f;
    g.tensors["guide.theta_prior.mean"] = perm::Tensor::from<float>(std::vector<float>(size_t(wd + 1)), {wd + 1});
    EXPECT_NE(load_of(g).find("'guide.theta_prior.mean' must be ["), std::string::npos) << load_of(g);
  }
  std::remove(path.c_str());
}

TEST(ModelPerm, KernelThetaPriorDrawsAroundItsCentresAndRoundTrips) {
  PermModel m = tiny_model(6);
  const int64_t wd = m.config().guide.w_dim, nws = m.config().theta_ws();
  const int K = 3;
  // W: centres 100 apart on every dimension, one axis (dimension 0, sd 2) shrunk by h = 0.25.
  std::vector<float> mean(size_t(wd), 100.f), axes(size_t(wd), 0.f), centres(size_t(K) * size_t(wd));
  axes[0] = 2.f;
  for (int c = 0; c < K; ++c)
    for (int64_t j = 0; j < wd; ++j) centres[size_t(c) * size_t(wd) + size_t(j)] = 100.f * float(c);
  const float h = 0.25f;
  m.priors().set_theta_prior(mean, axes, false, centres, h);
  ASSERT_TRUE(m.priors().has_theta_prior_centres());
  EXPECT_EQ(m.priors().theta_prior_kernels(), K);
  EXPECT_EQ(m.priors().theta_prior_bandwidth(), h);
  std::vector<int> count(size_t(K), 0);
  double s0 = 0, s00 = 0;
  const int n = 3000;
  for (uint64_t seed = 0; seed < uint64_t(n); ++seed) {
    const nn::Tensor t = m.sample_theta(seed), half = m.sample_theta(seed, 0.5f);
    const int c = int(std::lround(t[1] / 100.f));  // off the axis, θ is its centre
    ASSERT_GE(c, 0);
    ASSERT_LT(c, K);
    ++count[size_t(c)];
    ASSERT_EQ(t[1], 100.f * float(c));
    const double u = (t[0] - 100.0 * c) / (h * 2.0);
    s0 += u, s00 += u * u;
    for (int64_t l = 0; l < nws; ++l) ASSERT_EQ(t[l * wd], t[0]);
    // ψ pulls the draw toward its own centre (not toward the prior's mean, 100): the same centre, half the spread.
    ASSERT_EQ(half[1], t[1]);
    ASSERT_NEAR(half[0] - 100.f * float(c), 0.5f * (t[0] - 100.f * float(c)), 1e-4);
  }
  for (int c = 0; c < K; ++c) EXPECT_NEAR(count[size_t(c)] / double(n), 1.0 / K, 0.04) << "centre " << c;
  EXPECT_NEAR(s0 / n, 0, 5 / std::sqrt(double(n)));
  EXPECT_NEAR(s00 / n, 1, 0.1);

  const std::string path = tmp_path("theta_kernels.safetensors");
  m.save(path);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("guide.theta_prior.centres").shape, (std::vector<int64_t>{K, wd}));
  EXPECT_EQ(f.at("guide.theta_prior.bandwidth").shape, (std::vector<int64_t>{1}));
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().theta_prior_centres(), centres);
  EXPECT_EQ(back.priors().theta_prior_bandwidth(), h);
  for (uint64_t seed : {0ull, 7ull, 42ull}) EXPECT_EQ(back.sample_theta(seed, 0.8f).max_abs_diff(m.sample_theta(seed, 0.8f)), 0.f);

  // Refused kernels change nothing.
  EXPECT_THROW(m.priors().set_theta_prior(mean, axes, false, std::vector<float>(size_t(wd)), h), std::invalid_argument);  // K = 1
  EXPECT_THROW(m.priors().set_theta_prior(mean, axes, false, std::vector<float>(size_t(wd) * 2 + 1), h), std::invalid_argument);
  EXPECT_THROW(m.priors().set_theta_prior(mean, axes, false, centres, 0.f), std::invalid_argument);
  std::vector<float> nan_centres = centres;
  nan_centres[5] = std::nanf("");
  EXPECT_THROW(m.priors().set_theta_prior(mean, axes, false, nan_centres, h), std::invalid_argument);
  EXPECT_EQ(m.priors().theta_prior_centres(), centres);
  // Setting a plain Gaussian drops the centres.
  m.priors().set_theta_prior(mean, axes);
  EXPECT_FALSE(m.priors().has_theta_prior_centres());
  EXPECT_EQ(m.priors().theta_prior_bandwidth(), 1.f);

  // Z: z' = centre + h Σ u axes through the mapping; round trip under the Z names.
  {
    const int64_t zd = m.config().guide.z_dim;
    std::vector<float> zmean(size_t(zd), 0.f), zaxes(size_t(zd), 0.f), zc(size_t(2 * zd), 0.f);
    zaxes[0] = 1.f;
    for (int64_t j = 0; j < zd; ++j) zc[size_t(zd + j)] = 1.f;
    m.priors().set_theta_prior(zmean, zaxes, true, zc, 0.5f);
    const nn::Tensor t = m.sample_theta(3, 0.7f);
    const std::string zpath = tmp_path("theta_kernels_z.safetensors");
    m.save(zpath);
    const TensorFile zf = read_safetensors(zpath);
    EXPECT_TRUE(zf.has("guide.theta_prior.z_centres"));
    EXPECT_FALSE(zf.has("guide.theta_prior.centres"));
    EXPECT_EQ(PermModel::load(zpath).sample_theta(3, 0.7f).max_abs_diff(t), 0.f);
    std::remove(zpath.c_str());
  }

  // Malformed files are named.
  auto load_of = [&](TensorFile g) {
    const auto bytes = serialize_safetensors(g);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile g = f;
    g.tensors.erase("guide.theta_prior.bandwidth");
    EXPECT_NE(load_of(g).find("needs both 'guide.theta_prior.centres'"), std::string::npos) << load_of(g);
    g = f;
    g.tensors["guide.theta_prior.centres"] = perm::Tensor::from<float>(std::vector<float>(size_t(2 * wd + 2)), {2, wd + 1});
    EXPECT_NE(load_of(g).find("must be [K] + the mean's shape"), std::string::npos) << load_of(g);
    g = f;
    g.tensors["guide.theta_prior.bandwidth"] = perm::Tensor::from<float>({-1.f}, {1});
    EXPECT_NE(load_of(g).find("bandwidth must be a finite number > 0"), std::string::npos) << load_of(g);
    g = f;
    g.tensors.erase("guide.theta_prior.mean");
    g.tensors.erase("guide.theta_prior.axes");
    EXPECT_NE(load_of(g).find("without a theta prior"), std::string::npos) << load_of(g);
  }
  std::remove(path.c_str());
}

TEST(ModelPerm, ThetaRejectionRedrawsPenetratingGuidesAndRoundTrips) {
  PermModel m = tiny_model(6);
  const int g = m.config().guide_resolution();
  const size_t n = size_t(g) * g;
  const float margin = 0.002f;
  // The share, recomputed from generate()'s guide strands and mask with the head's own SDF grid.
  const std::vector<float> roots = test_roots(50);
  auto share_of = [&](const nn::Tensor& theta) {
    const PermOutput& out = m.generate(theta, m.beta_avg(), roots.data(), roots.size() / 3);
    size_t hair = 0, inside = 0;
    for (size_t i = 0; i < n; ++i) {
      if (out.mask.data()[i] < 0.5f) continue;
      ++hair;
      for (int q = 1; q < kStrandSamples; ++q)
        if (head().sdf_grid().sample(out.guide_strands.points.data() + (i * kStrandSamples + q) * 3) < -margin) {
          ++inside;
          break;
        }
    }
    return hair ? double(inside) / double(hair) : 0.0;
  };
  // A W+ prior wide enough that G's guides (and so their penetration) change from draw to draw.
  const int64_t wd = m.config().guide.w_dim, nws = m.config().theta_ws(), D = nws * wd;
  std::vector<float> mean(static_cast<size_t>(D), 0.f), axes(static_cast<size_t>(8 * D));
  nn::Rng rng(3);
  for (float& a : axes) a = 40.f * rng.normal();
  m.priors().set_theta_prior(mean, axes);
  std::vector<double> first(24);
  std::vector<nn::Tensor> unrejected(first.size());
  for (size_t s = 0; s < first.size(); ++s) {
    unrejected[s] = m.sample_theta(s);
    EXPECT_EQ(m.last_theta_draws(), 1);
    first[s] = m.guide_penetration_share(unrejected[s], margin);
    ASSERT_NEAR(first[s], share_of(unrejected[s]), 1e-12) << "seed " << s;
  }
  std::vector<double> sorted = first;
  std::sort(sorted.begin(), sorted.end());
  ASSERT_LT(sorted.front(), sorted.back()) << "the test prior's draws all penetrate alike";
  model::ThetaRejection rule;
  rule.max_share = float(sorted[sorted.size() / 2]);
  rule.margin = margin;
  rule.max_tries = 6;
  m.priors().set_theta_rejection(&rule);
  ASSERT_TRUE(m.priors().has_theta_rejection());
  int redrawn = 0;
  for (size_t s = 0; s < first.size(); ++s) {
    const nn::Tensor t = m.sample_theta(s);
    const int draws = m.last_theta_draws();
    const double share = m.guide_penetration_share(t, margin);
    if (first[s] <= rule.max_share) {  // a draw that passes is the unrejected draw
      EXPECT_EQ(draws, 1);
      EXPECT_EQ(t.max_abs_diff(unrejected[s]), 0.f);
      continue;
    }
    ++redrawn;
    EXPECT_GT(draws, 1);
    EXPECT_LE(draws, rule.max_tries);
    EXPECT_LT(share, first[s]);
    if (draws < rule.max_tries) {
      EXPECT_LE(share, rule.max_share);  // stopped early: it passed
    }
    EXPECT_EQ(m.sample_theta(s).max_abs_diff(t), 0.f);              // a seed still names one θ
  }
  EXPECT_GT(redrawn, 0);
  // ψ applies to every draw (truncation 0 with the W+ prior: every draw is the mean, kept at once or never).
  EXPECT_EQ(m.sample_theta(0, 0.f).max_abs_diff(nn::Tensor::from({nws, wd}, mean)), 0.f);

  // File round trip; files without the tensor never reject.
  const std::string path = tmp_path("theta_rejection.safetensors");
  m.save(path);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("guide.theta_rejection").shape, (std::vector<int64_t>{5}));
  PermModel back = PermModel::load(path);
  ASSERT_TRUE(back.priors().has_theta_rejection());
  EXPECT_EQ(back.priors().theta_rejection().max_share, rule.max_share);
  EXPECT_EQ(back.priors().theta_rejection().max_tries, rule.max_tries);
  EXPECT_EQ(back.priors().theta_rejection().centre_tries, 1);
  EXPECT_EQ(back.priors().theta_rejection().shrink, 1.f);
  {  // a session-11 file: [3], no centre fields
    TensorFile old = f;
    old.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({rule.max_share, margin, 6.f}, {3});
    const auto bytes = serialize_safetensors(old);
    PermModel o = PermModel::load_memory(bytes.data(), bytes.size(), "old.safetensors");
    EXPECT_EQ(o.priors().theta_rejection().max_tries, 6);
    EXPECT_EQ(o.priors().theta_rejection().centre_tries, 1);
  }
  EXPECT_THROW(back.sample_theta(1), std::logic_error);  // no head yet: it cannot judge a draw
  back.set_head(head());
  for (uint64_t s : {1ull, 4ull, 9ull}) EXPECT_EQ(back.sample_theta(s).max_abs_diff(m.sample_theta(s)), 0.f);

  // Refused rules change nothing; removal restores the unrejected draws.
  for (model::ThetaRejection bad : {model::ThetaRejection{1.f, margin, 4}, model::ThetaRejection{-0.1f, margin, 4},
                                        model::ThetaRejection{0.1f, 0.2f, 4}, model::ThetaRejection{0.1f, margin, 0},
                                        model::ThetaRejection{std::nanf(""), margin, 4},
                                        model::ThetaRejection{0.1f, margin, 4, 5, 1.f},
                                        model::ThetaRejection{0.1f, margin, 4, 0, 1.f},
                                        model::ThetaRejection{0.1f, margin, 4, 2, 0.f},
                                        model::ThetaRejection{0.1f, margin, 4, 2, 1.5f}})
    EXPECT_THROW(m.priors().set_theta_rejection(&bad), std::invalid_argument);
  EXPECT_EQ(m.priors().theta_rejection().max_tries, rule.max_tries);
  m.priors().set_theta_rejection(nullptr);
  EXPECT_FALSE(m.priors().has_theta_rejection());
  for (size_t s = 0; s < first.size(); ++s) EXPECT_EQ(m.sample_theta(s).max_abs_diff(unrejected[s]), 0.f);

  // Malformed rules in files are named.
  auto load_of = [&](TensorFile h) {
    const auto bytes = serialize_safetensors(h);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile h = f;
    h.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({0.5f, margin, 2.5f}, {3});
    EXPECT_NE(load_of(h).find("max_tries must be a whole number"), std::string::npos) << load_of(h);
    h.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({1.5f, margin, 2.f}, {3});
    EXPECT_NE(load_of(h).find("max_share must be in [0, 1)"), std::string::npos) << load_of(h);
    h.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({0.5f, margin}, {2});
    EXPECT_NE(load_of(h).find("guide.theta_rejection"), std::string::npos) << load_of(h);
    h.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({0.5f, margin, 4.f, 1.5f, 1.f}, {5});
    EXPECT_NE(load_of(h).find("centre_tries must be a whole number"), std::string::npos) << load_of(h);
    h.tensors["guide.theta_rejection"] = perm::Tensor::from<float>({0.5f, margin, 4.f, 2.f, 0.f}, {5});
    EXPECT_NE(load_of(h).find("shrink must be in (0, 1]"), std::string::npos) << load_of(h);
  }
  std::remove(path.c_str());
}

// The β rule's roots as the tests recompute them (the guide roots that hit the head: not at the centroid),
// and the θ among 16 draws whose mask has hair at most of them (the random G's masks vary with the seed).
static void rule_roots_and_theta(PermModel& m, std::vector<float>& roots, nn::Tensor& theta, size_t& most) {
  const std::array<float, 3> c = m.config().centroid;
  for (size_t i = 0; i < m.guide_roots().size() / 3; ++i) {
    const float* r = m.guide_roots().data() + 3 * i;
    if (r[0] != c[0] || r[1] != c[1] || r[2] != c[2]) roots.insert(roots.end(), r, r + 3);
  }
  most = 0;
  for (uint64_t s = 0; s < 16; ++s) {
    const nn::Tensor t = m.sample_theta(s);
    const size_t hair = m.generate(t, m.beta_avg(), roots.data(), roots.size() / 3).strands.num_strands();
    if (hair > most) most = hair, theta = t;
  }
}

// sample_beta(seed, θ) redraws β from the same stream while too many strands of M(θ, β) at the guide roots
// are short, inside the head or jump; a draw that passes is sample_beta(seed); the rule round-trips.
TEST(ModelPerm, BetaRejectionRedrawsBetaThatSpoilsTheHaircutAndRoundTrips) {
  PermModel m = tiny_model(6);
  model::BetaRejection limits;
  // The share, recomputed from generate()'s strands at the guide roots that hit the head.
  std::vector<float> roots;
  nn::Tensor theta;
  size_t most = 0;
  rule_roots_and_theta(m, roots, theta, most);
  ASSERT_GT(roots.size(), 30u);
  ASSERT_GE(most, 5u);
  auto share_of = [&](const nn::Tensor& beta) {
    FilterOptions bald_only;
    bald_only.min_length = 0.f;
    const Strands& st = m.generate(theta, beta, roots.data(), roots.size() / 3, bald_only).strands;
    size_t bad = 0;
    for (size_t i = 0; i < st.num_strands(); ++i) {
      const float* p = st.strand(i);
      const size_t n = st.strand_size(i);
      std::vector<double> seg;
      bool inside = false;
      for (size_t q = 1; q < n; ++q) {
        seg.push_back(std::hypot(p[3 * q] - p[3 * q - 3], p[3 * q + 1] - p[3 * q - 2], p[3 * q + 2] - p[3 * q - 1]));
        inside = inside || head().sdf_grid().sample(p + 3 * q) < -limits.margin;
      }
      const double len = std::accumulate(seg.begin(), seg.end(), 0.0);
      const double longest = seg.empty() ? 0.0 : *std::max_element(seg.begin(), seg.end());
      bad += inside || len < limits.min_length || (longest > 5 * len / double(seg.size()) && longest > 0.002);
    }
    return st.num_strands() ? double(bad) / double(st.num_strands()) : 0.0;
  };
  // A β prior wide enough that the residual (and so the spoilt strands) changes from draw to draw.
  const int64_t wd = m.config().residual.w_dim;
  std::vector<float> mean(size_t(wd), 0.f), axes(size_t(8 * wd));
  nn::Rng rng(5);
  for (float& a : axes) a = 3.f * rng.normal();
  m.priors().set_beta_prior(mean, axes);
  std::vector<double> first(24);
  std::vector<nn::Tensor> unrejected(first.size());
  for (size_t s = 0; s < first.size(); ++s) {
    unrejected[s] = m.sample_beta(s);
    first[s] = m.hair_artefact_share(theta, unrejected[s], limits);
    ASSERT_NEAR(first[s], share_of(unrejected[s]), 1e-12) << "seed " << s;
    EXPECT_EQ(m.sample_beta(s, theta).max_abs_diff(unrejected[s]), 0.f) << "no rule: beta is the seed's alone";
  }
  std::vector<double> sorted = first;
  std::sort(sorted.begin(), sorted.end());
  ASSERT_LT(sorted.front(), sorted.back()) << "the test prior's draws all spoil alike";
  model::BetaRejection rule;
  rule.max_share = float(sorted[sorted.size() / 2]);
  rule.max_tries = 6;
  m.priors().set_beta_rejection(&rule);
  ASSERT_TRUE(m.priors().has_beta_rejection());
  int redrawn = 0;
  for (size_t s = 0; s < first.size(); ++s) {
    const nn::Tensor b = m.sample_beta(s, theta);
    const int draws = m.last_beta_draws();
    const double share = m.hair_artefact_share(theta, b, rule);
    EXPECT_EQ(m.sample_beta(s).max_abs_diff(unrejected[s]), 0.f) << "sample_beta(seed) never rejects";
    if (first[s] <= rule.max_share) {  // a draw that passes is the unrejected draw
      EXPECT_EQ(draws, 1);
      EXPECT_EQ(b.max_abs_diff(unrejected[s]), 0.f);
      continue;
    }
    ++redrawn;
    EXPECT_GT(draws, 1);
    EXPECT_LE(draws, rule.max_tries);
    EXPECT_LT(share, first[s]);
    if (draws < rule.max_tries) {
      EXPECT_LE(share, rule.max_share);  // stopped early: it passed
    }
    EXPECT_EQ(m.sample_beta(s, theta).max_abs_diff(b), 0.f);         // a seed still names one β for θ
  }
  EXPECT_GT(redrawn, 0);
  // sample() draws β for its own θ.
  {
    const auto [t, b] = m.sample(5, 1.f);
    EXPECT_EQ(b.max_abs_diff(m.sample_beta(5, m.sample_theta(5))), 0.f);
  }

  // File round trip; files without the tensor never reject.
  const std::string path = tmp_path("beta_rejection.safetensors");
  m.save(path);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("residual.beta_rejection").shape, (std::vector<int64_t>{4}));
  PermModel back = PermModel::load(path);
  ASSERT_TRUE(back.priors().has_beta_rejection());
  EXPECT_EQ(back.priors().beta_rejection().max_share, rule.max_share);
  EXPECT_EQ(back.priors().beta_rejection().margin, rule.margin);
  EXPECT_EQ(back.priors().beta_rejection().min_length, rule.min_length);
  EXPECT_EQ(back.priors().beta_rejection().max_tries, rule.max_tries);
  EXPECT_THROW(back.sample_beta(1, theta), std::logic_error);  // no head yet: it cannot judge a draw
  back.set_head(head());
  for (uint64_t s : {1ull, 4ull, 9ull}) EXPECT_EQ(back.sample_beta(s, theta).max_abs_diff(m.sample_beta(s, theta)), 0.f);

  // Refused rules change nothing; removal restores the unrejected draws.
  for (model::BetaRejection bad : {model::BetaRejection{1.f, 0.002f, 0.01f, 4},
                                       model::BetaRejection{-0.1f, 0.002f, 0.01f, 4},
                                       model::BetaRejection{0.1f, 0.2f, 0.01f, 4},
                                       model::BetaRejection{0.1f, 0.002f, 0.6f, 4},
                                       model::BetaRejection{0.1f, 0.002f, -0.01f, 4},
                                       model::BetaRejection{0.1f, 0.002f, 0.01f, 0},
                                       model::BetaRejection{std::nanf(""), 0.002f, 0.01f, 4}})
    EXPECT_THROW(m.priors().set_beta_rejection(&bad), std::invalid_argument);
  EXPECT_EQ(m.priors().beta_rejection().max_tries, rule.max_tries);
  m.priors().set_beta_rejection(nullptr);
  EXPECT_FALSE(m.priors().has_beta_rejection());
  for (size_t s = 0; s < first.size(); ++s) EXPECT_EQ(m.sample_beta(s, theta).max_abs_diff(unrejected[s]), 0.f);

  // Malformed rules in files are named.
  auto load_of = [&](TensorFile h) {
    const auto bytes = serialize_safetensors(h);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile h = f;
    h.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({0.5f, 0.002f, 0.01f, 2.5f}, {4});
    EXPECT_NE(load_of(h).find("max_tries must be a whole number"), std::string::npos) << load_of(h);
    h.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({1.5f, 0.002f, 0.01f, 2.f}, {4});
    EXPECT_NE(load_of(h).find("max_share must be in [0, 1)"), std::string::npos) << load_of(h);
    h.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({0.5f, 0.002f, 2.f}, {3});
    EXPECT_NE(load_of(h).find("residual.beta_rejection"), std::string::npos) << load_of(h);
  }
  std::remove(path.c_str());
}

// max_curvature > 0 also counts kinked strands (mean curvature over the interior points above it, 1/m): the
// share rises by exactly those strands, the rule redraws on them, the reach gate spares strands that stay
// near the root, and the limits round-trip as F32 [5] / [6].
TEST(ModelPerm, BetaRejectionCountsKinkedStrandsWhenAskedAndStoresTheLimit) {
  PermModel m = tiny_model(6);
  std::vector<float> roots;
  nn::Tensor theta;
  size_t most = 0;
  rule_roots_and_theta(m, roots, theta, most);
  ASSERT_GE(most, 5u);
  const int64_t wd = m.config().residual.w_dim;
  std::vector<float> mean(size_t(wd), 0.f), axes(size_t(8 * wd));
  nn::Rng rng(5);
  for (float& a : axes) a = 3.f * rng.normal();
  m.priors().set_beta_prior(mean, axes);
  // The random tiny model's hair is mostly short and inside the head: judge kinks (and jumps) alone.
  model::BetaRejection none;
  none.min_length = 0.f;
  none.margin = 0.05f;
  // The share without kinks; curv gets each strand's mean curvature (1/m).
  auto strands_of = [&](const nn::Tensor& beta, std::vector<double>& curv) {
    const double base = m.hair_artefact_share(theta, beta, none);  // runs M at the rule's roots
    FilterOptions bald_only;
    bald_only.min_length = 0.f;
    const Strands& st = m.generate(theta, beta, roots.data(), roots.size() / 3, bald_only).strands;
    curv.assign(st.num_strands(), 0.0);
    for (size_t i = 0; i < st.num_strands(); ++i) {
      const float* p = st.strand(i);
      const size_t n = st.strand_size(i);
      double sum = 0;
      for (size_t q = 1; q + 1 < n; ++q) sum += perm::curvature(p + 3 * (q - 1), p + 3 * q, p + 3 * (q + 1));
      curv[i] = n >= 3 ? sum / double(n - 2) : 0.0;
    }
    return base;
  };
  const nn::Tensor beta = m.sample_beta(3);
  std::vector<double> curv;
  const double base = strands_of(beta, curv);
  ASSERT_GT(curv.size(), 4u);
  std::vector<double> sorted = curv;
  std::sort(sorted.begin(), sorted.end());
  model::BetaRejection kink = none;
  kink.max_curvature = float(sorted[sorted.size() / 2]);  // about half the strands are "kinked"
  const size_t above = size_t(std::count_if(curv.begin(), curv.end(), [&](double k) { return k > kink.max_curvature; }));
  ASSERT_GT(above, 0u);
  const double with = m.hair_artefact_share(theta, beta, kink);
  EXPECT_GE(with, double(above) / double(curv.size()) - 1e-12);  // every kinked strand counts
  EXPECT_LE(with, base + double(above) / double(curv.size()) + 1e-12);
  EXPECT_GT(with, base);
  kink.max_curvature = float(sorted.back()) + 1.f;  // above every strand: nothing more counts
  EXPECT_EQ(m.hair_artefact_share(theta, beta, kink), base);
  // kink_min_reach: kinks count only on strands whose tip is that far from the root.
  {
    FilterOptions bald_only;
    bald_only.min_length = 0.f;
    const Strands& st = m.generate(theta, beta, roots.data(), roots.size() / 3, bald_only).strands;
    std::vector<double> reach(st.num_strands());
    for (size_t i = 0; i < st.num_strands(); ++i) {
      const float* p = st.strand(i);
      const float* q = p + 3 * (st.strand_size(i) - 1);
      reach[i] = std::hypot(double(q[0]) - p[0], double(q[1]) - p[1], double(q[2]) - p[2]);
    }
    model::BetaRejection r = none;
    r.max_curvature = 1e-3f;  // every strand bends more than this
    r.kink_min_reach = float(*std::max_element(reach.begin(), reach.end())) + 0.01f;
    EXPECT_EQ(m.hair_artefact_share(theta, beta, r), base) << "no strand reaches that far";
    std::vector<double> rs = reach;
    std::sort(rs.begin(), rs.end());
    r.kink_min_reach = float(rs[rs.size() / 2]);
    const size_t far = size_t(std::count_if(reach.begin(), reach.end(), [&](double x) { return x >= r.kink_min_reach; }));
    const double gated = m.hair_artefact_share(theta, beta, r);
    EXPECT_GE(gated, double(far) / double(reach.size()) - 1e-12);
    EXPECT_LT(gated, 1.0);
    r.kink_min_reach = 0.f;
    EXPECT_EQ(m.hair_artefact_share(theta, beta, r), 1.0);
  }

  // The rule redraws a draw spoilt by kinks alone.
  model::BetaRejection rule = none;
  rule.max_share = float(base + 0.5 * double(above) / double(curv.size()));
  rule.max_curvature = float(sorted[sorted.size() / 2]);
  rule.max_tries = 16;  // enough draws that one passes (shares of a handful of strands come in coarse steps)
  m.priors().set_beta_rejection(&rule);
  ASSERT_GT(m.hair_artefact_share(theta, beta, rule), rule.max_share);
  const nn::Tensor b = m.sample_beta(3, theta);
  EXPECT_GT(m.last_beta_draws(), 1);
  EXPECT_LT(m.last_beta_draws(), rule.max_tries) << "no draw passed the rule";
  EXPECT_LE(m.hair_artefact_share(theta, b, rule), rule.max_share);
  EXPECT_LT(m.hair_artefact_share(theta, b, rule), m.hair_artefact_share(theta, beta, rule));

  // F32 [5] with the limit, [4] without it; both load.
  const std::string path = tmp_path("beta_kink.safetensors");
  m.save(path);
  TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("residual.beta_rejection").shape, (std::vector<int64_t>{5}));
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().beta_rejection().max_curvature, rule.max_curvature);
  back.set_head(head());
  EXPECT_EQ(back.sample_beta(3, theta).max_abs_diff(b), 0.f);
  rule.max_curvature = 0.f;
  m.priors().set_beta_rejection(&rule);
  m.save(path);
  EXPECT_EQ(read_safetensors(path).at("residual.beta_rejection").shape, (std::vector<int64_t>{4}));
  EXPECT_EQ(PermModel::load(path).priors().beta_rejection().max_curvature, 0.f);
  rule.max_curvature = 500.f;
  rule.kink_min_reach = 0.02f;
  m.priors().set_beta_rejection(&rule);
  m.save(path);
  EXPECT_EQ(read_safetensors(path).at("residual.beta_rejection").shape, (std::vector<int64_t>{6}));
  EXPECT_EQ(PermModel::load(path).priors().beta_rejection().kink_min_reach, 0.02f);
  EXPECT_EQ(PermModel::load(path).priors().beta_rejection().max_curvature, 500.f);
  // Bad limits are refused (nothing changes) and named in files.
  for (float bad : {-1.f, 2e5f, std::nanf("")}) {
    model::BetaRejection r;
    r.max_curvature = bad;
    EXPECT_THROW(m.priors().set_beta_rejection(&r), std::invalid_argument) << bad;
    r.max_curvature = 0.f;
    r.kink_min_reach = bad < 0 ? bad : (bad > 1 ? 0.6f : bad);
    EXPECT_THROW(m.priors().set_beta_rejection(&r), std::invalid_argument) << "reach " << r.kink_min_reach;
  }
  EXPECT_EQ(m.priors().beta_rejection().max_share, rule.max_share);
  auto load_of = [&](TensorFile h) {
    const auto bytes = serialize_safetensors(h);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  f.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({0.5f, 0.002f, 0.01f, 2.f, -5.f}, {5});
  EXPECT_NE(load_of(f).find("max_curvature must be in [0, 1e5]"), std::string::npos) << load_of(f);
  f.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({0.5f, 0.002f, 0.01f, 2.f, 1.f, 1.f}, {6});
  EXPECT_NE(load_of(f).find("kink_min_reach must be in [0, 0.5]"), std::string::npos) << load_of(f);
  f.tensors["residual.beta_rejection"] = perm::Tensor::from<float>({0.5f, 0.002f, 0.01f, 2.f, 1.f, 0.1f, 1.f}, {7});
  EXPECT_NE(load_of(f).find("residual.beta_rejection"), std::string::npos) << load_of(f);
  std::remove(path.c_str());
}

// With a kernel θ prior, centre_tries > 1 keeps the redraws around the first draw's centre (so rejection
// cannot shift the samples toward the centres that pass most often), at bandwidth × shrink^j.
TEST(ModelPerm, ThetaRejectionCanRedrawAroundTheFirstDrawsCentre) {
  PermModel m = tiny_model(6);
  const int64_t wd = m.config().guide.w_dim;
  const int K = 3;
  // Centres 100 apart on every W dimension; one axis (dimension 0, sd 500 after the bandwidth 0.25).
  std::vector<float> mean(size_t(wd), 100.f), axes(size_t(wd), 0.f), centres(size_t(K) * size_t(wd));
  axes[0] = 2000.f;  // wide: the offset moves the guides, not only the centre
  for (int c = 0; c < K; ++c)
    for (int64_t j = 0; j < wd; ++j) centres[size_t(c) * size_t(wd) + size_t(j)] = 100.f * float(c);
  m.priors().set_theta_prior(mean, axes, false, centres, 0.25f);
  auto centre_of = [](const nn::Tensor& t) { return int(std::lround(t[1] / 100.f)); };
  const float margin = 0.002f;
  const int seeds = 40;
  std::vector<nn::Tensor> first(seeds);
  for (int s = 0; s < seeds; ++s) first[size_t(s)] = m.sample_theta(uint64_t(s));
  // max_share 0: every draw with any guide inside the head is redrawn.
  auto run = [&](int centre_tries, float shrink, int max_tries, int& redrawn, int& moved) {
    model::ThetaRejection rule{0.f, margin, max_tries, centre_tries, shrink};
    m.priors().set_theta_rejection(&rule);
    redrawn = moved = 0;
    for (int s = 0; s < seeds; ++s) {
      const nn::Tensor t = m.sample_theta(uint64_t(s));
      redrawn += m.last_theta_draws() > 1;
      moved += centre_of(t) != centre_of(first[size_t(s)]);
    }
    m.priors().set_theta_rejection(nullptr);
  };
  int redrawn = 0, moved = 0;
  run(1, 1.f, 6, redrawn, moved);  // a new centre on every redraw: redrawn seeds wander to other centres
  ASSERT_GT(redrawn, 10) << "too few draws were rejected for the test to say anything";
  EXPECT_GT(moved, 0);
  run(6, 1.f, 6, redrawn, moved);  // all six draws around the first centre
  EXPECT_GT(redrawn, 10);
  EXPECT_EQ(moved, 0);
  // A shrink of 1e-3 puts the second draw near its centre (sd 0.5 along the axis instead of 500). For the seeds
  // whose first draw penetrates more than that centre, a rule passing the centre keeps the second draw.
  double centre_share[K];
  for (int c = 0; c < K; ++c) centre_share[c] = m.guide_penetration_share(nn::Tensor::full({wd}, 100.f * float(c)), margin);
  int checked = 0;
  for (int s = 0; s < seeds; ++s) {
    const int c = centre_of(first[size_t(s)]);
    const double share0 = m.guide_penetration_share(first[size_t(s)], margin);
    if (!(share0 > centre_share[c] + 0.05)) continue;
    model::ThetaRejection rule{float(centre_share[c] + 0.02), margin, 2, 2, 1e-3f};
    m.priors().set_theta_rejection(&rule);
    const nn::Tensor t = m.sample_theta(uint64_t(s));
    m.priors().set_theta_rejection(nullptr);
    ++checked;
    EXPECT_EQ(centre_of(t), c) << "seed " << s;
    EXPECT_LT(std::fabs(t[0] - 100.f * float(c)), 2.5f) << "seed " << s;  // 5 sd of the shrunk spread
  }
  EXPECT_GT(checked, 0) << "no seed's first draw penetrated more than its centre";
}

// set_head keeps a handle on the head's SDF grid and builds nothing: a model without a rejection rule never
// pays for the grid, and one with a rule builds it at its first lookup, even after the Head object is gone.
TEST(ModelPerm, SetHeadLeavesTheSdfGridUnbuiltUntilARejectionLookup) {
  PermModel m = tiny_model(2);
  auto fresh = std::make_unique<Head>(Head::load(std::string(PERM_ASSETS_DIR) + "/head"));
  std::shared_ptr<const SdfGridOnDemand> grid = fresh->sdf_grid_on_demand();
  m.set_head(*fresh);
  EXPECT_FALSE(grid->built()) << "set_head built the SDF grid";
  const auto roots = test_roots(100);
  m.generate(m.sample_theta(1), m.sample_beta(1), roots.data(), 100);
  EXPECT_FALSE(grid->built()) << "sampling without a rejection rule built the SDF grid";
  fresh.reset();  // the model's handle keeps what it needs
  model::ThetaRejection rule;
  rule.max_share = 0.5f;
  m.priors().set_theta_rejection(&rule);
  const double share = m.guide_penetration_share(m.theta_avg(), 0.002f);
  EXPECT_TRUE(grid->built());
  // The grid it built is the head's own.
  const SdfGrid& g = grid->grid(), &ref = head().sdf_grid();
  EXPECT_EQ(g.nx, ref.nx);
  EXPECT_EQ(g.values, ref.values);
  EXPECT_GE(share, 0.0);
  EXPECT_LE(share, 1.0);
  EXPECT_NO_THROW(m.sample_theta(3));
}

TEST(ModelPerm, MixtureBetaPriorPicksComponentsByWeightAndRoundTrips) {
  PermModel m = tiny_model(6);
  const int wd = m.config().residual.w_dim, k = 2, K = 3;
  const nn::Tensor z = m.sample_beta(7);
  std::vector<float> means(size_t(K) * wd), axes(size_t(K) * k * wd);
  // Components far apart (means 0, 100, 200 on every dimension) with small axes: a draw names its component.
  for (int c = 0; c < K; ++c)
    for (int j = 0; j < wd; ++j) means[size_t(c) * wd + j] = 100.f * float(c);
  for (size_t i = 0; i < axes.size(); ++i) axes[i] = 0.01f * float(int(i * 7919 % 201) - 100);
  m.priors().set_beta_prior_mixture({2.f, 1.f, 1.f}, means, axes);  // normalised to 0.5, 0.25, 0.25
  ASSERT_EQ(m.priors().beta_prior_mixture_size(), K);
  ASSERT_EQ(m.priors().beta_prior_components(), k);
  EXPECT_FLOAT_EQ(m.priors().beta_prior_weights()[0], 0.5f);
  EXPECT_FLOAT_EQ(m.priors().beta_prior_weights()[2], 0.25f);
  std::vector<int> count(size_t(K), 0);
  for (uint64_t seed = 0; seed < 2000; ++seed) {
    const nn::Tensor b = m.sample_beta(seed);
    const int c = int(std::lround(b.at({0, 0}) / 100.f));
    ASSERT_GE(c, 0);
    ASSERT_LT(c, K);
    ++count[size_t(c)];
    if (seed == 7) {
      // The draw z is the one without a prior; the axes are those of the picked component.
      for (int j = 0; j < wd; ++j) {
        double want = means[size_t(c) * wd + j];
        for (int i = 0; i < k; ++i) want += double(z.at({0, i})) * axes[(size_t(c) * k + i) * wd + j];
        ASSERT_NEAR(b.at({1, j}), want, 1e-4) << "dim " << j;
      }
    }
  }
  // Binomial standard deviations: sqrt(2000 · 0.25 · 0.75) = 19.4, sqrt(2000 · 0.5 · 0.5) = 22.4.
  EXPECT_NEAR(count[0], 1000, 5 * 22.4);
  EXPECT_NEAR(count[1], 500, 5 * 19.4);
  EXPECT_NEAR(count[2], 500, 5 * 19.4);
  const std::string path = tmp_path("mixture.safetensors");
  m.save(path, {}, DType::F16);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("residual.beta_prior.mean").shape, (std::vector<int64_t>{K, wd}));
  EXPECT_EQ(f.at("residual.beta_prior.axes").shape, (std::vector<int64_t>{K, k, wd}));
  EXPECT_EQ(f.at("residual.beta_prior.weights").shape, (std::vector<int64_t>{K}));
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().beta_prior_weights(), m.priors().beta_prior_weights());
  EXPECT_EQ(back.priors().beta_prior_mean(), means);
  EXPECT_EQ(back.priors().beta_prior_axes(), axes);
  for (uint64_t seed : {0ull, 5ull, 99ull}) EXPECT_EQ(back.sample_beta(seed).max_abs_diff(m.sample_beta(seed)), 0.f);
  // Malformed files are named.
  auto load_of = [&](TensorFile g) {
    const auto bytes = serialize_safetensors(g);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile g = f;
    g.tensors.erase("residual.beta_prior.weights");
    EXPECT_NE(load_of(g).find("needs 'residual.beta_prior.weights'"), std::string::npos) << load_of(g);
  }
  {
    TensorFile g = f;
    g.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(std::vector<float>(size_t(k) * wd), {k, wd});
    EXPECT_NE(load_of(g).find("'residual.beta_prior.axes' must be [3, k, "), std::string::npos) << load_of(g);
  }
  {
    TensorFile g = f;
    g.tensors["residual.beta_prior.weights"] = perm::Tensor::from<float>(std::vector<float>{0.5f, -1.f, 0.5f}, {K});
    EXPECT_NE(load_of(g).find("weight must be finite and > 0"), std::string::npos) << load_of(g);
  }
  {
    TensorFile g = f;
    g.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(std::vector<float>(size_t(wd)), {wd});
    EXPECT_NE(load_of(g).find("belongs to a mixture prior"), std::string::npos) << load_of(g);
  }
  std::remove(path.c_str());
  // Bad mixtures are refused and change nothing.
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior_mixture({1.f, 1.f}, means, axes); }).find("mean has"), std::string::npos);
  EXPECT_NE(error_of([&] { m.priors().set_beta_prior_mixture({1.f, 0.f, 1.f}, means, axes); }).find("> 0"), std::string::npos);
  EXPECT_NE(error_of([&] {
              m.priors().set_beta_prior_mixture({1.f, 1.f, 1.f}, means, std::vector<float>(size_t(K) * wd + 1));
            }).find("axes must be [3, k, "),
            std::string::npos);
  EXPECT_EQ(m.priors().beta_prior_mixture_size(), K);
  // K = 1 through the mixture setter is the one-Gaussian prior: the same draws and file layout.
  PermModel one = tiny_model(6), mix1 = tiny_model(6);
  const std::vector<float> m0(means.begin(), means.begin() + wd), a0(axes.begin(), axes.begin() + size_t(k) * wd);
  one.priors().set_beta_prior(m0, a0);
  mix1.priors().set_beta_prior_mixture({3.f}, m0, a0);
  EXPECT_EQ(mix1.priors().beta_prior_weights(), std::vector<float>{1.f});
  for (uint64_t seed : {1ull, 2ull}) EXPECT_EQ(one.sample_beta(seed).max_abs_diff(mix1.sample_beta(seed)), 0.f);
  mix1.save(path);
  EXPECT_FALSE(read_safetensors(path).has("residual.beta_prior.weights"));
  EXPECT_EQ(read_safetensors(path).at("residual.beta_prior.mean").shape, (std::vector<int64_t>{wd}));
  std::remove(path.c_str());
}

TEST(ModelPerm, BetaCentresDrawBetaNearTheNearestThetaCentresAndRoundTrip) {
  PermModel m = tiny_model(6);
  const int64_t gwd = m.config().guide.w_dim;
  const int wd = m.config().residual.w_dim, k = 2, K = 3;
  // θ kernel prior in W, mean 0: centre c is 100 on the dimensions j ≡ c (mod K), 0 elsewhere (no two centres
  // in line with the mean); one axis (dimension 0, sd 2), h = 0.25.
  std::vector<float> tmean(size_t(gwd), 0.f), taxes(size_t(gwd), 0.f), tcentres(size_t(K) * size_t(gwd), 0.f);
  taxes[0] = 2.f;
  for (int c = 0; c < K; ++c)
    for (int64_t j = c; j < gwd; j += K) tcentres[size_t(c) * size_t(gwd) + size_t(j)] = 100.f;
  // β prior: two Gaussians (means 0 and 1000) with different axes; β centres 10·c + 1000·[c == 2].
  std::vector<float> bmeans(size_t(2) * wd), baxes(size_t(2) * k * wd, 0.f), bcentres(size_t(K) * wd);
  for (int j = 0; j < wd; ++j) bmeans[size_t(wd + j)] = 1000.f;
  baxes[0] = 1.f;                          // Gaussian 0, axis 0: dimension 0
  baxes[size_t(k * wd) + 1] = 3.f;         // Gaussian 1, axis 0: dimension 1
  for (int c = 0; c < K; ++c)
    for (int j = 0; j < wd; ++j) bcentres[size_t(c) * wd + j] = 10.f * float(c) + (c == 2 ? 1000.f : 0.f);
  // Refused before there is a kernel θ prior or a β prior; a refused set changes nothing.
  EXPECT_NE(error_of([&] { m.priors().set_beta_centres(bcentres, 0.5f); }).find("kernel theta prior"), std::string::npos);
  m.priors().set_theta_prior(tmean, taxes, false, tcentres, 0.25f);
  EXPECT_NE(error_of([&] { m.priors().set_beta_centres(bcentres, 0.5f); }).find("need a beta prior"), std::string::npos);
  m.priors().set_beta_prior_mixture({1.f, 1.f}, bmeans, baxes);
  EXPECT_NE(error_of([&] { m.priors().set_beta_centres(std::vector<float>(size_t(2) * wd), 0.5f); }).find("one w per theta prior centre"),
            std::string::npos);
  EXPECT_NE(error_of([&] { m.priors().set_beta_centres(bcentres, -1.f); }).find("bandwidth"), std::string::npos);
  std::vector<float> bad = bcentres;
  bad[4] = std::nanf("");
  EXPECT_NE(error_of([&] { m.priors().set_beta_centres(bad, 0.5f); }).find("non-finite"), std::string::npos);
  EXPECT_FALSE(m.priors().has_beta_centres());
  const float hb = 0.5f;
  m.priors().set_beta_centres(bcentres, hb);
  ASSERT_TRUE(m.priors().has_beta_centres());
  EXPECT_EQ(m.priors().beta_centre_component(0), 0);
  EXPECT_EQ(m.priors().beta_centre_component(2), 1);

  // sample_beta(seed, θ) for a θ drawn around centre c is β_c + h_β · z · (the nearest Gaussian's axis), at any ψ.
  const nn::Tensor z = [&] {  // the draw without any prior: its first values are z
    PermModel plain = tiny_model(6);
    return plain.sample_beta(11);
  }();
  std::vector<int> seen(size_t(K), 0);
  for (uint64_t seed = 0; seed < 60; ++seed) {
    const nn::Tensor theta = m.sample_theta(seed, seed % 2 ? 0.6f : 1.f);
    const nn::Tensor t1 = m.sample_theta(seed);
    int c = 0;  // the centre drawn: the one whose dimensions K + c hold 100
    while (c < K && t1[K + c] < 50.f) ++c;
    ASSERT_LT(c, K);
    ASSERT_EQ(m.priors().nearest_theta_centre(theta_wplus_of(m, theta).data()), c) << "seed " << seed;
    ++seen[size_t(c)];
    const nn::Tensor b = m.sample_beta(11, theta);
    ASSERT_EQ(b.dim(0), m.config().beta_ws());
    const int g = c == 2 ? 1 : 0;
    for (int j = 0; j < wd; ++j) {
      double want = bcentres[size_t(c) * wd + j];
      for (int i = 0; i < k; ++i) want += double(hb) * z.at({0, i}) * baxes[(size_t(g) * k + i) * wd + j];
      ASSERT_NEAR(b.at({1, j}), want, 1e-4) << "centre " << c << " dim " << j;
    }
  }
  for (int c = 0; c < K; ++c) EXPECT_GT(seen[size_t(c)], 0) << "centre " << c;
  // Without θ the β prior alone draws, as before centres.
  PermModel no_centres = tiny_model(6);
  no_centres.priors().set_beta_prior_mixture({1.f, 1.f}, bmeans, baxes);
  EXPECT_EQ(m.sample_beta(5).max_abs_diff(no_centres.sample_beta(5)), 0.f);
  // h_β = 0: the centre's own β.
  m.priors().set_beta_centres(bcentres, 0.f);
  {
    const nn::Tensor theta = m.sample_theta(0);
    const int c = m.priors().nearest_theta_centre(theta_wplus_of(m, theta).data());
    const nn::Tensor b = m.sample_beta(3, theta);
    for (int j = 0; j < wd; ++j) ASSERT_EQ(b.at({0, j}), bcentres[size_t(c) * wd + j]);
  }
  m.priors().set_beta_centres(bcentres, hb);

  // Round trip: the tensors, the draws.
  const std::string path = tmp_path("beta_centres.safetensors");
  m.save(path);
  const TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.at("residual.beta_prior.centres").shape, (std::vector<int64_t>{K, wd}));
  EXPECT_EQ(f.at("residual.beta_prior.centre_bandwidth").shape, (std::vector<int64_t>{1}));
  PermModel back = PermModel::load(path);
  EXPECT_EQ(back.priors().beta_centres(), bcentres);
  EXPECT_EQ(back.priors().beta_centre_bandwidth(), hb);
  for (uint64_t seed : {0ull, 9ull}) {
    const nn::Tensor theta = m.sample_theta(seed);
    EXPECT_EQ(back.sample_beta(seed, theta).max_abs_diff(m.sample_beta(seed, theta)), 0.f);
  }
  // Malformed files are named.
  auto load_of = [&](TensorFile g) {
    const auto bytes = serialize_safetensors(g);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile g = f;
    g.tensors.erase("residual.beta_prior.centre_bandwidth");
    EXPECT_NE(load_of(g).find("need both 'residual.beta_prior.centres'"), std::string::npos) << load_of(g);
    g = f;
    g.tensors["residual.beta_prior.centres"] = perm::Tensor::from<float>(std::vector<float>(size_t(2) * wd), {2, wd});
    EXPECT_NE(load_of(g).find("residual.beta_prior.centres"), std::string::npos) << load_of(g);
    g = f;
    g.tensors.erase("guide.theta_prior.centres");
    g.tensors.erase("guide.theta_prior.bandwidth");
    EXPECT_NE(load_of(g).find("without a kernel theta prior"), std::string::npos) << load_of(g);
    g = f;
    g.tensors["residual.beta_prior.centre_bandwidth"] = perm::Tensor::from<float>({std::nanf("")}, {1});
    EXPECT_NE(load_of(g).find("bandwidth must be a finite number >= 0"), std::string::npos) << load_of(g);
  }
  std::remove(path.c_str());
  // They pair with one θ prior: a new θ prior or no β prior removes them.
  m.priors().set_theta_prior(tmean, taxes, false, tcentres, 0.25f);
  EXPECT_FALSE(m.priors().has_beta_centres());
  m.priors().set_beta_centres(bcentres, hb);
  m.priors().set_beta_prior({}, {});
  EXPECT_FALSE(m.priors().has_beta_centres());
}

TEST(ModelPerm, BadBetaPriorTensorsInAFileAreNamed) {
  PermModel m = tiny_model(6);
  const int wd = m.config().residual.w_dim;
  m.priors().set_beta_prior(std::vector<float>(size_t(wd), 0.f), std::vector<float>(size_t(2) * wd, 0.5f));
  const std::string path = tmp_path("badprior.safetensors");
  m.save(path);
  const TensorFile good = read_safetensors(path);
  std::remove(path.c_str());
  auto load_of = [&](TensorFile f) {
    const auto bytes = serialize_safetensors(f);
    return error_of([&] { PermModel::load_memory(bytes.data(), bytes.size(), "p.safetensors"); });
  };
  {
    TensorFile f = good;
    f.tensors.erase("residual.beta_prior.axes");
    EXPECT_NE(load_of(f).find("needs both"), std::string::npos);
  }
  {
    TensorFile f = good;
    f.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(std::vector<float>(size_t(2) * (wd - 1)), {2, wd - 1});
    EXPECT_NE(load_of(f).find("'residual.beta_prior.axes' must be"), std::string::npos);
  }
  {
    TensorFile f = good;
    std::vector<float> mean(size_t(wd), 0.f);
    mean[3] = INFINITY;
    f.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(mean, {wd});
    EXPECT_NE(load_of(f).find("non-finite"), std::string::npos);
  }
}

// ---- inference memory ---------------------------------------------------------------------------------------

TEST(ModelPerm, InferenceAllocatesNoGradientsAndBackwardMatchesAGradModeRun) {
  const std::string path = tmp_path("nograd.safetensors");
  tiny_model(21).save(path);
  PermModel m = PermModel::load(path);
  m.set_head(head());
  EXPECT_FALSE(m.grad_enabled());
  auto params = [&] {
    std::vector<nn::NamedParameter> ps = PermNetworks::guide(m).parameters();
    for (const auto& more : {PermNetworks::superres(m).parameters(), PermNetworks::residual(m).parameters(),
                             PermNetworks::encoder(m).parameters()})
      ps.insert(ps.end(), more.begin(), more.end());
    return ps;
  };
  auto any_grad = [&] {
    for (const auto& p : params())
      if (!p.param->grad.empty()) return true;
    return false;
  };
  EXPECT_FALSE(any_grad()) << "a loaded model holds gradient storage";
  auto [theta, beta] = m.sample(4);
  const auto roots = test_roots(300);
  FilterOptions off;
  off.enabled = false;
  const int keep = omp_get_max_threads();
  omp_set_num_threads(2);  // G→F and D side by side: D's forward runs on a worker thread
  const PermOutput inference = m.generate(theta, beta, roots.data(), 300, off);
  omp_set_num_threads(keep);
  EXPECT_TRUE(inference.branches_concurrent);
  EXPECT_FALSE(any_grad()) << "generate allocated gradient storage";
  // Nothing was kept for backward, on either thread.
  const int64_t R = m.config().texture_resolution();
  EXPECT_THROW(PermNetworks::residual(m).synthesize_backward(nn::Tensor::zeros({1, kResidualCoeffs, R, R}), {}),
               std::logic_error);
  EXPECT_THROW(PermNetworks::superres(m).backward(nn::Tensor::zeros({1, kGuideCoeffs, R, R})), std::logic_error);
  nn::Rng rng(9);
  nn::Tensor a({int64_t(inference.strands.points.size())});
  rng.fill_normal(a);
  // backward() after an inference generate reruns the stages in grad mode ...
  m.generate(theta, beta, roots.data(), 300, off);
  auto [gt0, gb0] = m.backward(a.data());
  EXPECT_FALSE(any_grad()) << "backward (d loss / d latents) allocated parameter gradients";
  // ... and gives the bits of a generate that kept its activations.
  PermModel g = PermModel::load(path);
  g.set_head(head());
  PermOutput kept;
  std::pair<nn::Tensor, nn::Tensor> grads;
  {
    PermGradScope scope(g);
    EXPECT_TRUE(g.grad_enabled());
    omp_set_num_threads(2);
    kept = g.generate(theta, beta, roots.data(), 300, off);
    omp_set_num_threads(keep);
    grads = g.backward(a.data());
  }
  EXPECT_FALSE(g.grad_enabled()) << "PermGradScope did not restore the setting";
  EXPECT_EQ(kept.strands.points, inference.strands.points);
  EXPECT_EQ(kept.guide_strands.points, inference.guide_strands.points);
  EXPECT_EQ(kept.texture.max_abs_diff(inference.texture), 0.f);
  EXPECT_EQ(kept.mask.max_abs_diff(inference.mask), 0.f);
  ASSERT_TRUE(grads.first.same_shape(gt0));
  ASSERT_TRUE(grads.second.same_shape(gb0));
  EXPECT_EQ(std::memcmp(grads.first.data(), gt0.data(), sizeof(float) * size_t(gt0.numel())), 0);
  EXPECT_EQ(std::memcmp(grads.second.data(), gb0.data(), sizeof(float) * size_t(gb0.numel())), 0);
  EXPECT_GT(std::fabs(gt0.sum()) + std::fabs(gb0.sum()), 0.0);
  std::remove(path.c_str());
}
