// Trainers of the networks (perm/train/trainers.h), on the tiny configuration and a small fixed pool of groom
// textures: losses fall, resume repeats an uninterrupted run bit for bit, the R1 estimate matches a finite
// difference of the penalty, bad inputs fail before any long work, the pipeline writes a loadable model.
#include <Eigen/Dense>
#include <gtest/gtest.h>
#include <omp.h>

#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <functional>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>

#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/scalp.h"
#include "perm/train/trainers.h"
#include "train/trainer_detail.h"

namespace fs = std::filesystem;
using namespace perm;

namespace {

class Trainers : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    // The tiny networks run thousands of small parallel regions per step; on a loaded machine OpenMP's
    // spinning threads cost 10x. One thread keeps the suite at a few seconds.
    threads_ = omp_get_max_threads();
    omp_set_num_threads(1);
    head_ = std::make_unique<Head>(Head::load(std::string(PERM_ASSETS_DIR) + "/head"));
    codec_ = std::make_unique<StrandCodec>(StrandCodec::load(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors"));
    // Cached on disk (resumable, atomic writes): ctest runs every test in its own process.
    const fs::path dir = fs::temp_directory_path() / "perm_trainers_pool_tiny32";
    pool_ = std::make_unique<train::TrainingPool>(train::groom_pool(dir.string(), *head_, *codec_, 32, 6));
  }
  static void TearDownTestSuite() {
    head_.reset(), codec_.reset(), pool_.reset();
    omp_set_num_threads(threads_);
  }
  static int threads_;
  static std::unique_ptr<Head> head_;
  static std::unique_ptr<StrandCodec> codec_;
  static std::unique_ptr<train::TrainingPool> pool_;

  static model::PermModel tiny_model(uint64_t seed = 3) {
    model::PermModel m(model::tiny_config());
    m.init(seed, *codec_);
    train::init_for_training(m, train::channel_stats(*pool_));
    return m;
  }
  static train::TrainerOptions options(uint64_t steps) {
    train::TrainerOptions o;
    o.steps = steps;
    o.batch = 4;
    o.progress = false;
    o.geo_strands = 64;
    return o;
  }
  fs::path temp_dir(const std::string& name) {
    fs::path d = fs::temp_directory_path() / ("perm_trainers_" + name + "_" + std::to_string(::getpid()));
    fs::remove_all(d);
    fs::create_directories(d);
    return d;
  }
};
int Trainers::threads_ = 1;
std::unique_ptr<Head> Trainers::head_;
std::unique_ptr<StrandCodec> Trainers::codec_;
std::unique_ptr<train::TrainingPool> Trainers::pool_;

bool same_parameters(const std::vector<nn::NamedParameter>& a, const std::vector<nn::NamedParameter>& b,
                     std::string* first_diff) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i)
    if (a[i].param->value.numel() != b[i].param->value.numel() ||
        std::memcmp(a[i].param->value.data(), b[i].param->value.data(), sizeof(float) * a[i].param->value.numel()) != 0) {
      *first_diff = a[i].name;
      return false;
    }
  return true;
}

TEST_F(Trainers, BatchSplitsTexturesAsTheNetworksWantThem) {
  train::TextureBatch b = train::make_batch(*pool_, {1, 4}, 8);
  ASSERT_EQ(b.guide.shape(), (nn::Shape{2, 10, 8, 8}));
  ASSERT_EQ(b.residual.shape(), (nn::Shape{2, 54, 32, 32}));
  const GeometryTexture t = pool_->get(4);
  // Guide texel (h', w') = texel (4h', 4w') of channels 0..9 (nearest downsample 32 -> 8).
  EXPECT_EQ(b.guide.at({1, 7, 3, 5}), t.at(7, 12, 20));
  EXPECT_EQ(b.guide_mask.at({1, 0, 3, 5}), float(t.mask[12 * 32 + 20]));
  EXPECT_EQ(b.residual.at({1, 3, 9, 17}), t.at(13, 9, 17));
  EXPECT_EQ(b.low.at({1, 9, 31, 0}), t.at(9, 31, 0));
  EXPECT_EQ(train::batch_indices(5, 7, 4, 6), train::batch_indices(5, 7, 4, 6));
  EXPECT_NE(train::batch_indices(5, 7, 16, 6), train::batch_indices(5, 8, 16, 6));
}

// G's trainer batches from the guide cache: the same floats as make_batch's guides, for any items in any order.
TEST_F(Trainers, GuideCacheBatchesAreMakeBatchsGuidesBitForBit) {
  const train::detail::GuideCache c = train::detail::guide_cache(*pool_, 8);
  ASSERT_EQ(c.size, pool_->size());
  for (const std::vector<size_t>& idx : {std::vector<size_t>{1, 4}, std::vector<size_t>{5, 0, 5, 2}}) {
    const train::TextureBatch want = train::make_batch(*pool_, idx, 8), got = train::detail::guide_batch(c, idx);
    ASSERT_EQ(got.guide.shape(), want.guide.shape());
    ASSERT_EQ(got.guide_mask.shape(), want.guide_mask.shape());
    EXPECT_EQ(0, std::memcmp(got.guide.data(), want.guide.data(), sizeof(float) * want.guide.numel()));
    EXPECT_EQ(0, std::memcmp(got.guide_mask.data(), want.guide_mask.data(), sizeof(float) * want.guide_mask.numel()));
    EXPECT_TRUE(got.low.empty() && got.residual.empty());
  }
  EXPECT_THROW(train::detail::guide_batch(c, {pool_->size()}), std::out_of_range);
}

// The supervised trainers on a 1-style pool (every batch holds the same item, so the loss curve shows the
// optimisation alone, not which styles a batch drew).
TEST_F(Trainers, SuperresLossFalls) {
  model::PermModel m = tiny_model();
  auto one = train::TrainingPool::from_textures({pool_->get(1)});
  train::TrainResult r = train::train_superres(m, one, options(40));
  ASSERT_EQ(r.losses.size(), 40u);
  const double first = r.mean_first("loss", 5), last = r.mean_last("loss", 5);
  EXPECT_LT(last, 0.9 * first) << "F's loss should fall on a fixed pool: first " << first << " last " << last;
  EXPECT_LT(r.mean_last("pos_mm", 5), r.mean_first("pos_mm", 5));
}

TEST_F(Trainers, VaeLossFalls) {
  model::PermModel m = tiny_model();
  auto one = train::TrainingPool::from_textures({pool_->get(1)});
  train::TrainResult r = train::train_vae(m, one, options(30));
  const double first = r.mean_first("loss", 5), last = r.mean_last("loss", 5);
  EXPECT_LT(last, 0.9 * first) << "the VAE's loss should fall: first " << first << " last " << last;
  // The decoder's normalisation buffers hold the pool's statistics of channels 10..63.
  const train::ChannelStats st = train::channel_stats(one);
  EXPECT_FLOAT_EQ(model::PermNetworks::residual(m).mean[0], st.mean[10]);
  EXPECT_FLOAT_EQ(model::PermNetworks::residual(m).std_dev[53], st.std[63]);
}

