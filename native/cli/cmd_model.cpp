// `perm model info | random` and `perm generate`: inspect model files, make random-weight ones (tests,
// demos), and run M(θ, β, R) from the command line into a hair file (+ a JSON of the parameters).
#include <filesystem>
#include <cstdio>
#include <cmath>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "perm/assets.h"
#include "cli_latents.h"
#include "cli_outputs.h"
#include "cli_roots.h"
#include "commands.h"
#include "perm/codec.h"
#include "perm/fit/fit3d.h"
#include "perm/hair.h"
#include "perm/io.h"
#include "perm/model/perm.h"
#include "perm/nn/module.h"
#include "perm/register.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "perm/train/trainers.h"

namespace perm::cli {
namespace {

using model::PermModel;
namespace fs = std::filesystem;

// Metadata as a model file should ship: the codec named by its file name only (a path of the machine that
// trained the model means nothing on the users'; models written before `perm train` did this carry one).
std::map<std::string, std::string> shipped_metadata(std::map<std::string, std::string> meta) {
  auto it = meta.find("codec");
  if (it != meta.end()) it->second = fs::path(it->second).filename().string();
  return meta;
}

// The model's training record (metadata "training") after G was replaced by checkpoint `checkpoint` (step
// `step`): "guide" describes that checkpoint (and its run's loss log, cut at the step, when the log is beside
// it), steps.guide is its step; the other trainers' records stay.
std::string training_with_guide(const std::map<std::string, std::string>& meta, const std::string& checkpoint,
                                uint64_t step) {
  nlohmann::json tr = nlohmann::json::object();
  if (auto it = meta.find("training"); it != meta.end()) {
    tr = nlohmann::json::parse(it->second, nullptr, false);
    if (!tr.is_object()) tr = nlohmann::json::object();  // unreadable: a new record
  }
  nlohmann::json g = {{"checkpoint", fs::path(checkpoint).filename().string()}, {"step", step},
                      {"set_by", "perm model set-guide"}};
  const fs::path log = fs::path(checkpoint).parent_path() / "guide_losses.csv";
  if (fs::exists(log)) {
    const train::LossLogSummary s = train::summarise_loss_log(log.string(), 100, step);
    g["logged_steps"] = s.rows;
    g["training_seconds"] = s.seconds;
    for (const auto& [name, v] : s.final_mean) g["final_" + name] = v;  // mean of the last 100 steps
  }
  tr["guide"] = g;
  if (!tr["steps"].is_object()) tr["steps"] = nlohmann::json::object();
  tr["steps"]["guide"] = step;
  return tr.dump();
}

void print_info(const std::string& path) {
  PermModel m = PermModel::load(path);
  const auto& c = m.config();
  const auto n = m.parameter_counts();
  std::printf("%s: Perm model, configuration '%s'\n", path.c_str(), c.name.c_str());
  std::printf("  guide G: %d² x %d coeffs, theta W+ %d x %d, channels <= %d, %lld parameters\n", c.guide_resolution(),
              kGuideCoeffs, c.theta_ws(), c.guide.w_dim, c.guide.channel_max, (long long)n[0]);
  std::printf("  upsampler F: %d² -> %d², U-Net base %d, %lld parameters\n", c.guide_resolution(),
              c.texture_resolution(), c.superres.base_channels, (long long)n[1]);
  std::printf("  residual D + encoder E: %d² x %d coeffs, beta W+ %d x %d, %lld parameters\n", c.texture_resolution(),
              kResidualCoeffs, c.beta_ws(), c.residual.w_dim, (long long)n[2]);
  if (m.priors().has_beta_prior() && m.priors().beta_prior_mixture_size() > 1)
    std::printf("  beta prior: a mixture of %d Gaussians, %d principal axes each (random beta are drawn from it)\n",
                m.priors().beta_prior_mixture_size(), m.priors().beta_prior_components());
  else if (m.priors().has_beta_prior())
    std::printf("  beta prior: %d principal axes (random beta are drawn from it)\n", m.priors().beta_prior_components());
  else
    std::printf("  beta prior: none (random beta ~ N(0, I), as published)\n");
  if (m.priors().has_beta_centres())
    std::printf("  beta centres: one beta per theta prior centre, %.2f x the nearest Gaussian around each (random "
                "beta for a haircut are drawn near its centre's)\n", m.priors().beta_centre_bandwidth());
  if (m.priors().has_theta_prior_centres())
    std::printf("  theta prior: %d kernels in %s (inverted styles), %d principal axes x %.2f around each (random theta "
                "are drawn from it)\n", m.priors().theta_prior_kernels(), m.priors().theta_prior_in_z() ? "Z" : m.priors().theta_prior_in_wplus() ? "W+" : "W",
                m.priors().theta_prior_components(), m.priors().theta_prior_bandwidth());
  else if (m.priors().has_theta_prior())
    std::printf("  theta prior: a Gaussian in %s, %d principal axes (random theta are drawn from it)\n",
                m.priors().theta_prior_in_z() ? "Z" : m.priors().theta_prior_in_wplus() ? "W+" : "W", m.priors().theta_prior_components());
  else
    std::printf("  theta prior: none (random theta through the mapping network, as published)\n");
  if (m.priors().has_theta_rejection())
    std::printf("  theta rejection: random theta are redrawn while more than %.1f %% of hair guides are %.1f mm "
                "inside the head (at most %d draws, %d around one kernel centre, its bandwidth x %.2f per redraw)\n",
                100 * m.priors().theta_rejection().max_share, 1000 * m.priors().theta_rejection().margin, m.priors().theta_rejection().max_tries,
                m.priors().theta_rejection().centre_tries, m.priors().theta_rejection().shrink);
  if (m.priors().has_beta_rejection())
    std::printf("  beta rejection: random beta are redrawn for their theta while more than %.1f %% of the hair "
                "strands at the guide roots are %s (at most %d draws)\n", 100 * m.priors().beta_rejection().max_share,
                m.priors().beta_rejection().describe_spoilt().c_str(), m.priors().beta_rejection().max_tries);
  std::printf("  scalp map: centroid (%.5f, %.5f, %.5f) m, bounds u [%.4f, %.4f] v [%.4f, %.4f]\n", c.centroid[0],
              c.centroid[1], c.centroid[2], c.bounds.u_min, c.bounds.u_max, c.bounds.v_min, c.bounds.v_max);
  for (const char* key : {"frame", "units", "source", "licence", "metrics"}) {
    auto it = m.metadata().find(key);
    if (it != m.metadata().end()) std::printf("  %s: %s\n", key, it->second.c_str());
  }
}

struct GenArgs {
  std::string model, out, head_dir, roots_file, params_out, guides_out, template_dir;
  uint64_t seed = 0, theta_seed = 0, beta_seed = 0;
  bool has_theta_seed = false, has_beta_seed = false, shared = false, no_filter = false, bf16 = false;
  float truncation = 1.f, min_length = model::FilterOptions{}.min_length;
  size_t roots = 10000;
};

void generate(const GenArgs& a) {
  check_hair_output("--out", a.out);
  if (!a.guides_out.empty()) check_hair_output("--guides", a.guides_out);
  check_output("--params", a.params_out);
  PermModel m = PermModel::load(a.model);
  if (a.bf16 && !nn::bf16_convolutions_available())
    std::fprintf(stderr, "perm generate: --bf16: this CPU has no AVX512-BF16; D runs in float32\n");
  m.set_residual_bf16(a.bf16);
  // --head: our head, or a user head directory (perm head fit): then the model grows on our head (the template)
  // at the places of the user's roots and the hair is carried onto the user's mesh.
  const bool user_head = UserHead::is_user_head_dir(a.head_dir);
  const Head head = Head::load(user_head ? a.template_dir : a.head_dir);
  std::unique_ptr<UserHead> user;
  if (user_head) user = std::make_unique<UserHead>(UserHead::load(a.head_dir, head));
  m.set_head(head);
  RootSet roots = !a.roots_file.empty() ? read_roots_reporting(a.roots_file, user ? &user->mesh() : &head.mesh())
                  : user                ? user->sample_roots(a.roots, 0)
                                        : head.sample_roots(a.roots, 0);
  if (roots.size() == 0) throw std::invalid_argument("no roots to grow hair from");
  RootSet user_roots;
  if (user) {
    user_roots = roots;
    roots.positions = user->template_roots(user_roots.positions.data(), user_roots.size());
  }
  nn::Tensor theta, beta;
  if (a.shared) {
    if (a.has_theta_seed || a.has_beta_seed) throw std::invalid_argument("--shared-draw uses --seed only");
    std::tie(theta, beta) = m.sample(a.seed, a.truncation, true);
  } else {
    theta = m.sample_theta(a.has_theta_seed ? a.theta_seed : a.seed, a.truncation);
    beta = m.sample_beta(a.has_beta_seed ? a.beta_seed : a.seed);
  }
  model::FilterOptions f;
  f.enabled = !a.no_filter;
  f.min_length = a.min_length;
  const model::PermOutput& o = m.generate(theta, beta, roots.positions.data(), roots.size(), f);
  if (user) {
    Strands hair = o.strands, guides = o.guide_strands;
    std::vector<float> kept_roots;
    for (int32_t i : o.kept)
      kept_roots.insert(kept_roots.end(), user_roots.positions.begin() + 3 * i, user_roots.positions.begin() + 3 * i + 3);
    user->carry_strands(hair.points.data(), hair.num_strands(), kStrandSamples, kept_roots.data());
    user->registration().to_user_frame(guides.points.data(), guides.num_points(), guides.points.data());
    write_hair(a.out, hair);
    if (!a.guides_out.empty()) write_hair(a.guides_out, guides);
    std::printf("on the user head %s (%s)\n", a.head_dir.c_str(), user->registration().describe().c_str());
  } else {
    write_hair(a.out, o.strands);
    if (!a.guides_out.empty()) write_hair(a.guides_out, o.guide_strands);
  }
  std::printf("%s: %zu strands x 100 points (%zu roots: %zu bald, %zu short dropped)\n", a.out.c_str(),
              o.report.kept, o.report.roots, o.report.bald, o.report.short_strands);
  std::printf("stages (ms):");
  for (const auto& [k, v] : o.timings_ms) std::printf(" %s %.1f", k.c_str(), v);
  std::printf("\n");
  if (!a.params_out.empty()) {
    nlohmann::json j;
    j["model"] = a.model;
    j["seed"] = a.seed;
    if (a.has_theta_seed) j["theta_seed"] = a.theta_seed;
    if (a.has_beta_seed) j["beta_seed"] = a.beta_seed;
    j["truncation"] = a.truncation;
    j["shared_draw"] = a.shared;
    write_latents_json(a.params_out, m, theta, beta, j);
  }
}

struct Fit3DArgs {
  std::string target, model, head_dir, params_out, hair_out, from_frame = "blender", template_dir = default_head_dir();
  fit::Fit3DOptions opt;
};

void fit3d(const Fit3DArgs& a) {
  check_output("--params", a.params_out);
  if (!a.hair_out.empty()) check_hair_output("--out", a.hair_out);
  PermModel m = PermModel::load(a.model);
  // --head: our head, or a user head (perm head fit): the groom, made on the user's head, is pulled onto ours,
  // fitted there, and the fitted hair is carried back and judged in the user's frame.
  const bool user_head = UserHead::is_user_head_dir(a.head_dir);
  const Head head = Head::load(user_head ? a.template_dir : a.head_dir);
  std::unique_ptr<UserHead> user;
  if (user_head) user = std::make_unique<UserHead>(UserHead::load(a.head_dir, head));
  m.set_head(head);
  Strands t = read_hair(a.target);
  const Frame src = frame_from_name(a.from_frame);
  if (src != Frame::Blender) convert_frame(t, src, Frame::Blender);
  SanitizeReport rep;
  t = sanitize(t, 0.0f, &rep);
  if (t.num_strands() == 0) throw std::invalid_argument(a.target + ": no usable strands (" + rep.summary() + ")");
  t = resample(t, kStrandSamples);
  const Strands user_target = t;  // the user's frame (== t on our head)
  if (user) user->pull_strands(t.points.data(), t.num_strands(), kStrandSamples);
  std::printf("%s: %zu strands; fitting %d + %d steps\n", a.target.c_str(), t.num_strands(), a.opt.warmup_steps,
              a.opt.steps);
  const fit::Fit3DResult r = fit::fit_3d(m, head, t, a.opt, [](int step, int total, double loss) {
    if (step % 10 == 0 || step == total) std::printf("  step %d/%d  loss %.4f\n", step, total, loss);
    return true;
  });
  if (r.started_at_centre) std::printf("started at the theta prior's nearest centre (peak lr %g)\n",
                                       double(a.opt.centre_learning_rate));
  std::printf("position error %.2f mm -> %.2f mm, curvature error %.4f -> %.4f 1/mm (best step %d, %.1f s)\n",
              1e3 * r.initial_position_error, 1e3 * r.position_error, 1e-3 * r.initial_curvature_error,
              1e-3 * r.curvature_error, r.best_step, r.seconds);
  nlohmann::json j;
  j["model"] = a.model;
  j["target"] = a.target;
  j["position_error_m"] = r.position_error;
  j["curvature_error_per_m"] = r.curvature_error;
  j["best_step"] = r.best_step;
  j["started_at_centre"] = r.started_at_centre;
  j["options"] = {{"warmup_steps", a.opt.warmup_steps}, {"steps", a.opt.steps},
                  {"learning_rate", a.opt.learning_rate}, {"noise", a.opt.noise},
                  {"texture_weight", a.opt.texture_weight}, {"roots_per_step", a.opt.roots_per_step},
                  {"seed", a.opt.seed}, {"init_theta_from_prior", a.opt.init_theta_from_prior},
                  {"centre_learning_rate", a.opt.centre_learning_rate}};
  write_latents_json(a.params_out, m, r.theta, r.beta, j);
  if (!a.hair_out.empty() || user) {
    std::vector<float> roots(3 * t.num_strands());
    for (size_t i = 0; i < t.num_strands(); ++i)
      for (int k = 0; k < 3; ++k) roots[3 * i + k] = t.points[i * kStrandSamples * 3 + k];
    model::FilterOptions off;
    off.enabled = false;
    Strands fitted = m.generate(r.theta, r.beta, roots.data(), t.num_strands(), off).strands;
    if (user) {
      std::vector<float> user_roots(3 * t.num_strands());
      for (size_t i = 0; i < t.num_strands(); ++i)
        for (int k = 0; k < 3; ++k) user_roots[3 * i + k] = user_target.points[i * kStrandSamples * 3 + k];
      user->carry_strands(fitted.points.data(), fitted.num_strands(), kStrandSamples, user_roots.data());
      std::printf("on the user head: position error %.4g, curvature error %.4g (the mesh's units)\n",
                  position_error(fitted, user_target), curvature_error(fitted, user_target));
    }
    if (!a.hair_out.empty()) write_hair(a.hair_out, fitted);
  }
}

// Arguments shared by `perm model fit-beta-prior | fit-theta-prior`.
struct PriorArgs {
  std::string in, out, pool_dir, textures, weights = "same", head = perm::default_head_dir();
  size_t pool = 1024, styles = 1024;
  int components = 1, threads = 0;
  double posterior_noise = 1.0;
  train::ThetaPriorOptions theta;
  std::string space = "w+";
  bool force = false, remove = false;
};

// IN OUT and what every command that rewrites a model file takes.
void add_model_rewrite_options(CLI::App* c, PriorArgs& p) {
  c->add_option("in", p.in, "trained model file")->required()->check(CLI::ExistingFile);
  c->add_option("out", p.out, "new model file")->required();
  c->add_option("--weights", p.weights, "same (as the input) | f16 | f32")->capture_default_str();
  c->add_option("--threads", p.threads, "OpenMP threads (0: default)")->capture_default_str();
  c->add_option("--head", p.head, "head directory")->capture_default_str();
  c->add_flag("--force", p.force, "replace OUT if it exists");
}

void add_prior_options(CLI::App* c, PriorArgs& p, const std::string& styles_help) {
  add_model_rewrite_options(c, p);
  c->add_option("--pool-dir", p.pool_dir, "groom pool cache (as perm train's OUT/pool; built there if missing)");
  c->add_option("--pool", p.pool, "groom styles in that pool")->capture_default_str();
  c->add_option("--textures", p.textures, "fit on the texture files of this folder instead of a groom pool");
  c->add_option("--styles", p.styles, styles_help)->capture_default_str();
}

// The checks every prior command makes before any work; `needs_pool`: exactly one of --pool-dir / --textures.
void check_prior_args(const std::string& cmd, const PriorArgs& p, bool needs_pool = true) {
  if (needs_pool && p.pool_dir.empty() == p.textures.empty())
    throw std::invalid_argument(cmd + ": give exactly one of --pool-dir and --textures");
  if (p.styles < 1) throw std::invalid_argument(cmd + ": --styles must be >= 1");
  if (p.pool < 1) throw std::invalid_argument(cmd + ": --pool must be >= 1");
  if (p.threads < 0) throw std::invalid_argument(cmd + ": --threads must be >= 0");
  std::error_code ec;
  if (fs::exists(p.out) && fs::equivalent(p.in, p.out, ec))
    throw std::invalid_argument(p.out + ": OUT is the input file; write to a new file");
  if (fs::exists(p.out) && !p.force) throw std::invalid_argument(p.out + ": exists (pass --force to replace it)");
  check_output("OUT", p.out);
  if (p.weights != "same" && p.weights != "f16" && p.weights != "f32")
    throw std::invalid_argument("--weights: expected same, f16 or f32, got '" + p.weights + "'");
}

// The model, its training pool and the output dtype of a prior command; save() writes OUT with the prior's
// summary under the model's "training" metadata.
struct PriorJob {
  explicit PriorJob(const PriorArgs& a, bool with_pool = true) : args(a), model(load(a)) {
    dtype = a.weights == "f16" ? DType::F16 : DType::F32;
    if (a.weights == "same") {
      // The dtype our save() records; a file without the entry is read once more to look.
      const auto it = model.metadata().find("weights_dtype");
      if (it != model.metadata().end() && (it->second == "F16" || it->second == "F32")) {
        dtype = it->second == "F16" ? DType::F16 : DType::F32;
      } else {
        for (const auto& [name, t] : read_safetensors(a.in).tensors)
          if (t.dtype == DType::F16) dtype = DType::F16;
      }
    }
    if (!with_pool) return;
    const int R = model.config().texture_resolution();
    pool = a.textures.empty() ? train::groom_pool(a.pool_dir, Head::load(a.head), model.codec(), R, a.pool)
                              : train::TrainingPool::from_dir(a.textures, R);
  }
  // entry = null removes the key.
  void save(const std::string& key, const nlohmann::json& entry) {
    set_entry(key, entry);
    model.save(args.out, model.metadata(), dtype);
  }
  // Removes a training metadata key before save() writes another (a record that no longer holds).
  void drop(const std::string& key) { set_entry(key, nullptr); }
  void set_entry(const std::string& key, const nlohmann::json& entry) {
    auto meta = model.metadata();
    nlohmann::json tr = nlohmann::json::object();
    if (meta.count("training")) {
      tr = nlohmann::json::parse(meta["training"], nullptr, false);
      if (!tr.is_object()) tr = nlohmann::json::object();
    }
    if (entry.is_null()) tr.erase(key);
    else tr[key] = entry;
    meta["training"] = tr.dump();
    model.set_metadata(meta);
  }
  static PermModel load(const PriorArgs& a) {
#ifdef _OPENMP
    if (a.threads > 0) omp_set_num_threads(a.threads);
#endif
    return PermModel::load(a.in);
  }
  const PriorArgs& args;
  PermModel model;
  train::TrainingPool pool;
  DType dtype = DType::F32;
};

}  // namespace

void register_model_commands(CLI::App& app) {
  auto* model = app.add_subcommand("model", "Perm model files: info, random, convert, fit-beta-prior, fit-beta-centres, fit-theta-prior, set-theta-rejection, set-beta-rejection");
  model->require_subcommand(1);
  {
    auto* info = model->add_subcommand("info", "Describe a model file (configuration, sizes, metadata)");
    auto path = std::make_shared<std::string>();
    info->add_option("file", *path, "model file (.safetensors)")->required();
    info->callback([path] { print_info(*path); });
  }
  {
    auto* rnd = model->add_subcommand("random", "Write a model with random weights (tests and demos)");
    struct R {
      std::string config = "compact", codec, out;
      uint64_t seed = 0;
    };
    auto r = std::make_shared<R>();
    rnd->add_option("--config", r->config, "paper | compact | tiny")->capture_default_str();
    rnd->add_option("--codec", r->codec, "64-coefficient codec file (perm codec fit)")->required();
    rnd->add_option("--seed", r->seed, "initialisation seed")->capture_default_str();
    rnd->add_option("--out", r->out, "output model file")->required();
    rnd->callback([r] {
      PermModel m(model::config_by_name(r->config));
      m.init(r->seed, StrandCodec::load(r->codec));
      m.save(r->out, {{"source", "random weights (perm model random, seed " + std::to_string(r->seed) + ")"},
                      {"licence", "generated data, no restrictions"}});
      std::printf("%s: random '%s' model written\n", r->out.c_str(), r->config.c_str());
    });
  }
  {
    auto* fp = model->add_subcommand("fit-beta-prior",
                                     "Refit a trained model's beta prior on training styles (nothing else changes)");
    auto p = std::make_shared<PriorArgs>();
    add_prior_options(fp, *p, "styles encoded (evenly spaced over the pool)");
    fp->add_option("--components", p->components,
                   "Gaussians (1: one; K > 1: a mixture over k-means clusters of the encoded styles)")
        ->capture_default_str();
    fp->add_option("--posterior-noise", p->posterior_noise,
                   "share of the encoder's own sigma^2 added to each Gaussian (1: the aggregate posterior; 0: the "
                   "spread of the encoded mu alone)")
        ->capture_default_str();
    fp->callback([p] {
      // Every check before the encoding.
      check_prior_args("fit-beta-prior", *p);
      if (p->components < 1 || p->components > model::kMaxBetaPriorMixture)
        throw std::invalid_argument("fit-beta-prior: --components must be in [1, " +
                                    std::to_string(model::kMaxBetaPriorMixture) + "]");
      if (!(p->posterior_noise >= 0 && p->posterior_noise <= 1))
        throw std::invalid_argument("fit-beta-prior: --posterior-noise must be in [0, 1]");
      PriorJob job(*p);
      const nlohmann::json prior = nlohmann::json::parse(
          train::refit_beta_prior(job.model, job.pool, p->styles, p->components, p->posterior_noise));
      job.save("beta_prior", prior);
      std::printf("%s: beta prior refitted on %zu styles, %d Gaussian(s)\n", p->out.c_str(),
                  prior["styles"].get<size_t>(), job.model.priors().beta_prior_mixture_size());
    });
  }
  {
    auto* fc = model->add_subcommand("fit-beta-centres",
                                     "Pair every centre of a kernel theta prior with the beta of the training style "
                                     "whose haircut it reproduces, so that random beta suit the random haircut "
                                     "(nothing else changes)");
    auto p = std::make_shared<PriorArgs>();
    auto bandwidth = std::make_shared<float>(0.5f);
    add_prior_options(fc, *p, "styles searched for each centre's haircut (evenly spaced over the pool)");
    fc->add_option("--bandwidth", *bandwidth,
                   "spread of the draws around each centre's beta, times the beta prior's Gaussian nearest it "
                   "(0: the centre's own beta)")
        ->capture_default_str();
    fc->add_flag("--remove", p->remove, "remove the model's beta centres instead (beta drawn from the beta prior alone)");
    fc->callback([p, bandwidth] {
      check_prior_args("fit-beta-centres", *p, !p->remove);
      if (!(*bandwidth >= 0 && std::isfinite(*bandwidth)))
        throw std::invalid_argument("fit-beta-centres: --bandwidth must be a finite number >= 0");
      PriorJob job(*p, false);
      const model::LatentPriors& pr = job.model.priors();
      if (p->remove) {
        job.model.priors().set_beta_centres({}, 0.f);
        job.save("beta_centres", nullptr);
        std::printf("%s: beta centres removed\n", p->out.c_str());
        return;
      }
      // The model's checks before the pool is built.
      if (!pr.has_theta_prior_centres() || pr.theta_prior_in_z())
        throw std::invalid_argument(p->in + ": fit-beta-centres needs a kernel theta prior in W or W+ (perm model "
                                    "fit-theta-prior --bandwidth)");
      if (!pr.has_beta_prior())
        throw std::invalid_argument(p->in + ": fit-beta-centres needs a beta prior (perm model fit-beta-prior)");
      const int R = job.model.config().texture_resolution();
      job.pool = p->textures.empty() ? train::groom_pool(p->pool_dir, Head::load(p->head), job.model.codec(), R, p->pool)
                                     : train::TrainingPool::from_dir(p->textures, R);
      const nlohmann::json entry =
          nlohmann::json::parse(train::refit_beta_centres(job.model, job.pool, p->styles, *bandwidth));
      job.save("beta_centres", entry);
      std::printf("%s: %d beta centres from %zu distinct styles of %zu searched, bandwidth %.2f; inversion loss of "
                  "the matches: median %.3f, worst %.3f\n", p->out.c_str(), pr.theta_prior_kernels(),
                  entry["distinct_styles"].get<size_t>(), entry["candidates"].get<size_t>(), *bandwidth,
                  entry["match_loss_median"].get<double>(), entry["match_loss_max"].get<double>());
    });
  }
  {
    auto* ft = model->add_subcommand("fit-theta-prior",
                                     "Fit a trained model's theta prior: invert training styles' guides into theta "
                                     "and fit a Gaussian to them (nothing else changes)");
    auto p = std::make_shared<PriorArgs>();
    p->styles = 256;
    add_prior_options(ft, *p, "styles inverted (evenly spaced over the pool)");
    ft->add_option("--steps", p->theta.steps, "Adam steps per inversion")->capture_default_str();
    ft->add_option("--lr", p->theta.lr, "Adam learning rate of the inversions")->capture_default_str();
    ft->add_option("--batch", p->theta.batch, "styles inverted at once")->capture_default_str();
    ft->add_option("--starts", p->theta.starts,
                   "candidate starts per inversion: the default one and starts - 1 mapping draws; each style "
                   "starts at the one whose guides match it best")
        ->capture_default_str();
    ft->add_option("--mask-weight", p->theta.mask_weight, "weight of the mask's L1 beside the coefficients'")
        ->capture_default_str();
    ft->add_option("--space", p->space,
                   "where the styles are inverted and the Gaussian lives: w+ (every layer's w), w (one w for all "
                   "layers) or z (through the mapping network; samples stay mapping outputs)")
        ->capture_default_str();
    ft->add_option("--penetration-weight", p->theta.penetration_weight,
                   "weight of G's head penetration term in the inversions (0: off)")
        ->capture_default_str();
    ft->add_option("--penetration-margin", p->theta.penetration_margin, "clearance above the head, metres")
        ->capture_default_str();
    ft->add_option("--bandwidth", p->theta.kernel_bandwidth,
                   "> 0: a kernel prior, the inverted styles as centres with the Gaussian's axes times this around "
                   "each; 0: one Gaussian")
        ->capture_default_str();
    ft->add_flag("--remove", p->remove, "remove the model's theta prior instead (theta through the mapping again)");
    ft->callback([p] {
      check_prior_args("fit-theta-prior", *p, !p->remove);
      if (p->styles < 2) throw std::invalid_argument("fit-theta-prior: --styles must be >= 2");
      if (p->theta.steps < 1) throw std::invalid_argument("fit-theta-prior: --steps must be >= 1");
      if (p->theta.batch < 1) throw std::invalid_argument("fit-theta-prior: --batch must be >= 1");
      if (p->theta.starts < 1 || p->theta.starts > train::kMaxThetaStarts)
        throw std::invalid_argument("fit-theta-prior: --starts must be in [1, " + std::to_string(train::kMaxThetaStarts) + "]");
      if (!(p->theta.lr > 0 && std::isfinite(p->theta.lr)))
        throw std::invalid_argument("fit-theta-prior: --lr must be a finite number > 0");
      if (!(p->theta.mask_weight >= 0 && std::isfinite(p->theta.mask_weight)))
        throw std::invalid_argument("fit-theta-prior: --mask-weight must be a finite number >= 0");
      if (!(p->theta.penetration_weight >= 0 && std::isfinite(p->theta.penetration_weight)))
        throw std::invalid_argument("fit-theta-prior: --penetration-weight must be a finite number >= 0");
      if (!(p->theta.penetration_margin >= 0 && std::isfinite(p->theta.penetration_margin)))
        throw std::invalid_argument("fit-theta-prior: --penetration-margin must be a finite number >= 0");
      if (!(p->theta.kernel_bandwidth >= 0 && std::isfinite(p->theta.kernel_bandwidth)))
        throw std::invalid_argument("fit-theta-prior: --bandwidth must be a finite number >= 0");
      if (p->space != "w+" && p->space != "w" && p->space != "z")
        throw std::invalid_argument("fit-theta-prior: --space must be w+, w or z (got '" + p->space + "')");
      p->theta.space = p->space == "z" ? train::ThetaPriorSpace::Z
                       : p->space == "w" ? train::ThetaPriorSpace::W
                                         : train::ThetaPriorSpace::WPlus;
      p->theta.styles = p->styles;
      PriorJob job(*p, !p->remove);
      if (p->remove) {
        job.model.priors().set_theta_prior({}, {});
        job.save("theta_prior", nullptr);
        std::printf("%s: theta prior removed\n", p->out.c_str());
        return;
      }
      const Head head = Head::load(p->head);
      const bool had_centres = job.model.priors().has_beta_centres();
      const nlohmann::json prior =
          nlohmann::json::parse(train::refit_theta_prior(job.model, job.pool, p->theta, &head));
      if (had_centres) job.drop("beta_centres");
      job.save("theta_prior", prior);
      if (had_centres)
        std::printf("%s: its beta centres belonged to the old theta prior and are removed (perm model "
                    "fit-beta-centres pairs new ones)\n", p->out.c_str());
      std::printf("%s: theta prior fitted on %zu styles (%s), %zu axes; guide error %.2f -> %.2f mm, penetration "
                  "term %.4f\n", p->out.c_str(), prior["styles"].get<size_t>(), p->space.c_str(),
                  prior["axes"].get<size_t>(), 1000 * prior["guide_error_start"].get<double>(),
                  1000 * prior["guide_error"].get<double>(), prior["penetration"].get<double>());
    });
  }
  {
    auto* rj = model->add_subcommand("set-theta-rejection",
                                     "Make random theta redraw while too many hair guides enter the head (nothing "
                                     "else changes)");
    auto p = std::make_shared<PriorArgs>();
    auto rule = std::make_shared<model::ThetaRejection>();
    auto probe = std::make_shared<int>(64);
    add_model_rewrite_options(rj, *p);
    rj->add_option("--max-share", rule->max_share, "largest share of hair guides allowed inside the head")
        ->capture_default_str();
    rj->add_option("--margin", rule->margin, "depth inside the head that counts, metres")->capture_default_str();
    rj->add_option("--max-tries", rule->max_tries, "draws per seed before the least penetrating is kept")
        ->capture_default_str();
    rj->add_option("--centre-tries", rule->centre_tries,
                   "kernel theta priors: draws around one centre before a new one (1: a new centre every redraw)")
        ->capture_default_str();
    rj->add_option("--shrink", rule->shrink, "kernel theta priors: bandwidth factor per redraw around the same centre")
        ->capture_default_str();
    rj->add_option("--probe", *probe, "seeds drawn (psi 1) to report the pass rate and the draws per seed")
        ->capture_default_str();
    rj->add_flag("--remove", p->remove, "remove the rule instead (every draw kept, as published)");
    rj->callback([p, rule, probe] {
      check_prior_args("set-theta-rejection", *p, false);
      if (*probe < 0 || *probe > 100000) throw std::invalid_argument("set-theta-rejection: --probe must be in [0, 100000]");
      if (!p->remove) rule->validate();
      PriorJob job(*p, false);
      if (p->remove) {
        job.model.priors().set_theta_rejection(nullptr);
        job.save("theta_rejection", nullptr);
        std::printf("%s: theta rejection removed\n", p->out.c_str());
        return;
      }
      job.model.set_head(Head::load(p->head));
      // The unrejected draws' shares say how often the rule redraws (first draws) and what it costs.
      size_t pass = 0, draws = 0;
      double share_sum = 0;
      for (int s = 0; s < *probe; ++s) {
        job.model.priors().set_theta_rejection(nullptr);
        const double first = job.model.guide_penetration_share(job.model.sample_theta(uint64_t(s)), rule->margin);
        pass += first <= rule->max_share;
        job.model.priors().set_theta_rejection(rule.get());
        share_sum += job.model.guide_penetration_share(job.model.sample_theta(uint64_t(s)), rule->margin);
        draws += size_t(job.model.last_theta_draws());
      }
      job.model.priors().set_theta_rejection(rule.get());
      const double n = std::max(1, *probe);
      nlohmann::json entry = nlohmann::json::parse(train::theta_rejection_record(*rule));
      entry["probe_seeds"] = *probe;
      if (*probe > 0) {
        entry["first_draw_pass_rate"] = double(pass) / n;
        entry["mean_draws"] = double(draws) / n;
        entry["mean_share_after"] = share_sum / n;
      }
      job.save("theta_rejection", entry);
      std::printf("%s: theta draws with more than %.1f %% of hair guides %.1f mm inside the head are redrawn (at most "
                  "%d draws, %d around one kernel centre)\n", p->out.c_str(), 100 * rule->max_share, 1000 * rule->margin,
                  rule->max_tries, rule->centre_tries);
      if (*probe > 0)
        std::printf("  %d seeds at psi 1: %.0f %% of first draws pass, %.2f draws per seed, guides inside after: "
                    "%.2f %%\n", *probe, 100.0 * double(pass) / n, double(draws) / n, 100 * share_sum / n);
    });
  }
  {
    auto* rj = model->add_subcommand("set-beta-rejection",
                                     "Make random beta redraw while too much of the haircut's hair is spoilt: short, "
                                     "inside the head or flung out (nothing else changes)");
    auto p = std::make_shared<PriorArgs>();
    auto rule = std::make_shared<model::BetaRejection>();
    auto probe = std::make_shared<int>(64);
    add_model_rewrite_options(rj, *p);
    rj->add_option("--max-share", rule->max_share, "largest share of hair strands (at the guide roots) with an artefact")
        ->capture_default_str();
    rj->add_option("--margin", rule->margin, "depth inside the head that counts, metres")->capture_default_str();
    rj->add_option("--min-length", rule->min_length, "strands shorter than this count, metres")->capture_default_str();
    rj->add_option("--max-tries", rule->max_tries, "draws per seed before the least spoilt is kept")
        ->capture_default_str();
    rj->add_option("--max-curvature", rule->max_curvature,
                   "strands whose mean curvature is above this count as kinked, 1/m (0: kinks do not count)")
        ->capture_default_str();
    rj->add_option("--kink-min-reach", rule->kink_min_reach,
                   "kinks count only on strands whose tip is this far from the root, metres (0: all)")
        ->capture_default_str();
    rj->add_option("--probe", *probe, "seeds drawn (theta and beta of each, psi 1) to report the pass rate and draws")
        ->capture_default_str();
    rj->add_flag("--remove", p->remove, "remove the rule instead (every draw kept, as published)");
    rj->callback([p, rule, probe] {
      check_prior_args("set-beta-rejection", *p, false);
      if (*probe < 0 || *probe > 100000) throw std::invalid_argument("set-beta-rejection: --probe must be in [0, 100000]");
      if (!p->remove) rule->validate();
      PriorJob job(*p, false);
      if (p->remove) {
        job.model.priors().set_beta_rejection(nullptr);
        job.save("beta_rejection", nullptr);
        std::printf("%s: beta rejection removed\n", p->out.c_str());
        return;
      }
      job.model.set_head(Head::load(p->head));
      job.model.priors().set_beta_rejection(rule.get());
      // The unrejected draws' shares say how often the rule redraws and what it costs.
      size_t pass = 0, draws = 0;
      double first_sum = 0, share_sum = 0;
      for (int s = 0; s < *probe; ++s) {
        const nn::Tensor theta = job.model.sample_theta(uint64_t(s));
        // The first draw for θ (near its centre's β when the model has β centres), unrejected.
        job.model.priors().set_beta_rejection(nullptr);
        const nn::Tensor beta0 = job.model.sample_beta(uint64_t(s), theta);
        job.model.priors().set_beta_rejection(rule.get());
        const double first = job.model.hair_artefact_share(theta, beta0, *rule);
        pass += first <= rule->max_share;
        first_sum += first;
        share_sum += job.model.hair_artefact_share(theta, job.model.sample_beta(uint64_t(s), theta), *rule);
        draws += size_t(job.model.last_beta_draws());
      }
      const double n = std::max(1, *probe);
      nlohmann::json entry = {{"max_share", rule->max_share}, {"margin_m", rule->margin},
                              {"min_length_m", rule->min_length}, {"max_tries", rule->max_tries},
                              {"max_curvature_per_m", rule->max_curvature}, {"kink_min_reach_m", rule->kink_min_reach},
                              {"probe_seeds", *probe}};
      if (*probe > 0) {
        entry["first_draw_pass_rate"] = double(pass) / n;
        entry["mean_draws"] = double(draws) / n;
        entry["mean_share_first"] = first_sum / n;
        entry["mean_share_after"] = share_sum / n;
      }
      job.save("beta_rejection", entry);
      std::printf("%s: beta draws with more than %.1f %% of the hair strands spoilt (%s) are redrawn (at most %d "
                  "draws)\n", p->out.c_str(), 100 * rule->max_share, rule->describe_spoilt().c_str(), rule->max_tries);
      if (*probe > 0)
        std::printf("  %d seeds at psi 1: %.0f %% of first draws pass, %.2f draws per seed, spoilt strands %.2f %% -> "
                    "%.2f %%\n", *probe, 100.0 * double(pass) / n, double(draws) / n, 100 * first_sum / n,
                    100 * share_sum / n);
    });
  }
  {
    auto* cv = model->add_subcommand("convert", "Rewrite a model file with its weights stored as F16 or F32");
    struct C {
      std::string in, out, weights = "f16";
      bool force = false;
    };
    auto c = std::make_shared<C>();
    cv->add_option("in", c->in, "model file")->required()->check(CLI::ExistingFile);
    cv->add_option("out", c->out, "new model file")->required();
    cv->add_option("--weights", c->weights, "f16 (half the size) | f32")->capture_default_str();
    cv->add_flag("--force", c->force, "replace OUT if it exists");
    cv->callback([c] {
      const DType d = c->weights == "f16" ? DType::F16 : c->weights == "f32" ? DType::F32 : DType::U8;
      if (d == DType::U8) throw std::invalid_argument("--weights: expected f16 or f32, got '" + c->weights + "'");
      std::error_code ec;
      if (fs::exists(c->out) && fs::equivalent(c->in, c->out, ec))
        throw std::invalid_argument(c->out + ": OUT is the input file; write to a new file");
      if (fs::exists(c->out) && !c->force)
        throw std::invalid_argument(c->out + ": exists (pass --force to replace it)");
      PermModel m = PermModel::load(c->in);
      m.set_metadata(shipped_metadata(m.metadata()));
      m.save(c->out, {}, d);
      std::printf("%s: weights as %s, %.1f MiB (from %.1f MiB)\n", c->out.c_str(), dtype_name(d),
                  double(fs::file_size(c->out)) / (1 << 20), double(fs::file_size(c->in)) / (1 << 20));
    });
  }
  {
    auto* sg = model->add_subcommand("set-guide", "Put G's weights from a guide checkpoint (perm train guide) into a "
                                                  "model; F, the VAE, the priors and the rules stay");
    struct S {
      std::string in, checkpoint, out, weights = "f16";
      bool force = false;
    };
    auto c = std::make_shared<S>();
    sg->add_option("in", c->in, "model file")->required()->check(CLI::ExistingFile);
    sg->add_option("checkpoint", c->checkpoint, "guide_<step>.safetensors of a train guide run")->required()
        ->check(CLI::ExistingFile);
    sg->add_option("out", c->out, "new model file")->required();
    sg->add_option("--weights", c->weights, "f16 | f32")->capture_default_str();
    sg->add_flag("--force", c->force, "replace OUT if it exists");
    sg->callback([c] {
      const DType d = c->weights == "f16" ? DType::F16 : c->weights == "f32" ? DType::F32 : DType::U8;
      if (d == DType::U8) throw std::invalid_argument("--weights: expected f16 or f32, got '" + c->weights + "'");
      std::error_code ec;
      if (fs::exists(c->out) && fs::equivalent(c->in, c->out, ec))
        throw std::invalid_argument(c->out + ": OUT is the input file; write to a new file");
      if (fs::exists(c->out) && !c->force) throw std::invalid_argument(c->out + ": exists (pass --force to replace it)");
      PermModel m = PermModel::load(c->in);
      const uint64_t step = train::load_guide_checkpoint(m, c->checkpoint);
      auto meta = shipped_metadata(m.metadata());
      meta["training"] = training_with_guide(meta, c->checkpoint, step);
      const auto src = meta.find("source");
      meta["source"] = (src != meta.end() && !src->second.empty() ? src->second + "; " : std::string()) +
                       "G set from a guide checkpoint by perm model set-guide";
      m.set_metadata(meta);
      m.save(c->out, {}, d);
      std::printf("%s: G from %s (step %llu), the rest from %s\n", c->out.c_str(), c->checkpoint.c_str(),
                  (unsigned long long)step, c->in.c_str());
      if (m.priors().has_theta_prior() || m.priors().has_theta_rejection())
        std::printf("  the theta prior and rule were fitted to the old G: refit them (perm model fit-theta-prior, "
                    "set-theta-rejection)\n");
    });
  }
  {
    auto* gen = app.add_subcommand("generate", "Run M(theta, beta, R) and write the hair");
    auto a = std::make_shared<GenArgs>();
    gen->add_option("model", a->model, "model file")->required();
    gen->add_option("--out", a->out, "hair file (.data .hair .ply .obj)")->required();
    gen->add_option("--seed", a->seed, "seed of theta and beta")->capture_default_str();
    gen->add_option_function<uint64_t>("--theta-seed", [a](uint64_t s) { a->theta_seed = s; a->has_theta_seed = true; },
                                       "seed of theta (default --seed)");
    gen->add_option_function<uint64_t>("--beta-seed", [a](uint64_t s) { a->beta_seed = s; a->has_beta_seed = true; },
                                       "seed of beta (default --seed)");
    gen->add_option("--truncation", a->truncation, "truncation psi of theta")->capture_default_str();
    gen->add_flag("--shared-draw", a->shared, "official sampling: one numpy draw for theta (z) and beta (w)");
    gen->add_option("--roots", a->roots, "number of roots sampled on the scalp")->capture_default_str();
    gen->add_option("--roots-file", a->roots_file, "root file (perm roots) instead of --roots");
    gen->add_option("--head", a->head_dir, "head folder: ours (assets/head) or a user head (perm head fit)")->required();
    a->template_dir = default_head_dir();
    gen->add_option("--template", a->template_dir, "our head, the model's template (for a user head)")
        ->capture_default_str();
    gen->add_flag("--no-filter", a->no_filter, "keep strands on bald texels and short strands");
    gen->add_flag("--bf16", a->bf16, "run D's convolutions in bfloat16 where the CPU has AVX512-BF16 (faster 'paper' "
                                     "models; points move ~0.01 mm, docs/MODEL.md)");
    gen->add_option("--min-length", a->min_length, "drop strands shorter than this (metres)")->capture_default_str();
    gen->add_option("--guides", a->guides_out, "also write the guide strands to this hair file");
    gen->add_option("--params", a->params_out, "write theta, beta (W+) and the seeds as JSON");
    gen->callback([a] { generate(*a); });
  }
  {
    auto* f = app.add_subcommand("fit3d", "Fit theta, beta of a model to a 3D hair file (3D parameterisation)");
    auto a = std::make_shared<Fit3DArgs>();
    f->add_option("target", a->target, "hair file (.data .hair .ply .obj), rooted on the head")->required();
    f->add_option("--model", a->model, "model file")->required();
    f->add_option("--head", a->head_dir, "head folder: ours (assets/head) or a user head (perm head fit)")->required();
    f->add_option("--template", a->template_dir, "our head, the model's template (for a user head)")
        ->capture_default_str();
    f->add_option("--params", a->params_out, "output JSON: theta, beta (W+), errors")->required();
    f->add_option("--out", a->hair_out, "also write the fitted hair");
    f->add_option("--from-frame", a->from_frame, "frame of the target: blender | perm | usc")->capture_default_str();
    f->add_option("--warmup", a->opt.warmup_steps, "theta-only steps")->capture_default_str();
    f->add_option("--steps", a->opt.steps, "joint steps")->capture_default_str();
    f->add_option("--lr", a->opt.learning_rate, "peak learning rate")->capture_default_str();
    f->add_option("--roots-per-step", a->opt.roots_per_step, "random subset of roots per step (0 = all)")
        ->capture_default_str();
    f->add_flag("--init-theta-from-prior", a->opt.init_theta_from_prior,
                "start theta at the kernel theta prior's centre nearest the target (not theta_avg)");
    f->add_option("--centre-lr", a->opt.centre_learning_rate,
                  "peak learning rate when the fit starts at a prior centre (--init-theta-from-prior)")
        ->capture_default_str();
    f->add_option("--noise", a->opt.noise,
                  "latent noise std at the start, fading out by 3/4 of each phase (0: none; a model's own samples "
                  "are recovered best without it, docs/FIT.md)")
        ->capture_default_str();
    f->add_option("--texture-weight", a->opt.texture_weight, "weight of the texture L1 (0: off)")->capture_default_str();
    f->add_option("--seed", a->opt.seed, "noise / subset seed")->capture_default_str();
    f->callback([a] { fit3d(*a); });
  }
}

}  // namespace perm::cli
