// `perm train superres | vae | guide | all`: the network trainers (perm/train/trainers.h). Sub-commands of the
// `train` command that cmd_train.cpp creates (fetched with get_subcommand; created here if absent).
#include <cstdio>
#include <filesystem>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "perm/file.h"
#include "perm/assets.h"
#include "commands.h"
#include "perm/codec.h"
#include "perm/scalp.h"
#include "perm/train/trainers.h"

namespace perm::cli {
namespace {

namespace fs = std::filesystem;

// --theta-*: how random θ of the trained G are drawn (train::ThetaSampling). Parsed by finish_theta_sampling.
struct ThetaArgs {
  std::string space = "w+";
  float share = -1;
};
struct NetOpts {
  std::string config = "compact", init, codec, out_dir, textures, head = perm::default_head_dir();
  size_t pool = 64;
  int threads = 0;
  size_t beta_prior_styles = 1024;  // vae: refit the β prior after training (0: none)
  int beta_prior_components = 1;
  train::ThetaSampling theta;  // guide: the θ prior fitted after training and the rejection rule
  ThetaArgs theta_args;
  train::TrainerOptions t;
  train::GanOptions gan;
};

void add_common(CLI::App* c, NetOpts& o) {
  c->add_option("--config", o.config, "configuration when starting fresh: compact | tiny | paper")->capture_default_str();
  c->add_option("--init", o.init, "start from this model file instead of random weights");
  c->add_option("--codec", o.codec, "codec for a fresh model (default: assets/models/codec.safetensors)");
  c->add_option("--out", o.out_dir, "output directory: checkpoints, losses CSV, pool, perm_<config>.safetensors")->required();
  c->add_option("--textures", o.textures, "train on the texture files of this folder instead of a groom pool");
  c->add_option("--pool", o.pool, "groom styles in the pool (cached in OUT/pool)")->capture_default_str();
  c->add_option("--steps", o.t.steps, "total steps (a rerun resumes from the newest checkpoint)")->capture_default_str();
  c->add_option("--batch", o.t.batch, "items per step")->capture_default_str();
  c->add_option("--lr", o.t.lr, "Adam learning rate")->capture_default_str();
  c->add_option("--seed", o.t.seed, "seed of the data order and all draws")->capture_default_str();
  c->add_option("--checkpoint-every", o.t.checkpoint_every, "steps between checkpoints")->capture_default_str();
  c->add_option("--snapshot-every", o.t.snapshot_every, "steps between snapshot PNGs (0: none)")->capture_default_str();
  c->add_option("--threads", o.threads, "OpenMP threads (0: default)")->capture_default_str();
  c->add_option("--head", o.head, "head directory")->capture_default_str();
}

void add_theta_sampling(CLI::App* c, train::ThetaSampling& s, ThetaArgs& a) {
  c->add_option("--theta-prior-styles", s.prior.styles,
                "pool styles inverted for a theta prior after G (0: none; random theta through the mapping, as "
                "published)")
      ->capture_default_str();
  c->add_option("--theta-prior-space", a.space, "w+ | w | z: where the styles are inverted and the prior lives")
      ->capture_default_str();
  c->add_option("--theta-prior-steps", s.prior.steps, "Adam steps per inversion")->capture_default_str();
  c->add_option("--theta-prior-starts", s.prior.starts,
                "candidate starts per inversion (the default one and starts - 1 mapping draws)")
      ->capture_default_str();
  c->add_option("--theta-prior-penetration-weight", s.prior.penetration_weight,
                "weight of the head penetration term in the inversions (0: off)")
      ->capture_default_str();
  c->add_option("--theta-prior-bandwidth", s.prior.kernel_bandwidth,
                "> 0: a kernel prior (the inversions as centres, the axes times this around each); 0: one Gaussian")
      ->capture_default_str();
  c->add_option("--theta-rejection-share", a.share,
                "redraw random theta while more than this share of hair guides enter the head (< 0: no rule)")
      ->capture_default_str();
  c->add_option("--theta-rejection-max-tries", s.rejection.max_tries, "draws per seed at most")->capture_default_str();
  c->add_option("--theta-rejection-centre-tries", s.rejection.centre_tries,
                "kernel priors: draws around one centre before a new one")
      ->capture_default_str();
  c->add_option("--theta-rejection-shrink", s.rejection.shrink,
                "kernel priors: bandwidth factor per redraw around the same centre")
      ->capture_default_str();
}
void finish_theta_sampling(train::ThetaSampling& s, const ThetaArgs& a) {
  if (a.space != "w+" && a.space != "w" && a.space != "z")
    throw std::invalid_argument("--theta-prior-space must be w+, w or z (got '" + a.space + "')");
  s.prior.space = a.space == "z" ? train::ThetaPriorSpace::Z
                  : a.space == "w" ? train::ThetaPriorSpace::W
                                   : train::ThetaPriorSpace::WPlus;
  s.reject = a.share >= 0;
  if (s.reject) s.rejection.max_share = a.share;
  train::validate_theta_sampling(s);
}

void run_one(const std::string& which, NetOpts& o) {
  if (o.t.steps < 1) throw std::invalid_argument("--steps must be >= 1");
  if (which == "guide") finish_theta_sampling(o.theta, o.theta_args);
  if (o.threads < 0) throw std::invalid_argument("--threads must be >= 0");
  if (o.beta_prior_components < 1 || o.beta_prior_components > model::kMaxBetaPriorMixture)
    throw std::invalid_argument("--beta-prior-components must be in [1, " +
                                std::to_string(model::kMaxBetaPriorMixture) + "]");
#ifdef _OPENMP
  if (o.threads > 0) omp_set_num_threads(o.threads);
#endif
  std::unique_ptr<model::PermModel> m;
  if (!o.init.empty()) {
    m = std::make_unique<model::PermModel>(model::PermModel::load(o.init));
  } else {
    std::string cp = o.codec.empty() ? perm::default_codec_path() : o.codec;
    const StrandCodec codec = StrandCodec::load(cp);
    train::check_training_codec(codec, kMaxCoeffs, cp);
    model::PermConfig cfg = model::config_by_name(o.config);
    m = std::make_unique<model::PermModel>(cfg);
    m->init(o.t.seed, codec);
  }
  make_writable_dir(o.out_dir);
  const int R = m->config().texture_resolution();
  const Head head = Head::load(o.head);
  train::TrainingPool pool = o.textures.empty() ? [&] {
    return train::groom_pool(o.out_dir + "/pool", head, m->codec(), R, o.pool);
  }()
                                                : train::TrainingPool::from_dir(o.textures, R);
  if (o.init.empty()) train::init_for_training(*m, train::channel_stats(pool));
  o.t.dir = o.out_dir + "/checkpoints";
  train::TrainResult r = which == "superres" ? train::train_superres(*m, pool, o.t)
                         : which == "vae"    ? train::train_vae(*m, pool, o.t)
                                             : train::train_guide(*m, pool, o.t, o.gan, &head);
  nlohmann::json prior, theta_prior, theta_rejection;
  if (which == "guide") {
    // G changed, so an --init model's θ prior (inversions through the old G) no longer fits: refitted or removed.
    const nlohmann::json s = nlohmann::json::parse(train::apply_theta_sampling(*m, pool, o.theta, head));
    theta_prior = s["theta_prior"];
    theta_rejection = s["theta_rejection"];
  }
  if (which == "vae") {
    // E changed, so a prior fitted to its old posterior (an --init model's) no longer fits.
    if (o.beta_prior_styles > 0)
      prior = nlohmann::json::parse(train::refit_beta_prior(*m, pool, o.beta_prior_styles, o.beta_prior_components));
    else
      m->priors().set_beta_prior({}, {});
  }
  std::map<std::string, std::string> meta{{"source", "trained by perm train " + which}};
  if (!o.init.empty()) {
    // Fine-tuned from a trained model: keep its training record and add this run to it.
    nlohmann::json tr = nlohmann::json::object();
    const auto it = m->metadata().find("training");
    if (it != m->metadata().end()) {
      tr = nlohmann::json::parse(it->second, nullptr, false);
      if (!tr.is_object()) tr = nlohmann::json::object();
    }
    nlohmann::json run{{"trainer", which},
                       {"init", fs::path(o.init).filename().string()},
                       {"steps", r.last_step},
                       {"lr", o.t.lr},
                       {"seconds_per_step", r.seconds_per_step()}};
    if (which == "vae") {
      run["curvature_weight"] = o.t.curvature_weight;
      run["spectral_weight"] = o.t.spectral_weight;
      run["l1_weight"] = o.t.coeff_l1_weight;
      run["kl_weight"] = o.t.kl_weight;
      tr.erase("beta_prior");
      if (!prior.is_null()) tr["beta_prior"] = prior;
    }
    if (which == "guide") {
      tr.erase("theta_prior");
      tr.erase("theta_rejection");
      if (!theta_prior.is_null()) tr["theta_prior"] = theta_prior;
      if (!theta_rejection.is_null()) tr["theta_rejection"] = theta_rejection;
    }
    tr["finetune"].push_back(run);
    meta["training"] = tr.dump();
    const auto src = m->metadata().find("source");
    meta["source"] = (src != m->metadata().end() ? src->second + "; " : std::string()) + "fine-tuned by perm train " + which;
  } else if (!prior.is_null()) {
    meta["training"] = nlohmann::json{{"beta_prior", prior}}.dump();
  } else if (!theta_prior.is_null() || !theta_rejection.is_null()) {
    nlohmann::json tr = nlohmann::json::object();
    if (!theta_prior.is_null()) tr["theta_prior"] = theta_prior;
    if (!theta_rejection.is_null()) tr["theta_rejection"] = theta_rejection;
    meta["training"] = tr.dump();
  }
  const std::string out = o.out_dir + "/perm_" + m->config().name + ".safetensors";
  m->save(out, meta);
  std::printf("%s: steps %llu..%llu, %.3f s/step; %s\n", which.c_str(), (unsigned long long)r.first_step,
              (unsigned long long)r.last_step, r.seconds_per_step(), out.c_str());
  for (size_t c = 0; c < r.loss_names.size() && !r.losses.empty(); ++c)
    std::printf("  %-8s first %.5g  last %.5g\n", r.loss_names[c].c_str(), r.mean_first(r.loss_names[c], 10),
                r.mean_last(r.loss_names[c], 10));
}

void add_penetration(CLI::App* c, train::GanOptions& gan) {
  c->add_option("--penetration-weight", gan.penetration_weight,
                "weight of G's head-penetration term on its guide strands (0: off)")
      ->capture_default_str();
  c->add_option("--penetration-margin", gan.penetration_margin, "clearance above the head, metres")
      ->capture_default_str();
}

}  // namespace

void register_train_net_commands(CLI::App& app) {
  CLI::App* tr = nullptr;
  try {
    tr = app.get_subcommand("train");
  } catch (const CLI::OptionNotFound&) {
    tr = app.add_subcommand("train", "training");
    tr->require_subcommand(1);
  }
  for (const char* which : {"superres", "vae", "guide"}) {
    auto o = std::make_shared<NetOpts>();
    const std::string w = which;
    CLI::App* c = tr->add_subcommand(
        which, w == "superres" ? "train F, the U-Net upsampler (L1 + L_geo + 0.1 |delta|^2)"
               : w == "vae"    ? "train the residual VAE (10 L1 + L_geo + 1e-4 KL)"
                               : "train G, the guide GAN (non-saturating, lazy R1, EMA)");
    add_common(c, *o);
    if (w == "guide") {
      c->add_option("--blur-sigma", o->gan.blur_sigma, "D-input blur sigma at the start, texels at 32^2 (0: off)")
          ->capture_default_str();
      c->add_option("--blur-kimg", o->gan.blur_kimg, "thousand images over which the D-input blur fades to 0")
          ->capture_default_str();
      c->add_option("--d-lr", o->gan.d_lr, "discriminator learning rate")->capture_default_str();
      c->add_option("--d-warmup-steps", o->gan.d_warmup_steps,
                    "first steps in which only D learns (G kept): a fine-tune of a trained G (--init) with a fresh D")
          ->capture_default_str();
      add_penetration(c, o->gan);
      add_theta_sampling(c, o->theta, o->theta_args);
    }
    if (w != "guide")
      c->add_option("--adam-beta1", o->t.adam_beta1,
                    "Adam beta1 (0 as published; 0.9 averages the steps of small batches)")
          ->capture_default_str();
    if (w == "vae") {
      c->add_option("--curvature-weight", o->t.curvature_weight,
                    "weight of L_geo's curvature term (1 as published; higher asks the decoder for curls "
                    "even before it can place their phase)")
          ->capture_default_str();
      c->add_option("--l1-weight", o->t.coeff_l1_weight,
                    "weight of the L1 on the normalised residual coefficients (10 as published)")
          ->capture_default_str();
      c->add_option("--beta-prior-styles", o->beta_prior_styles,
                    "pool styles the beta prior is refitted on after training (0: none; random beta then ~ N(0, I))")
          ->capture_default_str();
      c->add_option("--beta-prior-components", o->beta_prior_components,
                    "Gaussians in that prior (1: one; K > 1: a mixture over k-means clusters of the encoded styles)")
          ->capture_default_str();
      c->add_option("--kl-weight", o->t.kl_weight,
                    "weight of the KL term (1e-4 as published; higher keeps random beta where the decoder was "
                    "trained)")
          ->capture_default_str();
      c->add_option("--spectral-weight", o->t.spectral_weight,
                    "weight of our phase-free spectral term of L_geo (0 as published; asks for a curl's period "
                    "and amplitude whatever its phase)")
          ->capture_default_str();
    }
    c->callback([o, w] { run_one(w, *o); });
  }
  auto o = std::make_shared<train::PipelineOptions>();
  CLI::App* c = tr->add_subcommand("all", "the whole pipeline: codec -> F -> VAE -> G -> OUT/perm_<config>.safetensors");
  c->add_option("--config", o->config, "compact | tiny | paper")->capture_default_str();
  c->add_option("--out", o->out_dir, "output directory")->required();
  c->add_option("--steps-guide", o->steps_guide, "G steps")->capture_default_str();
  c->add_option("--steps-superres", o->steps_superres, "F steps")->capture_default_str();
  c->add_option("--steps-vae", o->steps_vae, "VAE steps")->capture_default_str();
  c->add_option("--beta-prior-styles", o->beta_prior_styles,
                 "styles the beta prior is fitted on after the VAE (0: none; samples then draw beta ~ N(0, I))")
      ->capture_default_str();
  c->add_option("--beta-prior-components", o->beta_prior_components,
                 "Gaussians in the beta prior (1: one Gaussian; K > 1: a mixture over k-means clusters of the "
                 "encoded styles)")
      ->capture_default_str();
  auto theta_args = std::make_shared<ThetaArgs>();
  add_theta_sampling(c, o->theta_sampling, *theta_args);
  c->add_option("--vae-curvature-weight", o->vae_curvature_weight, "weight of the VAE's L_geo curvature term")
      ->capture_default_str();
  c->add_option("--vae-spectral-weight", o->vae_spectral_weight, "weight of the VAE's spectral term (0: as published)")
      ->capture_default_str();
  c->add_option("--vae-l1-weight", o->vae_coeff_l1_weight, "weight of the VAE's coefficient L1 (10: as published)")
      ->capture_default_str();
  c->add_option("--pool", o->pool, "groom styles in the training pool")->capture_default_str();
  c->add_option("--threads", o->threads, "OpenMP threads (0: default)")->capture_default_str();
  c->add_option("--batch", o->batch, "items per step")->capture_default_str();
  c->add_option("--seed", o->seed, "seed")->capture_default_str();
  c->add_option("--codec", o->codec, "codec (default: assets/models/codec.safetensors, else fitted on the pool's styles)");
  c->add_option("--head", o->head_dir, "head directory (default: assets/head)");
  c->add_option("--checkpoint-every", o->checkpoint_every, "steps between checkpoints")->capture_default_str();
  c->add_option("--snapshot-every", o->snapshot_every, "steps between snapshot PNGs (0: none)")->capture_default_str();
  c->add_option("--held-out", o->held_out, "held-out styles for the final F / VAE errors (0: none)")->capture_default_str();
  add_penetration(c, o->gan);
  c->callback([o, theta_args] {
    finish_theta_sampling(o->theta_sampling, *theta_args);
    const train::PipelineResult r = train::train_all(*o);
    std::printf("model: %s (%.1f s)\n", r.model_path.c_str(), r.seconds);
    if (o->held_out)
      std::printf("held-out (%zu styles): F position error %.3f mm, VAE position error %.3f mm\n", o->held_out,
                  1e3 * r.superres_held_out.position_error, 1e3 * r.vae_held_out.position_error);
    for (const auto& t : r.results)
      std::printf("  %-8s steps %llu..%llu  %.3f s/step  %s %.5g -> %.5g\n", t.trainer.c_str(),
                  (unsigned long long)t.first_step, (unsigned long long)t.last_step, t.seconds_per_step(),
                  t.loss_names[0].c_str(), t.losses.empty() ? 0.0 : t.mean_first(t.loss_names[0], 10),
                  t.losses.empty() ? 0.0 : t.mean_last(t.loss_names[0], 10));
  });
}

}  // namespace perm::cli