// The decoder must keep β's information: trained on 4 distinct styles, the textures it decodes from their
// encodings differ from each other about as the styles do. From torch's random head init it collapsed to one
// β-independent texture (the channel medians); init_for_training starts it at the means instead.
TEST_F(Trainers, VaeDecodesDistinctStylesDistinctly) {
  model::PermModel m = tiny_model();
  std::vector<GeometryTexture> four;
  for (size_t i = 0; i < 4; ++i) four.push_back(pool_->get(i));
  auto pool4 = train::TrainingPool::from_textures(four);
  // After init_for_training the decoder emits the channel means for any β.
  {
    nn::Tensor ws({2, m.config().beta_ws(), m.config().residual.w_dim});
    nn::Rng rng(5);
    rng.fill_normal(ws);
    model::TextureOutput out = model::PermNetworks::residual(m).synthesize(ws);
    EXPECT_FLOAT_EQ(out.image.at({1, 7, 3, 4}), model::PermNetworks::residual(m).mean[7]);
  }
  train::TrainerOptions o = options(60);
  o.lr = 0.005f;
  train::train_vae(m, pool4, o);
  train::TextureBatch b = train::make_batch(pool4, {0, 1, 2, 3}, m.config().guide_resolution());
  model::ResidualDecoder& D = model::PermNetworks::residual(m);
  model::EncoderOutput enc = model::PermNetworks::encoder(m).forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
  nn::Tensor ws({4, m.config().beta_ws(), m.config().residual.w_dim});
  for (int64_t n = 0; n < 4; ++n)
    for (int k = 0; k < m.config().beta_ws(); ++k)
      for (int j = 0; j < m.config().residual.w_dim; ++j) ws.at({n, k, j}) = enc.mu.at({n, j});
  model::TextureOutput out = D.synthesize(ws);
  // Mean |item a - item b| over pairs, channels and texels, in std units, for the decoded and the true textures.
  auto spread = [&](const nn::Tensor& t) {
    const int64_t C = t.dim(1), RR = t.dim(2) * t.dim(3);
    double s = 0;
    for (int64_t a = 0; a < 4; ++a)
      for (int64_t bb = a + 1; bb < 4; ++bb)
        for (int64_t c = 0; c < C; ++c)
          for (int64_t i = 0; i < RR; ++i)
            s += std::fabs(t[(a * C + c) * RR + i] - t[(bb * C + c) * RR + i]) / D.std_dev[c];
    return s / (6.0 * C * RR);
  };
  const double decoded = spread(out.image), truth = spread(b.residual);
  // A collapsed decoder gives ~0. 60 steps reach ~0.2 of the truth, and how close depends on every float of
  // the trajectory (0.20 / 0.17 at 60 / 90 steps after a change in the conv tiling), hence the margin.
  EXPECT_GT(decoded, 0.1 * truth) << "decoded spread " << decoded << " vs the styles' " << truth;
}

// curvature_weight scales L_geo's curvature term in the VAE's loss (the logged "geo" stays the unweighted
// §7.1 sum, "cur" its curvature term), and a weight that is negative or not finite is refused.
TEST_F(Trainers, VaeCurvatureWeightEntersTheLoss) {
  model::PermModel m = tiny_model();
  train::TrainerOptions o = options(3);
  o.curvature_weight = 25.f;
  train::TrainResult r = train::train_vae(m, *pool_, o);
  const std::vector<std::string> want = {"loss", "l1", "l1_mask", "geo", "kl", "pos_mm", "cur", "spec"};
  ASSERT_EQ(r.loss_names, want);
  for (const auto& row : r.losses) {
    EXPECT_GT(row[6], 0.0);
    EXPECT_EQ(row[7], 0.0);  // spectral weight 0: not computed
    const double published = 10 * (row[1] + row[2]) + row[3] + 1e-4 * row[4];
    EXPECT_NEAR(row[0] - published, 24.0 * row[6], 1e-4 * row[0]);
  }
  for (float bad : {-1.f, std::nanf(""), INFINITY}) {
    o.curvature_weight = bad;
    EXPECT_THROW(train::train_vae(m, *pool_, o), std::invalid_argument) << bad;
  }
}

// The spectral term (ours): logged as "spec", in the loss times spectral_weight, on top of the published loss;
// bad weights are refused.
TEST_F(Trainers, VaeSpectralWeightEntersTheLoss) {
  model::PermModel m = tiny_model();
  train::TrainerOptions o = options(3);
  o.spectral_weight = 40.f;
  train::TrainResult r = train::train_vae(m, *pool_, o);
  ASSERT_EQ(r.loss_names.size(), 8u);
  ASSERT_EQ(r.loss_names[7], "spec");
  for (const auto& row : r.losses) {
    EXPECT_GT(row[7], 0.0);
    const double published = 10 * (row[1] + row[2]) + row[3] + 1e-4 * row[4];
    EXPECT_NEAR(row[0] - published, 40.0 * row[7], 1e-4 * row[0]);
  }
  for (float bad : {-1.f, std::nanf(""), INFINITY}) {
    o.spectral_weight = bad;
    EXPECT_THROW(train::train_vae(m, *pool_, o), std::invalid_argument) << bad;
  }
  // The coefficients' L1 weight (10 in §8) scales that term of the loss alone.
  model::PermModel m2 = tiny_model();
  train::TrainerOptions o2 = options(3);
  o2.coeff_l1_weight = 2.f;
  const train::TrainResult r2 = train::train_vae(m2, *pool_, o2);
  for (const auto& row : r2.losses) EXPECT_NEAR(row[0], 2 * row[1] + 10 * row[2] + row[3] + 1e-4 * row[4], 1e-4 * row[0]);
  for (float bad : {-1.f, std::nanf(""), INFINITY}) {
    o2.coeff_l1_weight = bad;
    EXPECT_THROW(train::train_vae(m2, *pool_, o2), std::invalid_argument) << bad;
  }
}

// Adam β1 (ours for F and the VAE; 0 = §8): with bias correction the first step is the same whatever β1, the
// following ones are not; values outside [0, 1) are refused before any work.
TEST_F(Trainers, AdamBeta1ChangesTheStepsAfterTheFirst) {
  model::PermModel a = tiny_model(), b = tiny_model();
  train::TrainerOptions o = options(3);
  const train::TrainResult ra = train::train_vae(a, *pool_, o);
  o.adam_beta1 = 0.9f;
  const train::TrainResult rb = train::train_vae(b, *pool_, o);
  ASSERT_EQ(ra.losses.size(), 3u);
  ASSERT_EQ(rb.losses.size(), 3u);
  EXPECT_DOUBLE_EQ(ra.losses[0][0], rb.losses[0][0]);  // same weights, same batch
  // Step 2's loss is taken after one update: the same update whatever β1 (bias-corrected first moment).
  EXPECT_NEAR(ra.losses[1][0], rb.losses[1][0], 1e-5 * std::fabs(ra.losses[1][0]));
  EXPECT_GT(std::fabs(ra.losses[2][0] - rb.losses[2][0]), 1e-4 * std::fabs(ra.losses[2][0]));
  for (float bad : {-0.1f, 1.f, std::nanf("")}) {
    o.adam_beta1 = bad;
    EXPECT_THROW(train::train_vae(b, *pool_, o), std::invalid_argument) << bad;
    EXPECT_THROW(train::train_superres(b, *pool_, o), std::invalid_argument) << bad;
  }
}

