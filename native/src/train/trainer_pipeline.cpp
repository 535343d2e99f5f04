// `perm train all`: codec -> groom pool -> F -> VAE -> G -> the model file, every stage resumable.
#include <cmath>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <stdexcept>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "perm/file.h"
#include "perm/assets.h"
#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/scalp.h"
#include "perm/train/codec_train.h"
#include "trainer_detail.h"

namespace perm::train {

namespace fs = std::filesystem;

PipelineResult train_all(const PipelineOptions& o) {
  // ---- every check before any long work ----
  model::PermConfig cfg = model::config_by_name(o.config);
  if (o.steps_guide < 1 || o.steps_superres < 1 || o.steps_vae < 1)
    throw std::invalid_argument("train all: --steps-guide, --steps-superres and --steps-vae must be >= 1");
  if (o.pool < 1) throw std::invalid_argument("train all: --pool must be >= 1");
  if (o.batch < 1 || (o.batch > 4 && o.batch % 4 != 0))
    throw std::invalid_argument("train all: --batch must be 1..4 or a multiple of 4");
  if (o.threads < 0) throw std::invalid_argument("train all: --threads must be >= 0");
  detail::require_weight("train all: --vae-l1-weight", o.vae_coeff_l1_weight);
  detail::require_weight("train all: --vae-spectral-weight", o.vae_spectral_weight);
  detail::require_weight("train all: --vae-curvature-weight", o.vae_curvature_weight);
  if (o.beta_prior_components < 1 || o.beta_prior_components > model::kMaxBetaPriorMixture)
    throw std::invalid_argument("train all: --beta-prior-components must be in [1, " +
                                std::to_string(model::kMaxBetaPriorMixture) + "]");
  if (o.out_dir.empty()) throw std::invalid_argument("train all: --out is required");
  try {
    validate_theta_sampling(o.theta_sampling);
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument(std::string("train all: ") + e.what());
  }
  const std::string head_dir = o.head_dir.empty() ? perm::default_head_dir() : o.head_dir;
  std::string codec_path = o.codec;
  const std::string shipped = perm::default_codec_path();
  if (codec_path.empty() && fs::exists(shipped)) codec_path = shipped;
  StrandCodec codec;
  if (!codec_path.empty()) {
    codec = StrandCodec::load(codec_path);
    check_training_codec(codec, kMaxCoeffs, codec_path);
    if (codec.num_coeffs() != kMaxCoeffs)
      throw std::invalid_argument(codec_path + ": the codec has " + std::to_string(codec.num_coeffs()) +
                                  " coefficients, a Perm model needs " + std::to_string(kMaxCoeffs));
  }
  make_writable_dir(o.out_dir);
#ifdef _OPENMP
  if (o.threads > 0) omp_set_num_threads(o.threads);
#endif
  const Head head = Head::load(head_dir);
  cfg.centroid = {head.centroid()[0], head.centroid()[1], head.centroid()[2]};
  cfg.bounds = head.scalp_bounds();
  cfg.validate("train all: configuration " + o.config);

  const auto t0 = std::chrono::steady_clock::now();
  if (codec.num_coeffs() == 0) {
    if (o.progress) std::fprintf(stderr, "codec: no codec given and none shipped; fitting one on %zu styles\n", o.pool);
    CodecTrainOptions co;
    co.styles = std::min<size_t>(o.pool, 128);
    co.strands_per_style = 1000;
    codec = train_codec(head, co);
    codec.save(o.out_dir + "/codec.safetensors");
    codec_path = o.out_dir + "/codec.safetensors";
  }
  const int R = cfg.texture_resolution();
  if (o.progress) std::fprintf(stderr, "pool: %zu groom styles at %dx%d in %s/pool\n", o.pool, R, R, o.out_dir.c_str());
  auto line = std::make_shared<ProgressLine>(o.pool, "styles");
  TrainingPool pool = groom_pool(o.out_dir + "/pool", head, codec, R, o.pool,
                                 o.progress ? ItemCallback([line](size_t done, size_t, const std::string&) {
                                   line->print(done, {}, double(done));
                                 })
                                            : ItemCallback());
  if (o.progress) std::fprintf(stderr, "\n");

  model::PermModel model(cfg);
  model.init(o.seed, codec);
  init_for_training(model, channel_stats(pool));
  TrainerOptions t;
  t.batch = o.batch;
  t.seed = o.seed;
  t.dir = o.out_dir + "/checkpoints";
  t.checkpoint_every = o.checkpoint_every;
  t.snapshot_every = o.snapshot_every;
  t.progress = o.progress;

  PipelineResult res;
  auto stage = [&](const char* name, uint64_t steps, auto&& fn) {
    if (o.progress) std::fprintf(stderr, "%s: %llu steps\n", name, (unsigned long long)steps);
    t.steps = steps;
    res.results.push_back(fn());
  };
  stage("superres (F)", o.steps_superres, [&] { return train_superres(model, pool, t); });
  stage("vae (E, D)", o.steps_vae, [&] {
    TrainerOptions tv = t;
    tv.curvature_weight = o.vae_curvature_weight;
    tv.spectral_weight = o.vae_spectral_weight;
    tv.coeff_l1_weight = o.vae_coeff_l1_weight;
    return train_vae(model, pool, tv);
  });
  nlohmann::json prior;
  if (o.beta_prior_styles > 0) {
    if (o.progress) std::fprintf(stderr, "beta prior: encoding %zu styles\n", std::min(o.beta_prior_styles, pool.size()));
    prior = nlohmann::json::parse(refit_beta_prior(model, pool, o.beta_prior_styles, o.beta_prior_components));
  }
  stage("guide (G)", o.steps_guide, [&] {
    return train_guide(model, pool, t, o.gan, o.gan.penetration_weight > 0 ? &head : nullptr);
  });
  if (o.progress && o.theta_sampling.prior.styles > 0)
    std::fprintf(stderr, "theta prior: inverting %zu styles\n", std::min(o.theta_sampling.prior.styles, pool.size()));
  const nlohmann::json sampling = nlohmann::json::parse(apply_theta_sampling(model, pool, o.theta_sampling, head));
  nlohmann::json metrics;
  if (o.held_out > 0) {
    // Styles the pool never holds (held_out_seed), at the model's resolution.
    const TrainingPool held = TrainingPool::from_textures(groom_textures(head, codec, R, 0, o.held_out, true));
    res.superres_held_out = eval_superres(model, held);
    res.vae_held_out = eval_vae(model, held);
    metrics["held_out_styles"] = o.held_out;
    metrics["superres_position_error_mm"] = 1e3 * res.superres_held_out.position_error;
    metrics["vae_position_error_mm"] = 1e3 * res.vae_held_out.position_error;
    metrics["superres_geo_loss"] = res.superres_held_out.loss.total();
    metrics["vae_geo_loss"] = res.vae_held_out.loss.total();
  }
  res.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  nlohmann::json tr;
  tr["steps"] = {{"superres", o.steps_superres}, {"vae", o.steps_vae}, {"guide", o.steps_guide}};
  tr["batch"] = o.batch;
  tr["vae_curvature_weight"] = o.vae_curvature_weight;
  tr["vae_spectral_weight"] = o.vae_spectral_weight;
  tr["vae_l1_weight"] = o.vae_coeff_l1_weight;
  if (!prior.is_null()) tr["beta_prior"] = prior;
  if (!sampling["theta_prior"].is_null()) tr["theta_prior"] = sampling["theta_prior"];
  if (!sampling["theta_rejection"].is_null()) tr["theta_rejection"] = sampling["theta_rejection"];
  tr["pool_styles"] = o.pool;
  tr["groom_engine"] = groom::kEngineVersion;  // the pool's (cached textures of another version are rebuilt)
  tr["seed"] = o.seed;
  tr["wall_time_s"] = res.seconds;
  for (const auto& r : res.results) {
    nlohmann::json j;
    j["seconds_per_step_this_run"] = r.seconds_per_step();
    // The whole history from the loss log (a model assembled from finished checkpoints runs 0 steps here).
    const LossLogSummary log = summarise_loss_log(t.dir + "/" + r.trainer + "_losses.csv");
    j["logged_steps"] = log.rows;
    j["training_seconds"] = log.seconds;
    for (const auto& [name, v] : log.final_mean) j["final_" + name] = v;  // mean of the last 100 steps
    tr[r.trainer] = j;
  }
  res.model_path = o.out_dir + "/perm_" + o.config + ".safetensors";
  model.save(res.model_path,
             {{"source", "trained by perm train"},
              {"config_name", o.config},
              {"training", tr.dump()},
              // the codec's file name only: a path of the training machine means nothing on the users'
              {"codec", std::filesystem::path(codec_path).filename().string()},
              {"metrics", metrics.dump()},
              {"licence", "own data: procedural grooms of the Perm Hair groom engine on its generated head; "
                          "no third-party hair data"}});
  return res;
}

}  // namespace perm::train
