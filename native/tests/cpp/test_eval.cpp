// perm/train/eval.h: hairstyle descriptors on synthetic hair, precision/recall on point sets with known
// answers, the artefact counter on hand-made strands, and the whole evaluation on a random tiny model.
#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/scalp.h"
#include "perm/train/dataset.h"
#include "perm/train/eval.h"

using namespace perm;
using train::StyleDescriptor;

namespace {

const float kOrigin[3] = {0.f, 0.f, 0.f};

// Roots on a ring of radius 0.09 at elevation `elev` (radians) around the origin.
std::vector<std::array<float, 3>> ring_roots(int n, double elev) {
  std::vector<std::array<float, 3>> r;
  for (int i = 0; i < n; ++i) {
    const double a = 2 * M_PI * (i + 0.5) / n;
    r.push_back({float(0.09 * std::cos(elev) * std::cos(a)), float(0.09 * std::cos(elev) * std::sin(a)),
                 float(0.09 * std::sin(elev))});
  }
  return r;
}

// Straight strands of `length` m hanging along `dir` (unit) from each root, 100 points.
Strands straight(const std::vector<std::array<float, 3>>& roots, float length, std::array<float, 3> dir = {0, 0, -1}) {
  Strands s;
  std::vector<float> p(300);
  for (const auto& r : roots) {
    for (int q = 0; q < 100; ++q)
      for (int d = 0; d < 3; ++d) p[size_t(3 * q + d)] = r[size_t(d)] + length * float(q) / 99.f * dir[size_t(d)];
    s.add_strand(p.data(), 100);
  }
  return s;
}

// Helices (radius 5 mm, period 2 cm) hanging down from each root, 100 points over `length` of centreline.
Strands helices(const std::vector<std::array<float, 3>>& roots, float length) {
  Strands s;
  std::vector<float> p(300);
  for (const auto& r : roots) {
    for (int q = 0; q < 100; ++q) {
      const float t = length * float(q) / 99.f, a = 2.f * float(M_PI) * t / 0.02f;
      p[size_t(3 * q)] = r[0] + 0.005f * (std::cos(a) - 1.f);
      p[size_t(3 * q + 1)] = r[1] + 0.005f * std::sin(a);
      p[size_t(3 * q + 2)] = r[2] - t;
    }
    s.add_strand(p.data(), 100);
  }
  return s;
}

TEST(Eval, DescriptorOfStraightStrandsHasNoCurlAndTheirLength) {
  const Strands s = straight(ring_roots(40, 0.3), 0.2f);
  const StyleDescriptor d = train::style_descriptor(s, kOrigin);
  EXPECT_NEAR(d.length_mean, 0.2, 1e-5);
  EXPECT_NEAR(d.chord_mean, 0.2, 1e-5) << "straight strands reach as far as they are long";
  EXPECT_NEAR(d.length_spread, 0.0, 1e-5);
  EXPECT_NEAR(d.curl_ratio, 0.0, 1e-6) << "straight strands: chord = arc length";
  EXPECT_NEAR(d.curvature_mean, 0.0, 0.1) << "straight strands: no curvature (1/m; float rounding only)";
  EXPECT_GT(d.volume_extent, 0.2) << "the hair spans at least its length";
}

TEST(Eval, DescriptorGrowsWithLengthAndCurls) {
  const auto roots = ring_roots(40, 0.3);
  const StyleDescriptor short_d = train::style_descriptor(straight(roots, 0.05f), kOrigin);
  const StyleDescriptor long_d = train::style_descriptor(straight(roots, 0.25f), kOrigin);
  EXPECT_GT(long_d.length_mean, short_d.length_mean + 0.15);
  EXPECT_GT(long_d.volume_extent, short_d.volume_extent);
  const StyleDescriptor curly = train::style_descriptor(helices(roots, 0.2f), kOrigin);
  EXPECT_GT(curly.curl_ratio, 0.3) << "helices: arc length well above the chord";
  // The chord is what the curl ratio compares with: mean chord / arc length = 1 - curl ratio (equal lengths).
  EXPECT_NEAR(curly.chord_mean / curly.length_mean, 1.0 - curly.curl_ratio, 1e-4);
  EXPECT_LT(curly.chord_mean, 0.7 * curly.length_mean);
  EXPECT_GT(curly.curvature_mean, 100.0) << "a 5 mm helix has curvature ~ 1/(5 mm)·(1 + pitch term)";
  // Length spread: half short, half long.
  Strands mixed = straight(ring_roots(20, 0.3), 0.1f);
  const Strands longer = straight(ring_roots(20, 0.3), 0.3f);
  for (size_t i = 0; i < longer.num_strands(); ++i) mixed.add_strand(longer.strand(i), 100);
  EXPECT_NEAR(train::style_descriptor(mixed, kOrigin).length_spread, 0.1, 1e-4);
}

TEST(Eval, DescriptorPartSeesSideAndCentreParts) {
  const auto crown = ring_roots(40, 1.2);  // elevation ~69°: crown strands
  // Everything combed toward +x: a side part.
  const StyleDescriptor side = train::style_descriptor(straight(crown, 0.1f, {1, 0, 0}), kOrigin);
  EXPECT_NEAR(side.part_asymmetry, 1.0, 1e-5);
  // Each strand away from the midline (x = 0): a centre part, symmetric.
  Strands centre;
  for (const auto& r : crown) {
    const Strands one = straight({r}, 0.1f, {r[0] > 0 ? 1.f : -1.f, 0, 0});
    centre.add_strand(one.strand(0), 100);
  }
  const StyleDescriptor c = train::style_descriptor(centre, kOrigin);
  EXPECT_NEAR(c.part_asymmetry, 0.0, 1e-5);
  EXPECT_NEAR(c.part_spread, 1.0, 1e-5);
  // Strands below 45° elevation are not crown strands.
  EXPECT_EQ(train::style_descriptor(straight(ring_roots(10, 0.2), 0.1f, {1, 0, 0}), kOrigin).part_asymmetry, 0.0);
  EXPECT_EQ(train::style_descriptor(Strands{}, kOrigin).length_mean, 0.0) << "no strands: zeros";
}

Eigen::MatrixXd grid_points(int n, double offset) {
  Eigen::MatrixXd m(n, 2);
  for (int i = 0; i < n; ++i) m(i, 0) = offset + i % 5, m(i, 1) = i / 5;
  return m;
}

TEST(Eval, PrecisionRecallOnKnownSets) {
  const Eigen::MatrixXd a = grid_points(25, 0);
  auto same = train::precision_recall(a, a, 3);
  EXPECT_EQ(same.precision, 1.0);
  EXPECT_EQ(same.recall, 1.0);
  auto far = train::precision_recall(a, grid_points(25, 1000), 3);
  EXPECT_EQ(far.precision, 0.0);
  EXPECT_EQ(far.recall, 0.0);
  // A subset (the first row of the grid, 5 points): every sample is real -> precision 1; most of the real
  // set is far from it -> recall < 1.
  const Eigen::MatrixXd sub = a.topRows(5);
  auto s = train::precision_recall(a, sub, 3);
  EXPECT_EQ(s.precision, 1.0);
  EXPECT_LT(s.recall, 0.9);
  EXPECT_GT(s.recall, 0.0);
  EXPECT_THROW(train::precision_recall(a, a.topRows(3), 3), std::invalid_argument) << "needs > k rows";
  EXPECT_THROW(train::precision_recall(a, Eigen::MatrixXd::Zero(10, 3), 3), std::invalid_argument) << "columns differ";
}

TEST(Eval, StandardiseUsesTheReferenceStatistics) {
  Eigen::MatrixXd ref(4, 2);
  ref << 1, 5, 3, 5, 5, 5, 7, 5;  // column 1 constant: std 0 -> 1
  const Eigen::MatrixXd z = train::standardise(ref, ref);
  EXPECT_NEAR(z.col(0).mean(), 0.0, 1e-12);
  EXPECT_NEAR(z.col(0).squaredNorm() / 4, 1.0, 1e-12);
  EXPECT_NEAR(z.col(1).cwiseAbs().maxCoeff(), 0.0, 1e-12);
}

TEST(Eval, ArtefactCounterOnHandMadeStrands) {
  // A sphere head of radius 9 cm; roots on it.
  const auto sdf = [](const float* p) { return std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) - 0.09f; };
  const std::vector<std::array<float, 3>> r = {{0.09f, 0.f, 0.f}};  // on the equator, +x side
  const float out[3] = {1, 0, 0}, in[3] = {-1, 0, 0};
  Strands s;
  s.add_strand(straight(r, 0.10f, {0, 0, -1}).strand(0), 100);  // fine: tangent, hangs down outside
  s.add_strand(straight(r, 0.10f, {in[0], in[1], in[2]}).strand(0), 100);  // grows into the head
  s.add_strand(straight(r, 0.005f, {out[0], out[1], out[2]}).strand(0), 100);  // 5 mm: short
  s.add_strand(straight(r, 0.90f, {out[0], out[1], out[2]}).strand(0), 100);   // 90 cm: flyaway
  Strands jump = straight(r, 0.10f, {out[0], out[1], out[2]});
  for (int q = 60; q < 100; ++q) jump.points[size_t(3 * q + 2)] += 0.05f;  // one 5 cm segment jump
  s.add_strand(jump.strand(0), 100);
  train::ArtefactOptions o;
  o.max_length = 0.5f;
  o.max_extent = 0.5f;
  const train::ArtefactCounts c = train::count_artefacts(s, sdf, o);
  EXPECT_EQ(c.strands, 5u);
  EXPECT_EQ(c.penetrating, 1u);
  EXPECT_EQ(c.short_strands, 1u);
  EXPECT_EQ(c.flyaway, 2u) << "the 90 cm strand and the segment jump";
  EXPECT_EQ(c.any, 4u);
  EXPECT_DOUBLE_EQ(c.rate(), 0.8);
  // The first strand hangs down from the sphere's equator: its points stay outside (|p| >= 9 cm).
  const train::ArtefactCounts first = train::count_artefacts(straight(r, 0.1f), sdf, o);
  EXPECT_EQ(first.any, 0u);
  // Without an sdf no penetration check; NaN points count as flyaways.
  Strands bad = straight(r, 0.1f);
  bad.points[30] = NAN;
  EXPECT_EQ(train::count_artefacts(bad, nullptr, o).flyaway, 1u);
  EXPECT_EQ(train::count_artefacts(s, nullptr, o).penetrating, 0u);
  EXPECT_EQ(c.upright, 0u) << "none of these rises 45 degrees";
  // Upright strands are counted beside the artefacts: a 10 cm strand straight up from the top of the head, one
  // 60 degrees up, one 30 degrees up (not upright) and a 2 cm one straight up (too short to matter).
  const std::vector<std::array<float, 3>> top = {{0.f, 0.f, 0.09f}};
  Strands up;
  up.add_strand(straight(top, 0.10f, {0, 0, 1}).strand(0), 100);
  up.add_strand(straight(top, 0.10f, {0.5f, 0, 0.8660254f}).strand(0), 100);
  up.add_strand(straight(top, 0.10f, {0.8660254f, 0, 0.5f}).strand(0), 100);
  up.add_strand(straight(top, 0.02f, {0, 0, 1}).strand(0), 100);
  const train::ArtefactCounts u = train::count_artefacts(up, sdf, o);
  EXPECT_EQ(u.upright, 2u);
  EXPECT_EQ(u.any, 0u) << "upright strands are not artefacts";
  EXPECT_DOUBLE_EQ(u.upright_rate(), 0.5);
}