// fit_beta_prior: the Gaussian of the encoder's aggregate posterior (mean μ; Cov(μ) + diag(mean σ²) = AᵀA,
// its axes by decreasing variance), and sample_beta then draws from it.
TEST_F(Trainers, BetaPriorIsTheAggregatePosteriorAndSamplingFollowsIt) {
  model::PermModel m = tiny_model();
  train::train_vae(m, *pool_, options(3));  // any encoder will do; a briefly trained one has BN statistics
  const int wd = m.config().residual.w_dim;
  const size_t n = pool_->size();
  const train::BetaPriorFit fit = train::fit_beta_prior(m, *pool_);
  ASSERT_EQ(fit.styles, n);
  ASSERT_EQ(fit.mean.size(), size_t(wd));
  ASSERT_EQ(fit.axes.size(), size_t(wd) * wd);
  // The same posterior, computed here item by item.
  Eigen::MatrixXd mu(Eigen::Index(n), wd);
  Eigen::VectorXd var = Eigen::VectorXd::Zero(wd);
  model::PermNetworks::encoder(m).set_training(false);
  for (size_t i = 0; i < n; ++i) {
    train::TextureBatch b = train::make_batch(*pool_, {i}, m.config().guide_resolution());
    model::ResidualDecoder& D = model::PermNetworks::residual(m);
    const model::EncoderOutput e = model::PermNetworks::encoder(m).forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    for (int j = 0; j < wd; ++j) {
      mu(Eigen::Index(i), j) = e.mu.at({0, j});
      var[j] += std::exp(double(e.logvar.at({0, j}))) / double(n);
    }
  }
  const Eigen::RowVectorXd mean = mu.colwise().mean();
  Eigen::MatrixXd cov = (mu.rowwise() - mean).transpose() * (mu.rowwise() - mean) / double(n - 1);
  cov.diagonal() += var;
  Eigen::MatrixXd A(wd, wd);
  for (int i = 0; i < wd; ++i)
    for (int j = 0; j < wd; ++j) A(i, j) = fit.axes[size_t(i) * wd + j];
  for (int j = 0; j < wd; ++j) EXPECT_NEAR(fit.mean[size_t(j)], mean[j], 1e-4 * (1 + std::fabs(mean[j])));
  EXPECT_LT((A.transpose() * A - cov).norm(), 1e-3 * cov.norm());
  for (size_t i = 1; i < fit.variances.size(); ++i) EXPECT_GE(fit.variances[i - 1], fit.variances[i]);
  EXPECT_NEAR(fit.total_variance, cov.trace(), 1e-6 * cov.trace());
  EXPECT_NEAR(fit.posterior_variance, var.sum(), 1e-6 * var.sum());
  // Sampled β follow it: the empirical mean of 4 000 draws is within a few standard errors on every axis.
  m.priors().set_beta_prior(fit.mean, fit.axes);
  const int draws = 4000;
  Eigen::MatrixXd w(draws, wd);
  for (int s = 0; s < draws; ++s) {
    const nn::Tensor b = m.sample_beta(uint64_t(s));
    for (int j = 0; j < wd; ++j) w(s, j) = b.at({0, j});
  }
  const Eigen::RowVectorXd wm = w.colwise().mean();
  for (int j = 0; j < wd; ++j)
    EXPECT_NEAR(wm[j], mean[j], 5 * std::sqrt(cov(j, j) / draws) + 1e-6) << "dim " << j;
  const Eigen::MatrixXd wc = (w.rowwise() - wm).transpose() * (w.rowwise() - wm) / double(draws - 1);
  EXPECT_LT((wc - cov).norm(), 0.15 * cov.norm());
  EXPECT_THROW(train::fit_beta_prior(m, *pool_, 0), std::invalid_argument);
  // One style: its own posterior, N(μ, diag σ²).
  const train::BetaPriorFit one = train::fit_beta_prior(m, *pool_, 1);
  EXPECT_EQ(one.styles, 1u);
  EXPECT_NEAR(one.total_variance, one.posterior_variance, 1e-6 * one.posterior_variance);
}

// fit_beta_prior with K components: k-means clusters of the posterior means, each component its cluster's
// Gaussian (Cov(μ) + diag(mean σ²); one style: diag σ²), weight = its share; every style is nearest its own
// component's mean (Lloyd's fixed point). As many components as styles: each style's own posterior.
TEST_F(Trainers, MixtureBetaPriorIsTheClustersOfTheAggregatePosterior) {
  model::PermModel m = tiny_model();
  train::train_vae(m, *pool_, options(3));
  const int wd = m.config().residual.w_dim;
  const size_t n = pool_->size();
  Eigen::MatrixXd mu(Eigen::Index(n), wd), var(Eigen::Index(n), wd);
  model::PermNetworks::encoder(m).set_training(false);
  for (size_t i = 0; i < n; ++i) {
    train::TextureBatch b = train::make_batch(*pool_, {i}, m.config().guide_resolution());
    model::ResidualDecoder& D = model::PermNetworks::residual(m);
    const model::EncoderOutput e = model::PermNetworks::encoder(m).forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    for (int j = 0; j < wd; ++j) mu(Eigen::Index(i), j) = e.mu.at({0, j}), var(Eigen::Index(i), j) = std::exp(double(e.logvar.at({0, j})));
  }
  auto check = [&](const train::BetaPriorFit& fit, int K) {
    ASSERT_EQ(fit.components, K);
    ASSERT_EQ(fit.weights.size(), size_t(K));
    ASSERT_EQ(fit.mean.size(), size_t(K) * wd);
    ASSERT_EQ(fit.axes.size(), size_t(K) * wd * wd);
    // Each style's nearest component mean.
    std::vector<int> label(n);
    for (size_t i = 0; i < n; ++i) {
      double best = 1e300;
      for (int c = 0; c < K; ++c) {
        double d = 0;
        for (int j = 0; j < wd; ++j) d += std::pow(mu(Eigen::Index(i), j) - fit.mean[size_t(c) * wd + j], 2);
        if (d < best) best = d, label[i] = c;
      }
    }
    double wsum = 0;
    for (int c = 0; c < K; ++c) {
      std::vector<size_t> rows;
      for (size_t i = 0; i < n; ++i)
        if (label[i] == c) rows.push_back(i);
      ASSERT_FALSE(rows.empty()) << "component " << c << " is nearest to no style";
      EXPECT_NEAR(fit.weights[size_t(c)], double(rows.size()) / double(n), 1e-6);
      wsum += fit.weights[size_t(c)];
      const Eigen::Index nk = Eigen::Index(rows.size());
      Eigen::MatrixXd x(nk, wd);
      Eigen::VectorXd v = Eigen::VectorXd::Zero(wd);
      for (Eigen::Index r = 0; r < nk; ++r) x.row(r) = mu.row(Eigen::Index(rows[size_t(r)])), v += var.row(Eigen::Index(rows[size_t(r)])).transpose() / double(nk);
      const Eigen::RowVectorXd mean = x.colwise().mean();
      Eigen::MatrixXd cov = nk > 1 ? Eigen::MatrixXd((x.rowwise() - mean).transpose() * (x.rowwise() - mean) / double(nk - 1))
                                   : Eigen::MatrixXd::Zero(wd, wd);
      cov.diagonal() += v;
      Eigen::MatrixXd A(wd, wd);
      for (int i = 0; i < wd; ++i)
        for (int j = 0; j < wd; ++j) A(i, j) = fit.axes[(size_t(c) * wd + i) * wd + j];
      for (int j = 0; j < wd; ++j) EXPECT_NEAR(fit.mean[size_t(c) * wd + j], mean[j], 1e-4 * (1 + std::fabs(mean[j])));
      EXPECT_LT((A.transpose() * A - cov).norm(), 1e-3 * cov.norm()) << "component " << c;
    }
    EXPECT_NEAR(wsum, 1.0, 1e-6);
  };
  const train::BetaPriorFit two = train::fit_beta_prior(m, *pool_, n, 2);
  check(two, 2);
  const train::BetaPriorFit each = train::fit_beta_prior(m, *pool_, n, int(n));
  check(each, int(n));
  // More components than styles: one per style.
  EXPECT_EQ(train::fit_beta_prior(m, *pool_, n, int(n) + 5).components, int(n));
  // The one-Gaussian summary does not depend on K.
  const train::BetaPriorFit one = train::fit_beta_prior(m, *pool_, n, 1);
  EXPECT_NEAR(two.total_variance, one.total_variance, 1e-9 * one.total_variance);
  EXPECT_THROW(train::fit_beta_prior(m, *pool_, n, 0), std::invalid_argument);
  EXPECT_THROW(train::fit_beta_prior(m, *pool_, n, model::kMaxBetaPriorMixture + 1), std::invalid_argument);
  // posterior_noise scales the diag(mean σ²) part: 0 leaves the spread of the μ alone.
  const train::BetaPriorFit bare = train::fit_beta_prior(m, *pool_, n, 1, 0.0);
  {
    const Eigen::RowVectorXd mean = mu.colwise().mean();
    const Eigen::MatrixXd cov = (mu.rowwise() - mean).transpose() * (mu.rowwise() - mean) / double(n - 1);
    Eigen::MatrixXd A(wd, wd);
    for (int i = 0; i < wd; ++i)
      for (int j = 0; j < wd; ++j) A(i, j) = bare.axes[size_t(i) * wd + j];
    EXPECT_LT((A.transpose() * A - cov).norm(), 1e-3 * cov.norm());
    EXPECT_NEAR(bare.total_variance + var.colwise().mean().sum(), one.total_variance, 1e-6 * one.total_variance);
    EXPECT_EQ(bare.posterior_variance, 0.0);
  }
  EXPECT_THROW(train::fit_beta_prior(m, *pool_, n, 1, -0.5), std::invalid_argument);
  EXPECT_THROW(train::fit_beta_prior(m, *pool_, n, 1, 1.5), std::invalid_argument);
  // The model takes the fit as it is.
  m.priors().set_beta_prior_mixture(two.weights, two.mean, two.axes);
  EXPECT_EQ(m.priors().beta_prior_mixture_size(), 2);
}

