// `perm eval MODEL`: the held-out evaluation of a whole Perm model (perm/train/eval.h) printed against the
// shipped-model targets, optionally written as JSON. A report: exit code 0 whatever the numbers, 1 only for
// bad inputs (checked before the long work).
#include <cstdio>
#include <fstream>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/file.h"
#include "perm/assets.h"
#include "commands.h"
#include "perm/model/perm.h"
#include "perm/scalp.h"
#include "perm/train/eval.h"

namespace perm::cli {
namespace {

struct EvalArgs {
  std::string model, json, head = perm::default_head_dir();
  train::EvalOptions opt;
  bool quiet = false;
};

void write_text(const std::string& path, const std::string& text) {
  write_file_atomic(path, text + "\n");
}

void run_eval(EvalArgs& a) {
  // Cheap checks first: options, the output, then the files.
  train::check_eval_options(a.opt);
  if (!a.json.empty()) {
    try {
      check_writable(a.json);
    } catch (const std::exception& e) {
      throw std::runtime_error(std::string("--json ") + e.what());
    }
  }
  model::PermModel m = model::PermModel::load(a.model);
  const Head head = Head::load(a.head);
  if (!a.quiet)
    a.opt.progress = [](size_t done, size_t total, const std::string& name) {
      std::fprintf(stderr, "perm eval: [%zu/%zu] %s done\n", done, total, name.c_str());
    };
  train::ModelEval e = train::evaluate_model(m, head, a.opt);
  e.model = a.model;
  std::fputs(train::eval_report(e).c_str(), stdout);
  if (!a.json.empty()) {
    write_text(a.json, train::eval_json(e));
    std::printf("JSON written to %s\n", a.json.c_str());
  }
}

}  // namespace

void register_eval_commands(CLI::App& app) {
  auto a = std::make_shared<EvalArgs>();
  CLI::App* c = app.add_subcommand(
      "eval", "evaluate a Perm model on held-out groom styles: codec, F, VAE, samples of G, disentanglement, speed");
  c->add_option("model", a->model, "model file (.safetensors)")->required();
  c->add_option("--held-out", a->opt.held_out, "held-out styles (seeds 1e9 + 0..)")->capture_default_str();
  c->add_option("--samples", a->opt.samples, "samples of G per truncation psi")->capture_default_str();
  c->add_option("--roots", a->opt.roots, "roots per sample / held-out style for the statistics")->capture_default_str();
  c->add_option("--json", a->json, "also write the numbers as JSON here");
  c->add_option("--codec-strands", a->opt.codec_strands, "strands per held-out style for the codec errors")
      ->capture_default_str();
  c->add_option("--psi", a->opt.psis, "truncations of the samples (comma-separated; the first makes the pairs)")
      ->delimiter(',')
      ->capture_default_str();
  c->add_option("--pr-set", a->opt.pr_set,
                "samples per precision/recall set: --samples 192 gives the mean and sd of 3 sets of 64 (0: one set)")
      ->capture_default_str();
  c->add_option("--k", a->opt.k, "k of the k-NN precision/recall")->capture_default_str();
  c->add_option("--seed", a->opt.seed, "first sample seed")->capture_default_str();
  c->add_option("--timing-roots", a->opt.timing_roots, "roots of the full-M timing")->capture_default_str();
  c->add_option("--timing-runs", a->opt.timing_runs, "full-M runs (median reported)")->capture_default_str();
  c->add_option("--head", a->head, "head directory")->capture_default_str();
  c->add_flag("--quiet", a->quiet, "no progress lines on stderr");
  c->callback([a] { run_eval(*a); });
}

}  // namespace perm::cli