TEST(Eval, OptionsAreCheckedBeforeAnyWork) {
  train::EvalOptions o;
  o.held_out = 0;
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  o = {};
  o.samples = 3;  // k = 3 needs 4
  try {
    train::check_eval_options(o);
    FAIL() << "samples < k + 1 accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("--samples"), std::string::npos) << e.what();
  }
  o = {};
  o.psis = {NAN};
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  o = {};
  o.roots = 0;
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  o = {};
  o.codec_coeffs = {65};
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  o = {};
  o.artefacts.upright_angle = 2.f;  // beyond vertical: nothing could be upright
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  o = {};
  o.artefacts.upright_min_length = NAN;
  EXPECT_THROW(train::check_eval_options(o), std::invalid_argument);
  EXPECT_NO_THROW(train::check_eval_options(train::EvalOptions{}));
}

TEST(Eval, CurlyTransferPairsTheCurliestDonorsWithTheStraightestLongTargets) {
  // curl_ratio, length_mean (m) of 7 samples.
  const double curl[7] = {0.05, 0.40, 0.01, 0.30, 0.02, 0.10, 0.00};
  const double len[7] = {0.20, 0.20, 0.05, 0.20, 0.15, 0.30, 0.10};
  std::vector<train::StyleDescriptor> d(7);
  for (int i = 0; i < 7; ++i) d[size_t(i)].curl_ratio = curl[i], d[size_t(i)].length_mean = len[i];
  using P = std::vector<std::pair<size_t, size_t>>;
  // Donors 1, 3 (most curly first); targets: the straightest of those >= 12 cm (4, then 0), not 6 or 2 (short).
  EXPECT_EQ(train::curly_transfer_pairs(d, 2), (P{{1, 4}, {3, 0}}));
  // No other sample long enough: all the others, straightest first.
  EXPECT_EQ(train::curly_transfer_pairs(d, 2, 1.0), (P{{1, 6}, {3, 2}}));
  // More pairs than targets: as many as there are.
  EXPECT_EQ(train::curly_transfer_pairs(d, 5), (P{{1, 6}, {3, 2}}));  // donors 1 3 5 0 4; left: 6, 2 (short)
  EXPECT_TRUE(train::curly_transfer_pairs({}, 3).empty());
  // moved_toward: 0 at the target, 1 at the donor, the projection in between, 0 for a zero difference.
  const std::vector<double> t = {0, 0}, dn = {2, 0};
  EXPECT_EQ(train::moved_toward(t, dn, {0, 0}), 0.0);
  EXPECT_EQ(train::moved_toward(t, dn, {2, 0}), 1.0);
  EXPECT_DOUBLE_EQ(train::moved_toward(t, dn, {1, 5}), 0.5);
  EXPECT_DOUBLE_EQ(train::moved_toward(t, dn, {-1, 0}), -0.5);
  EXPECT_EQ(train::moved_toward(t, t, {3, 3}), 0.0);
  EXPECT_THROW(train::moved_toward(t, {1}, t), std::invalid_argument);
}