// With the head, G's trainer sets the guide roots and logs the penetration term of its guides; without, 0.
TEST_F(Trainers, GuideLogsTheHeadPenetrationTermWithAHead) {
  model::PermModel m = tiny_model();
  train::TrainerOptions o = options(2);
  train::GanOptions g;
  train::TrainResult with = train::train_guide(m, *pool_, o, g, head_.get());
  ASSERT_EQ(with.loss_names.back(), "pen");
  EXPECT_EQ(m.guide_roots().size(), size_t(3 * 8 * 8));
  for (const auto& row : with.losses) EXPECT_TRUE(std::isfinite(row.back()) && row.back() >= 0);
  // The untrained model's near-mean guides hang through the face and neck: the term must see that.
  EXPECT_GT(with.losses.front().back(), 0.0) << "the penetration term was never computed";
  model::PermModel m2 = tiny_model();
  train::TrainResult without = train::train_guide(m2, *pool_, o, g);
  for (const auto& row : without.losses) EXPECT_EQ(row.back(), 0.0);
  g.penetration_weight = -1;
  EXPECT_THROW(train::train_guide(m2, *pool_, o, g, head_.get()), std::invalid_argument);
}

// The residual (curl) part of a curly groom's texture must be coherent between neighbouring texels, or no
// texture model can learn more than its mean (issue 5: per-strand random curl phases made it noise).
TEST_F(Trainers, CurlyTexturesAreCoherentBetweenNeighbours) {
  const train::GroomTextureSource src(*head_, *codec_, 64);
  groom::Style st = src.style(0);
  st.local.curl_type = 3;
  st.local.curl_radius = 0.012f;
  st.local.curl_period = 0.04f;
  st.local.clump = 0.2f;
  st.local.length_jitter = 0.15f;  // strands of one cut still differ in length
  st.global.length_top = st.global.length_front = st.global.length_side = st.global.length_back = 0.3f;
  st.global.bald_crown = 0, st.global.recede = 0, st.global.undercut_height = -1.f;
  const GeometryTexture t = src.texture(st);
  // Mean |Δ| of the residual channels 10..63 between horizontal neighbours vs between texels 16 apart.
  auto diff = [&](int step) {
    double sum = 0;
    size_t n = 0;
    for (int r = 0; r < t.height; ++r)
      for (int c = 0; c + step < t.width; ++c) {
        if (!t.mask[size_t(r) * t.width + c] || !t.mask[size_t(r) * t.width + c + step]) continue;
        for (int k = 10; k < t.channels; ++k) sum += std::abs(t.at(k, r, c) - t.at(k, r, c + step));
        ++n;
      }
    return n ? sum / double(n) : 0.0;
  };
  const double near = diff(1), far = diff(16);
  ASSERT_GT(far, 0.0) << "no hair texels";
  EXPECT_LT(near, 0.5 * far) << "neighbouring texels' curls are as unrelated as distant ones (near " << near
                              << ", far " << far << ")";
}

// Each GAN player against a (nearly) frozen opponent must lower its own loss: D alone learns to separate
// real from fake, G alone learns to fool a fixed D. This pins the wiring of both gradients.
TEST_F(Trainers, GuideEachPlayerLowersItsLossAgainstAFrozenOpponent) {
  {
    model::PermModel m = tiny_model();
    train::TrainerOptions o = options(30);
    o.lr = 1e-9f;  // G frozen
    train::GanOptions g;
    g.d_lr = 0.002f;
    train::TrainResult r = train::train_guide(m, *pool_, o, g);
    EXPECT_LT(r.mean_last("loss_d", 5), 0.8 * r.mean_first("loss_d", 5));
    EXPECT_GT(r.mean_last("real", 5) - r.mean_last("fake", 5), r.mean_first("real", 5) - r.mean_first("fake", 5));
    EXPECT_GT(r.mean_last("r1", 1), 0.0) << "R1 ran at step 16";
  }
  {
    model::PermModel m = tiny_model();
    std::vector<float> before(model::PermNetworks::guide(m).decoder.fc2.weight.value.begin(), model::PermNetworks::guide(m).decoder.fc2.weight.value.end());
    train::TrainerOptions o = options(30);
    train::GanOptions g;
    g.d_lr = 1e-9f;  // D frozen
    train::TrainResult r = train::train_guide(m, *pool_, o, g);
    EXPECT_LT(r.mean_last("loss_g", 5), 0.8 * r.mean_first("loss_g", 5));
    // The EMA generator went into the model.
    double moved = 0;
    for (size_t i = 0; i < before.size(); ++i) moved += std::abs(before[i] - model::PermNetworks::guide(m).decoder.fc2.weight.value[i]);
    EXPECT_GT(moved, 0.0);
  }
}

// D's warm-up: for its first d_warmup_steps only D learns (G, its EMA, w_avg exactly as they were, so the model
// file written at the end is the G it started from), and from there G learns again.
TEST_F(Trainers, GuideDWarmupKeepsGAndTrainsD) {
  auto weights = [](model::PermModel& m) {
    std::vector<float> w;
    for (const auto& p : model::PermNetworks::guide(m).parameters()) w.insert(w.end(), p.param->value.begin(), p.param->value.end());
    return w;
  };
  model::PermModel m = tiny_model();
  const std::vector<float> start = weights(m);
  train::TrainerOptions o = options(30);
  train::GanOptions g;
  g.d_lr = 0.002f;
  g.d_warmup_steps = 30;
  train::TrainResult r = train::train_guide(m, *pool_, o, g);
  EXPECT_EQ(weights(m), start) << "G moved during D's warm-up";
  EXPECT_LT(r.mean_last("loss_d", 5), 0.8 * r.mean_first("loss_d", 5)) << "D did not learn during its warm-up";
  model::PermModel m2 = tiny_model();
  g.d_warmup_steps = 10;
  train::train_guide(m2, *pool_, o, g);
  EXPECT_NE(weights(m2), start) << "G did not learn after the warm-up";
}

template <class F>
void check_resume(const std::string& name, F train, const fs::path& a, const fs::path& b,
                  std::function<std::vector<nn::NamedParameter>(model::PermModel&)> params,
                  std::function<model::PermModel()> make, train::TrainerOptions o) {
  model::PermModel full = make();
  o.dir = a.string();
  train(full, o);
  model::PermModel part = make();
  o.dir = b.string();
  o.stop_after = 3;
  train::TrainResult r1 = train(part, o);
  EXPECT_EQ(r1.last_step, 3u);
  model::PermModel resumed = make();  // fresh weights: everything must come from the checkpoint
  o.stop_after = 0;
  train::TrainResult r2 = train(resumed, o);
  EXPECT_EQ(r2.first_step, 3u) << name;
  EXPECT_EQ(r2.last_step, o.steps) << name;
  std::string diff;
  EXPECT_TRUE(same_parameters(params(full), params(resumed), &diff)) << name << ": parameter " << diff << " differs";
  // The CSV of the resumed run has one row per step, as the uninterrupted one.
  auto rows = [](const fs::path& f) {
    std::ifstream in(f);
    std::string l;
    int n = 0;
    while (std::getline(in, l)) n += !l.empty();
    return n;
  };
  EXPECT_EQ(rows(b / (name + "_losses.csv")), int(o.steps) + 1) << name;
}

TEST_F(Trainers, ResumeContinuesBitIdentically) {
  train::TrainerOptions o = options(6);
  o.checkpoint_every = 2;
  auto make = [] { return tiny_model(11); };
  check_resume(
      "superres", [&](model::PermModel& m, const train::TrainerOptions& t) { return train::train_superres(m, *pool_, t); },
      temp_dir("fa"), temp_dir("fb"), [](model::PermModel& m) { return model::PermNetworks::superres(m).parameters(); }, make, o);
  check_resume(
      "vae", [&](model::PermModel& m, const train::TrainerOptions& t) { return train::train_vae(m, *pool_, t); },
      temp_dir("va"), temp_dir("vb"),
      [](model::PermModel& m) {
        auto p = model::PermNetworks::residual(m).parameters();
        auto e = model::PermNetworks::encoder(m).parameters();
        p.insert(p.end(), e.begin(), e.end());
        return p;
      },
      make, o);
  o.steps = 5;  // an R1 step needs step 16: use interval 2 through options below
  check_resume(
      "guide",
      [&](model::PermModel& m, const train::TrainerOptions& t) {
        train::GanOptions g;
        g.r1_interval = 2;
        return train::train_guide(m, *pool_, t, g);
      },
      temp_dir("ga"), temp_dir("gb"), [](model::PermModel& m) { return model::PermNetworks::guide(m).parameters(); }, make, o);
}

TEST_F(Trainers, R1EstimateMatchesFiniteDifferenceOfThePenalty) {
  model::DiscriminatorConfig dc = train::discriminator_config(model::tiny_config());
  model::GuideDiscriminator D(dc);
  nn::Rng rng(5);
  D.init(rng);
  auto params = D.parameters();
  train::TextureBatch b = train::make_batch(*pool_, {0, 1, 2, 3}, 8);
  const nn::Tensor& mask = b.guide_mask;
  nn::Tensor x({4, 10, 8, 8});
  rng.fill_normal(x);
  const float gt = 5.f, gm = 1.f;
  // At D's initial weights the penalty is rough in θ (every lrelu kink that ∇_x D crosses makes it jump), so no
  // finite difference of it converges there. The estimator's algebra is checked where the penalty is smooth:
  // non-negative inputs, weights and positive biases keep every lrelu on its linear side (the minibatch-stddev
  // stays nonlinear), as double backward would see the net between kinks.
  for (auto& p : params) {
    for (auto& v : p.param->value) v = std::abs(v);
    if (p.name.find("bias") != std::string::npos) p.param->value.fill(2.f);
  }
  for (auto& v : x) v = std::abs(v);
  D.zero_grad();
  const double r1 = train::r1_accumulate(D, x, mask, gt, gm, 1.f, 1e-2f);
  EXPECT_NEAR(r1, train::r1_value(D, x, mask, gt, gm), 1e-9 * std::abs(r1));
  // Directional derivative of the penalty along a random parameter direction d, by central differences.
  std::vector<nn::Tensor> d;
  double est = 0;
  for (auto& p : params) {
    nn::Tensor t(p.param->value.shape());
    rng.fill_normal(t);
    d.push_back(t);
    for (int64_t i = 0; i < t.numel(); ++i) est += double(t[i]) * p.param->grad[i];
  }
  const float eps = 3e-3f;
  auto shift = [&](float a) {
    for (size_t k = 0; k < params.size(); ++k) params[k].param->value.add_(d[k], a);
  };
  shift(eps);
  const double rp = train::r1_value(D, x, mask, gt, gm);
  shift(-2 * eps);
  const double rm = train::r1_value(D, x, mask, gt, gm);
  shift(eps);
  const double fd = (rp - rm) / (2.0 * eps);
  EXPECT_GT(std::abs(fd), 1e-6 * std::abs(r1));
  EXPECT_NEAR(est, fd, 0.01 * std::abs(fd)) << "R1 gradient estimate " << est << " vs finite difference " << fd;
  // weight scales the accumulated gradient; r1_value leaves D's gradients untouched.
  std::vector<float> g1(params[0].param->grad.begin(), params[0].param->grad.end());
  D.zero_grad();
  train::r1_accumulate(D, x, mask, gt, gm, 16.f, 1e-2f);
  train::r1_value(D, x, mask, gt, gm);
  for (size_t i = 0; i < g1.size(); i += 7) EXPECT_NEAR(params[0].param->grad[i], 16.f * g1[i], 1e-3f * std::abs(16.f * g1[i]) + 1e-6f);
}

TEST_F(Trainers, BadInputsFailBeforeLongWork) {
  model::PermModel m = tiny_model();
  train::TrainerOptions o = options(0);
  EXPECT_THROW(train::train_superres(m, *pool_, o), std::invalid_argument);
  o.steps = 5;
  // A pool of another resolution than the configuration's texture.
  auto other = train::TrainingPool::from_textures(train::groom_textures(*head_, *codec_, 16, 0, 1));
  try {
    train::train_vae(m, other, o);
    ADD_FAILURE() << "a 16² pool for a 32² model must be refused";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("32"), std::string::npos) << e.what();
  }
  // Textures that are not 64-channel are refused when the pool is made.
  GeometryTexture t = pool_->get(0);
  t.channels = 10;
  t.coeffs.resize(size_t(10) * 32 * 32);
  EXPECT_THROW(train::TrainingPool::from_textures({t}), std::invalid_argument);

  // The pipeline: a codec that does not match (10 coefficients), an unwritable output, zero steps.
  const fs::path dir = temp_dir("bad");
  const std::string small = (dir / "codec10.safetensors").string();
  codec_->truncate(10).save(small);
  train::PipelineOptions p;
  p.config = "tiny";
  p.out_dir = (dir / "out").string();
  p.steps_guide = p.steps_superres = p.steps_vae = 2;
  p.pool = 2;
  p.progress = false;
  auto t0 = std::chrono::steady_clock::now();
  p.codec = small;
  EXPECT_THROW(train::train_all(p), std::invalid_argument);
  p.codec = "";
  p.steps_vae = 0;
  EXPECT_THROW(train::train_all(p), std::invalid_argument);
  p.steps_vae = 2;
  {
    std::ofstream(dir / "a_file") << "x";
  }
  p.out_dir = (dir / "a_file" / "out").string();
  EXPECT_THROW(train::train_all(p), std::runtime_error);
  p.config = "huge";
  EXPECT_THROW(train::train_all(p), std::invalid_argument);
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count(), 2.0)
      << "bad inputs must fail before any long work";
  EXPECT_FALSE(fs::exists(dir / "out" / "pool"));
}

}  // namespace