TEST(Eval, WholeEvaluationOnARandomTinyModel) {
  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  const Head head = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  const StrandCodec codec = StrandCodec::load(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors");
  model::PermModel m(model::tiny_config());
  m.init(5, codec);
  train::EvalOptions o;
  o.held_out = 4, o.samples = 6, o.roots = 150, o.codec_strands = 100, o.timing_roots = 300, o.timing_runs = 3;
  std::vector<std::string> sections;
  o.progress = [&](size_t, size_t, const std::string& name) { sections.push_back(name); };
  const train::ModelEval e = train::evaluate_model(m, head, o);
  omp_set_num_threads(threads);
  EXPECT_EQ(sections.size(), 6u);
  EXPECT_EQ(e.pairs.pairs, 3u);
  EXPECT_EQ(e.pairs.guide_distance, 0.0) << "guide strands come from theta only: swapping beta must not move them";
  ASSERT_EQ(e.codec.coeffs.size(), 2u);
  EXPECT_LT(e.codec.position_error[1], e.codec.position_error[0]) << "64 coefficients beat 10";
  EXPECT_GT(e.superres.strands, 0u);
  EXPECT_GT(e.vae.strands, 0u);
  EXPECT_TRUE(std::isfinite(e.superres.position) && std::isfinite(e.vae.curvature));
  ASSERT_EQ(e.samples.size(), 2u);
  for (const auto& q : e.samples) {
    EXPECT_GE(q.pr.precision, 0.0);
    EXPECT_LE(q.pr.recall, 1.0);
    EXPECT_EQ(q.roots, 6u * 150u);
    EXPECT_EQ(q.beta_draws, 6u) << "no beta rejection rule: one draw per sample";
    // One artefact share per sample; the pooled rate is a strand-weighted mean of them, so it lies between.
    ASSERT_EQ(q.sample_artefact_rates.size(), 6u);
    const auto [lo, hi] = std::minmax_element(q.sample_artefact_rates.begin(), q.sample_artefact_rates.end());
    EXPECT_GE(*lo, 0.0);
    EXPECT_LE(*hi, 1.0);
    EXPECT_LE(*lo, q.artefacts.rate() + 1e-12);
    EXPECT_GE(*hi, q.artefacts.rate() - 1e-12);
  }
  EXPECT_EQ(e.timing.runs_ms.size(), 3u);
  EXPECT_GT(e.timing.median_ms, 0.0);
  EXPECT_GT(e.artefact_limits.max_length, 0.0f);
  EXPECT_LT(e.artefact_limits.max_length, 10.0f);
  const std::string text = train::eval_report(e);
  for (const char* s : {"1. codec", "2. F upsampling", "3. VAE", "4. sample quality", "5. disentanglement", "6. full M"})
    EXPECT_NE(text.find(s), std::string::npos) << "report lacks '" << s << "':\n" << text;
  const nlohmann::json j = nlohmann::json::parse(train::eval_json(e));
  EXPECT_EQ(j["disentanglement"]["guide_distance_m"].get<double>(), 0.0);
  EXPECT_TRUE(j["targets"]["full_m_ms"].contains("pass"));
  EXPECT_EQ(j["samples"].size(), 2u);
  // The representation's own floor: the held-out strands through the codec keep their curvature far better
  // with every coefficient than with the 10 that G and F make (the rest are the curls).
  ASSERT_EQ(e.realism_reference.size(), 2u);
  ASSERT_EQ(j["realism_reference"].size(), 2u);
  const auto curvature_w1 = [](const train::RealismStage& st) {
    for (const train::RealismRow& r : st.rows)
      if (r.measure == "curvature") return r.w1_norm;
    return -1.0;
  };
  for (const train::RealismStage& st : e.realism_reference) EXPECT_EQ(st.strands, e.realism_data_strands) << st.stage;
  EXPECT_GE(curvature_w1(e.realism_reference[0]), 0.0);
  EXPECT_LT(curvature_w1(e.realism_reference[0]), curvature_w1(e.realism_reference[1]))
      << "all coefficients must keep the data's curvature better than the first 10";
  EXPECT_NE(text.find("reference: held-out through the codec"), std::string::npos) << text;
  EXPECT_FALSE(e.beta_rejection);
  EXPECT_NE(j["beta_sampling"].get<std::string>().find("N(0, I)"), std::string::npos) << j["beta_sampling"];
  EXPECT_NE(text.find("beta: N(0, I)"), std::string::npos) << text;
  EXPECT_EQ(j["samples"][0]["sample_artefact_rates"].get<std::vector<double>>(), e.samples[0].sample_artefact_rates);
  // Which groom engine grew the held-out styles, and which one the model's pool came from (not recorded
  // for this untrained model; `perm train all` writes it into the "training" metadata).
  EXPECT_EQ(j["groom_engine"].get<int>(), groom::kEngineVersion);
  EXPECT_EQ(j["model_groom_engine"].get<int>(), -1);
  EXPECT_NE(text.find("does not record its pool's engine"), std::string::npos) << text;
  m.set_metadata({{"training", nlohmann::json{{"groom_engine", groom::kEngineVersion}}.dump()}});
  train::EvalOptions quick = o;
  quick.samples = 4, quick.timing_runs = 1;
  omp_set_num_threads(1);
  const train::ModelEval e2 = train::evaluate_model(m, head, quick);
  omp_set_num_threads(threads);
  EXPECT_EQ(e2.model_groom_engine, groom::kEngineVersion);
  // β spread: the random decoder responds to β; one started at the channel means (init_for_training) does
  // not, whatever β, while the styles themselves differ.
  EXPECT_EQ(e.beta_spread.pairs, 3u);
  EXPECT_GT(e.beta_spread.data, 0.0);  // raw codec units here: a random model's std buffer is 1
  EXPECT_GT(e.beta_spread.sampled, 0.0);
  EXPECT_TRUE(j.contains("beta_spread"));
  model::PermNetworks::residual(m).decoder.fc2.weight.value.zero();
  model::PermNetworks::residual(m).decoder.fc2.bias.value.zero();
  m.invalidate();
  omp_set_num_threads(1);
  const train::ModelEval e3 = train::evaluate_model(m, head, quick);
  omp_set_num_threads(threads);
  EXPECT_EQ(e3.beta_spread.encoded, 0.0);
  EXPECT_EQ(e3.beta_spread.sampled, 0.0);
  EXPECT_NEAR(e3.beta_spread.data, e.beta_spread.data, 1e-9) << "the held-out styles are the same";
  // With β ignored, the donor's β makes none of its difference and swapping it moves nothing.
  EXPECT_EQ(e3.pairs.beta_curl_share, 0.0);
  EXPECT_EQ(e3.pairs.curl_moved_beta, 0.0);
  EXPECT_EQ(e3.pairs.curl_moved, 0.0);
  EXPECT_EQ(e3.pairs.curly_pairs, 1u);  // 4 samples: one pair
  EXPECT_EQ(e3.pairs.curly_moved, 0.0) << "a donor's β that changes nothing moves nothing";
  EXPECT_EQ(e.pairs.curly_pairs, 1u);
  EXPECT_TRUE(std::isfinite(e.pairs.curly_moved));
  EXPECT_EQ(j["disentanglement"]["curly_moved"].get<double>(), e.pairs.curly_moved);
  EXPECT_NE(text.find("curly donors (the transfer sheet's protocol)"), std::string::npos) << text;
  EXPECT_GT(e.pairs.beta_curl_share, 0.0) << "the random decoder's β changes the curls";
  EXPECT_TRUE(j["disentanglement"].contains("curl_moved_beta"));
  // Per-style descriptors in the JSON: one row per held-out style / sample, averaging to the means reported.
  {
    const auto& rows = j["held_out"]["descriptors"]["rows"];
    ASSERT_EQ(rows.size(), o.held_out);
    ASSERT_EQ(j["samples"][0]["descriptors"]["rows"].size(), o.samples);
    ASSERT_EQ(j["held_out"]["descriptors"]["names"].size(), size_t(train::StyleDescriptor::kSize));
    double len = 0;
    for (const auto& r : rows) len += r[0].get<double>() / double(rows.size());
    EXPECT_NEAR(len, e.held_out_mean.length_mean, 1e-12);
    EXPECT_EQ(e.samples[0].descriptors.size(), o.samples);
  }
  // Curls kept through the VAE: the GT side is the held-out textures' own curl statistics, computed here
  // directly; the zeroed decoder's side is the same whatever the style's curls (its residual is constant).
  {
    const train::VaeCurls& vc = e.vae_curls;
    ASSERT_EQ(vc.styles, o.held_out);
    const int R = m.config().texture_resolution();
    train::GroomTextureSource src(head, m.codec(), R, /*held_out=*/true);
    double curl = 0;
    for (size_t i = 0; i < o.held_out; ++i) {
      const GeometryTexture t = src.texture(i);
      std::vector<float> c;
      size_t n = 0;
      for (size_t q = 0; q < t.mask.size(); ++q)
        if (t.mask[q]) {
          for (int k = 0; k < kMaxCoeffs; ++k) c.push_back(t.coeffs[size_t(k) * t.mask.size() + q]);
          ++n;
        }
      Strands s = Strands::uniform(n, kStrandSamples);
      m.codec().decode_into(c.data(), kMaxCoeffs, n, kMaxCoeffs, nullptr, s.points.data());
      curl += train::style_descriptor(s, head.centroid()).curl_ratio / double(o.held_out);
    }
    EXPECT_NEAR(vc.curl_ratio_gt, curl, 1e-9);
    EXPECT_NEAR(e3.vae_curls.curl_ratio_gt, vc.curl_ratio_gt, 1e-12) << "the same held-out styles";
    EXPECT_LE(vc.curly, vc.styles);
    EXPECT_TRUE(j.contains("vae_curls"));
    EXPECT_NE(text.find("curls kept"), std::string::npos);
  }
  EXPECT_EQ(train::eval_report(e2).find("NOTE"), std::string::npos);
  train::ModelEval e4 = e2;
  e4.model_groom_engine = groom::kEngineVersion + 1;
  EXPECT_NE(train::eval_report(e4).find("the engines differ"), std::string::npos);
}

}  // namespace