// The D-input blur (§8) must be its own adjoint (the trainer carries D's input gradients back through the
// same call), keep a constant image constant away from the border, and fade linearly to 0.
TEST(TrainersBlur, GaussianBlurIsSelfAdjointNormalisedAndFades) {
  nn::Rng rng(3);
  nn::Tensor x({2, 3, 9, 7}), y({2, 3, 9, 7});
  rng.fill_normal(x);
  rng.fill_normal(y);
  nn::Tensor bx = x.clone(), by = y.clone();
  train::gaussian_blur(bx, 1.7f);
  train::gaussian_blur(by, 1.7f);
  double a = 0, b = 0, moved = 0;
  for (int64_t i = 0; i < x.numel(); ++i) {
    a += double(bx[i]) * y[i];
    b += double(x[i]) * by[i];
    moved += std::abs(bx[i] - x[i]);
  }
  EXPECT_NEAR(a, b, 1e-4 * (std::abs(a) + 1));
  EXPECT_GT(moved, 0.1 * x.numel()) << "the blur changed nothing";
  nn::Tensor c = nn::Tensor::full({1, 1, 32, 32}, 2.f);
  train::gaussian_blur(c, 1.f);  // radius 3: texels >= 3 from the border see only ones
  EXPECT_NEAR(c.at({0, 0, 16, 16}), 2.f, 1e-5);
  EXPECT_LT(c.at({0, 0, 0, 0}), 2.f) << "zero padding darkens the corner";
  train::GanOptions g;  // §8: 10 -> 0 over 25 kimg, scaled to the guide resolution
  EXPECT_FLOAT_EQ(train::d_blur_sigma(g, 0.0, 32), 10.f);
  EXPECT_FLOAT_EQ(train::d_blur_sigma(g, 12.5, 32), 5.f);
  EXPECT_FLOAT_EQ(train::d_blur_sigma(g, 12.5, 8), 1.25f);
  EXPECT_EQ(train::d_blur_sigma(g, 25.0, 32), 0.f);
  g.blur_sigma = 0;
  EXPECT_EQ(train::d_blur_sigma(g, 0.0, 32), 0.f);
}

// G's head-penetration term: a sphere as the head (exact SDF on a grid), guide strands from the shipped
// codec rooted on it. The term must be > 0 only for masked-in strands that dip inside, its gradient must
// match finite differences, and descending it must pull the strands out.
TEST(TrainersPenetration, GuidePenetrationGradientAndDescent) {
  const StrandCodec codec = StrandCodec::load(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors");
  const float R = 0.09f;
  SdfGrid sdf;
  sdf.cell = 0.005f;
  sdf.nx = sdf.ny = sdf.nz = 121;  // [-0.3, 0.3]^3
  for (float& o : sdf.origin) o = -0.3f;
  sdf.values.resize(size_t(sdf.nx) * sdf.ny * sdf.nz);
  for (int k = 0; k < sdf.nz; ++k)
    for (int j = 0; j < sdf.ny; ++j)
      for (int i = 0; i < sdf.nx; ++i) {
        const float x = -0.3f + 0.005f * i, y = -0.3f + 0.005f * j, z = -0.3f + 0.005f * k;
        sdf.values[(size_t(k) * sdf.ny + j) * sdf.nx + i] = std::sqrt(x * x + y * y + z * z) - R;
      }
  const int g = 4, n = g * g;
  std::vector<float> roots(3 * n);
  for (int i = 0; i < n; ++i) {  // on the upper half of the sphere, all around
    const double a = 2 * M_PI * i / n, e = 0.2 + 1.2 * (i % 4) / 3.0;
    roots[3 * i] = float(R * std::cos(e) * std::cos(a));
    roots[3 * i + 1] = float(R * std::cos(e) * std::sin(a));
    roots[3 * i + 2] = float(R * std::sin(e));
  }
  nn::Tensor tex({2, 10, g, g}), mask = nn::Tensor::full({2, 1, g, g}, 1.f);
  nn::Rng rng(7);
  rng.fill_normal(tex);
  for (int64_t i = 0; i < tex.numel(); ++i) tex[i] *= 0.05f;
  for (int i = 0; i < n; ++i) mask[n + i] = 0.f;  // item 1 is bald: no term, no gradient
  const float w = 10.f, margin = 0.002f;
  auto loss = [&](const nn::Tensor& t) {
    nn::Tensor gr = nn::Tensor::zeros(t.shape());
    return train::guide_penetration(t, mask, codec, roots, sdf, w, margin, gr);
  };
  nn::Tensor grad = nn::Tensor::zeros(tex.shape());
  const double L = train::guide_penetration(tex, mask, codec, roots, sdf, w, margin, grad);
  ASSERT_GT(L, 0) << "no strand of the test dips into the sphere";
  double gnorm = 0;
  for (int64_t i = 0; i < tex.numel(); ++i) {
    if (i >= 10 * n) {
      EXPECT_EQ(grad[i], 0.f) << "a bald texel got a gradient";
    }
    gnorm += double(grad[i]) * grad[i];
  }
  ASSERT_GT(gnorm, 0);
  // Directional finite difference along the gradient (trilinear SDF: piecewise smooth, so a small step).
  const double h = 1e-4 / std::sqrt(gnorm);
  nn::Tensor tp = tex.clone(), tm = tex.clone();
  for (int64_t i = 0; i < tex.numel(); ++i) tp[i] += float(h * grad[i]), tm[i] -= float(h * grad[i]);
  const double fd = (loss(tp) - loss(tm)) / (2 * h), an = gnorm;
  EXPECT_NEAR(fd, an, 0.05 * an);
  // Gradient descent on the coefficients pulls the strands out.
  nn::Tensor t = tex.clone();
  for (int it = 0; it < 200; ++it) {
    nn::Tensor gr = nn::Tensor::zeros(t.shape());
    train::guide_penetration(t, mask, codec, roots, sdf, w, margin, gr);
    for (int64_t i = 0; i < t.numel(); ++i) t[i] -= 1e-3f * gr[i];
  }
  EXPECT_LT(loss(t), 0.1 * L);
  // Bad shapes are refused.
  nn::Tensor wrong({2, 9, g, g});
  EXPECT_THROW(train::guide_penetration(wrong, mask, codec, roots, sdf, w, margin, grad), std::invalid_argument);
  std::vector<float> few(3);
  EXPECT_THROW(train::guide_penetration(tex, mask, codec, few, sdf, w, margin, grad), std::invalid_argument);
}

// The loss-log summary: wall time summed over resumed runs, means over the tail, empty fields (a column
// added later) skipped, malformed logs refused.
TEST(TrainersLossLog, SummarySumsResumedRunsAndAveragesTheTail) {
  const fs::path p = fs::temp_directory_path() / ("perm_losslog_" + std::to_string(::getpid()) + ".csv");
  {
    std::ofstream f(p);
    f << "step,loss,pen,seconds\n1,4,,1.0\n2,3,,2.0\n3,2,0.5,0.5\n4,1,1.5,1.5\n";
  }
  const train::LossLogSummary s = train::summarise_loss_log(p.string(), 2);
  EXPECT_EQ(s.last_step, 4u);
  EXPECT_EQ(s.rows, 4u);
  EXPECT_DOUBLE_EQ(s.seconds, 2.0 + 1.5);
  EXPECT_DOUBLE_EQ(s.final_mean.at("loss"), 1.5);
  EXPECT_DOUBLE_EQ(s.final_mean.at("pen"), 1.0);
  {
    std::ofstream f(p);
    f << "step,loss,seconds\n1,4\n";
  }
  EXPECT_THROW(train::summarise_loss_log(p.string()), std::runtime_error);
  {
    std::ofstream f(p);
    f << "hello\n";
  }
  EXPECT_THROW(train::summarise_loss_log(p.string()), std::runtime_error);
  fs::remove(p);
  EXPECT_THROW(train::summarise_loss_log(p.string()), std::runtime_error);
}

// A texture whose guides are G's output for theta ([1, theta_ws, w_dim]), nearest-upsampled to R so that
// make_batch's downsampling gives them back; residual channels 0.
static GeometryTexture guide_texture_of(model::PermModel& m, const nn::Tensor& theta) {
  const model::PermConfig& cfg = m.config();
  const int g = cfg.guide_resolution(), R = cfg.texture_resolution();
  const model::TextureOutput out = model::PermNetworks::guide(m).synthesize(theta);
  GeometryTexture t;
  t.channels = kMaxCoeffs, t.height = t.width = R;
  t.coeffs.assign(size_t(kMaxCoeffs) * R * R, 0.f);
  t.mask.assign(size_t(R) * R, 0);
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < R; ++c) {
      const int64_t src = int64_t(r * g / R) * g + c * g / R;
      for (int k = 0; k < kGuideCoeffs; ++k) t.coeffs[(size_t(k) * R + r) * R + c] = out.image[k * g * g + src];
      t.mask[size_t(r) * R + c] = out.mask[src] > 0.5f;
    }
  return t;
}

// Textures whose guides are G's own output for θ_i (nearest-upsampled to R, so make_batch's downsampling gives
// them back; residual channels 0): inverting them must recover those guides, and leave G as it was.
TEST_F(Trainers, ThetaPriorInversionsReproduceGsOwnGuides) {
  model::PermModel m = tiny_model();
  const model::PermConfig& cfg = m.config();
  const int nws = cfg.theta_ws(), wd = cfg.guide.w_dim;
  std::vector<GeometryTexture> tex;
  for (uint64_t seed = 0; seed < 4; ++seed) tex.push_back(guide_texture_of(m, m.sample_theta(100 + seed).reshape({1, nws, wd})));
  const train::TrainingPool pool = train::TrainingPool::from_textures(tex);
  std::vector<std::vector<float>> before;
  for (const auto& p : model::PermNetworks::guide(m).parameters()) before.emplace_back(p.param->value.data(), p.param->value.data() + p.param->value.numel());

  train::ThetaPriorOptions o;
  o.styles = 4, o.batch = 2, o.steps = 150;
  const train::ThetaPriorFit fit = train::fit_theta_prior(m, pool, o);
  EXPECT_EQ(fit.styles, 4u);
  EXPECT_GT(fit.guide_error_start, 0);
  EXPECT_LT(fit.guide_error, 0.3 * fit.guide_error_start) << fit.guide_error_start << " -> " << fit.guide_error;
  size_t i = 0;
  for (const auto& p : model::PermNetworks::guide(m).parameters())
    EXPECT_EQ(0, std::memcmp(before[i++].data(), p.param->value.data(), 4 * size_t(p.param->value.numel())))
        << p.name << " changed";
  // W+: one mean per layer, at most styles - 1 axes, λ decreasing and summing to the total.
  ASSERT_EQ(fit.mean.size(), size_t(nws) * wd);
  ASSERT_GE(fit.variances.size(), 1u);
  ASSERT_LE(fit.variances.size(), 3u);
  ASSERT_EQ(fit.axes.size(), fit.variances.size() * fit.mean.size());
  double total = 0;
  for (size_t a = 0; a < fit.variances.size(); ++a) {
    if (a) {
      EXPECT_LE(fit.variances[a], fit.variances[a - 1]);
    }
    double norm2 = 0;
    for (size_t j = 0; j < fit.mean.size(); ++j) norm2 += double(fit.axes[a * fit.mean.size() + j]) * fit.axes[a * fit.mean.size() + j];
    EXPECT_NEAR(norm2, fit.variances[a], 1e-3 * fit.variances[a]);
    total += fit.variances[a];
  }
  EXPECT_NEAR(total, fit.total_variance, 1e-9 * total);
  // The inversions are kept (a kernel prior's centres), and their mean is the Gaussian's.
  ASSERT_EQ(fit.inversions.size(), 4 * fit.mean.size());
  for (size_t j = 0; j < fit.mean.size(); j += 97) {
    double sum = 0;
    for (size_t r = 0; r < 4; ++r) sum += fit.inversions[r * fit.mean.size() + j];
    EXPECT_NEAR(sum / 4, fit.mean[j], 1e-4 * (1 + std::abs(fit.mean[j])));
  }

  // W: one w per style, so the prior lives in W and its samples repeat one w over the layers.
  o.space = train::ThetaPriorSpace::W;
  const train::ThetaPriorFit w = train::fit_theta_prior(m, pool, o);
  ASSERT_EQ(w.mean.size(), size_t(wd));
  EXPECT_LT(w.guide_error, w.guide_error_start);
  m.priors().set_theta_prior(w.mean, w.axes);
  EXPECT_FALSE(m.priors().theta_prior_in_wplus());
  const nn::Tensor s = m.sample_theta(7);
  for (int l = 1; l < nws; ++l)
    for (int j = 0; j < wd; ++j) ASSERT_EQ(s[l * wd + j], s[j]);

  // Z: z through the mapping, so every sample is a mapping output (truncated as published).
  o.space = train::ThetaPriorSpace::Z;
  const train::ThetaPriorFit z = train::fit_theta_prior(m, pool, o);
  ASSERT_TRUE(z.in_z);
  ASSERT_EQ(z.mean.size(), size_t(cfg.guide.z_dim));
  EXPECT_LT(z.guide_error, z.guide_error_start);
  m.priors().set_theta_prior(z.mean, z.axes, true);
  EXPECT_TRUE(m.priors().theta_prior_in_z());
  EXPECT_FALSE(m.priors().theta_prior_in_wplus());
  // A kernel prior (refit with a bandwidth): the inverted styles are its centres.
  o.space = train::ThetaPriorSpace::W, o.steps = 20, o.kernel_bandwidth = 0.3f;
  const auto summary = nlohmann::json::parse(train::refit_theta_prior(m, pool, o));
  EXPECT_FLOAT_EQ(summary["kernel_bandwidth"].get<float>(), 0.3f);
  EXPECT_FALSE(m.priors().theta_prior_in_z());
  EXPECT_EQ(m.priors().theta_prior_kernels(), 4);
  EXPECT_FLOAT_EQ(m.priors().theta_prior_bandwidth(), 0.3f);
  // Bad options fail before any work.
  train::ThetaPriorOptions bad;
  bad.kernel_bandwidth = -1;
  EXPECT_THROW(train::fit_theta_prior(m, pool, bad), std::invalid_argument);
  bad = {}, bad.styles = 1;
  EXPECT_THROW(train::fit_theta_prior(m, pool, bad), std::invalid_argument);
  bad = {}, bad.steps = 0;
  EXPECT_THROW(train::fit_theta_prior(m, pool, bad), std::invalid_argument);
  bad = {}, bad.lr = -1;
  EXPECT_THROW(train::fit_theta_prior(m, pool, bad), std::invalid_argument);
}

// β centres: styles whose guides are G's own output at θ_k (and whose residuals are groom styles'); a W+ kernel
// θ prior whose centres are those θ_k in another order. Each centre must find its own style (loss ~0), and its β
// must be the encoder's β of that style's residual.
TEST_F(Trainers, BetaCentresAreTheBetaOfTheStyleEachThetaCentreReproduces) {
  model::PermModel m = tiny_model();
  const model::PermConfig& cfg = m.config();
  const int nws = cfg.theta_ws(), wd = cfg.guide.w_dim, bwd = cfg.residual.w_dim, R = cfg.texture_resolution();
  const int K = 4;
  std::vector<nn::Tensor> thetas;
  std::vector<GeometryTexture> tex;
  const train::TextureBatch groom = train::make_batch(*pool_, {0, 1, 2, 3}, cfg.guide_resolution());
  for (int k = 0; k < K; ++k) {
    thetas.push_back(m.sample_theta(200 + uint64_t(k)).reshape({1, nws, wd}));
    GeometryTexture t = guide_texture_of(m, thetas.back());
    for (int c = 0; c < kResidualCoeffs; ++c)
      for (int i = 0; i < R * R; ++i)
        t.coeffs[size_t(kGuideCoeffs + c) * R * R + size_t(i)] = groom.residual[(int64_t(k) * kResidualCoeffs + c) * R * R + i];
    tex.push_back(std::move(t));
  }
  const train::TrainingPool pool = train::TrainingPool::from_textures(tex);
  const int order[K] = {2, 0, 3, 1};  // centre j is style order[j]'s θ
  std::vector<float> centres;
  for (int j = 0; j < K; ++j) centres.insert(centres.end(), thetas[size_t(order[j])].data(), thetas[size_t(order[j])].data() + nws * wd);
  std::vector<float> mean(size_t(nws) * wd, 0.f), axes(size_t(nws) * wd, 0.f);
  axes[0] = 1.f;
  EXPECT_THROW(train::fit_beta_centres(m, pool), std::invalid_argument);  // no θ kernel prior yet
  m.priors().set_theta_prior(mean, axes, false, centres, 0.3f);
  ASSERT_TRUE(m.priors().theta_prior_in_wplus());
  EXPECT_THROW(train::fit_beta_centres(m, pool), std::invalid_argument);  // no β prior yet
  train::refit_beta_prior(m, pool, 4, 1);
  EXPECT_THROW(train::fit_beta_centres(m, pool, 0), std::invalid_argument);

  const train::BetaCentresFit fit = train::fit_beta_centres(m, pool);
  EXPECT_EQ(fit.candidates, size_t(K));
  EXPECT_EQ(fit.distinct_styles, size_t(K));
  ASSERT_EQ(fit.centres.size(), size_t(K) * bwd);
  const train::TextureBatch b = train::make_batch(pool, {0, 1, 2, 3}, cfg.guide_resolution());
  for (int j = 0; j < K; ++j) {
    EXPECT_EQ(fit.styles[size_t(j)], size_t(order[j])) << "centre " << j;
    nn::Tensor res({1, kResidualCoeffs, R, R}), mask({1, 1, R, R});
    std::copy_n(b.residual.data() + int64_t(order[j]) * kResidualCoeffs * R * R, kResidualCoeffs * R * R, res.data());
    std::copy_n(b.mask.data() + int64_t(order[j]) * R * R, R * R, mask.data());
    const nn::Tensor beta = m.encode_beta(res, mask);
    for (int i = 0; i < bwd; ++i)
      ASSERT_NEAR(fit.centres[size_t(j) * bwd + size_t(i)], beta.at({0, i}), 1e-5 * (1 + std::abs(beta.at({0, i}))))
          << "centre " << j << " dim " << i;
  }
  // Searching only part of the pool: every centre takes a style from that part.
  const train::BetaCentresFit half = train::fit_beta_centres(m, pool, 2);
  EXPECT_EQ(half.candidates, 2u);
  for (size_t st : half.styles) EXPECT_TRUE(st == 0 || st == 2) << st;
  // Centres whose own style is not searched match worse (centre 2 is style 3's θ, centre 3 style 1's).
  for (int j : {2, 3}) EXPECT_GT(half.match_loss[size_t(j)], fit.match_loss[size_t(j)] + 0.05) << "centre " << j;
  for (int j : {0, 1}) EXPECT_EQ(half.match_loss[size_t(j)], fit.match_loss[size_t(j)]) << "centre " << j;
  // refit sets them on the model and summarises the fit; the draws then sit near them.
  const auto summary = nlohmann::json::parse(train::refit_beta_centres(m, pool, 1024, 0.f));
  EXPECT_EQ(summary["distinct_styles"].get<size_t>(), size_t(K));
  EXPECT_DOUBLE_EQ(summary["match_loss_max"].get<double>(), *std::max_element(fit.match_loss.begin(), fit.match_loss.end()));
  ASSERT_TRUE(m.priors().has_beta_centres());
  const nn::Tensor theta = thetas[0].reshape({nws, wd});
  const nn::Tensor beta0 = m.sample_beta(3, theta);  // θ of style 0 = centre 1; h_β 0: its β exactly
  for (int i = 0; i < bwd; ++i) ASSERT_EQ(beta0.at({0, i}), fit.centres[size_t(1) * bwd + size_t(i)]);
  EXPECT_THROW(train::refit_beta_centres(m, pool, 1024, -1.f), std::invalid_argument);
}

// Multi-start inversions: styles that are G's outputs for two of the shared candidate draws must start at
// those draws (their guides exactly, not w_avg's), and the chosen start's loss is never above the default's.
TEST_F(Trainers, ThetaPriorInversionsStartAtTheBestCandidate) {
  model::PermModel m = tiny_model();
  const int nws = m.config().theta_ws(), wd = m.config().guide.w_dim;
  const train::ThetaStartCandidates cand = train::theta_start_candidates(m, 8);
  ASSERT_EQ(cand.z.shape(), (nn::Shape{8, m.config().guide.z_dim}));
  ASSERT_EQ(cand.ws.shape(), (nn::Shape{8, nws, wd}));
  // A fixed seed per index: a longer list starts with the same draws.
  const train::ThetaStartCandidates more = train::theta_start_candidates(m, 12);
  ASSERT_EQ(0, std::memcmp(cand.z.data(), more.z.data(), 4 * size_t(cand.z.numel())));
  std::vector<GeometryTexture> tex;
  for (int c : {2, 5}) {
    nn::Tensor theta({1, nws, wd});
    std::copy(cand.ws.data() + int64_t(c) * nws * wd, cand.ws.data() + int64_t(c + 1) * nws * wd, theta.data());
    tex.push_back(guide_texture_of(m, theta));
  }
  const train::TrainingPool pool = train::TrainingPool::from_textures(tex);
  train::ThetaPriorOptions o;
  o.styles = 2, o.batch = 2, o.steps = 1, o.space = train::ThetaPriorSpace::W;
  const train::ThetaPriorFit one = train::fit_theta_prior(m, pool, o);
  EXPECT_EQ(one.other_starts, 0u);
  EXPECT_GT(one.guide_error_start, 0);
  o.starts = 8;
  const train::ThetaPriorFit best = train::fit_theta_prior(m, pool, o);
  EXPECT_EQ(best.other_starts, 2u);
  EXPECT_LT(best.start_loss, 0.5 * best.start_loss_default);
  EXPECT_LT(best.guide_error_start, 1e-3 * one.guide_error_start) << one.guide_error_start << " vs " << best.guide_error_start;
  // In W+ the same, and in Z the candidates are the draws' z (Z starts at a per-style draw otherwise).
  o.space = train::ThetaPriorSpace::WPlus;
  EXPECT_LT(train::fit_theta_prior(m, pool, o).guide_error_start, 1e-3 * one.guide_error_start);
  o.space = train::ThetaPriorSpace::Z;
  const train::ThetaPriorFit z = train::fit_theta_prior(m, pool, o);
  EXPECT_EQ(z.other_starts, 2u);
  EXPECT_LT(z.guide_error_start, 1e-3 * one.guide_error_start);
  // Fewer candidates than the matching draw's index: never worse than the default start.
  o.space = train::ThetaPriorSpace::W, o.starts = 2;
  const train::ThetaPriorFit few = train::fit_theta_prior(m, pool, o);
  EXPECT_LE(few.start_loss, few.start_loss_default);
  o.starts = 0;
  EXPECT_THROW(train::fit_theta_prior(m, pool, o), std::invalid_argument);
  o.starts = train::kMaxThetaStarts + 1;
  EXPECT_THROW(train::fit_theta_prior(m, pool, o), std::invalid_argument);
  EXPECT_THROW(train::theta_start_candidates(m, -1), std::invalid_argument);
}
