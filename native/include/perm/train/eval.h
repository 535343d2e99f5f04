// `perm eval MODEL`: the evaluation of a whole Perm model on held-out groom styles (issue 5): the codec's
// position/curvature error, F's upsampling error, the VAE's reconstruction error, sample quality of G
// (precision/recall in a space of hairstyle descriptors, artefact rates), θ/β disentanglement on swapped
// pairs and the full-M time — printed against the shipped-model targets.
//
// Frame: ours (metres, +Z up, face toward -Y); every result is in metres, 1/m and ms (the report prints
// mm and 1/mm). Held-out styles are held_out_seed(0 .. held_out-1): never in a training pool.
// Deterministic for fixed options (same machine), except the timings.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <limits>
#include <map>
#include <string>
#include <vector>

#include "perm/hair.h"
#include "perm/strands.h"
#include "perm/train/realism.h"
#include "perm/train/codec_train.h"
#include "perm/train/dataset.h"

namespace perm {
class Head;
namespace model {
class PermModel;
}
}  // namespace perm

namespace perm::train {

// ---- hairstyle descriptors --------------------------------------------------------------------------------

// Statistics of one hairstyle (a set of strands): haircut (length, volume), curls, parting.
struct StyleDescriptor {
  double length_mean = 0, length_spread = 0;  // m: mean and standard deviation of strand arc length
  double volume_offset = 0;   // m: mean over points of |p - c| - |root - c| (how far hair stands off the head)
  double volume_extent = 0;   // m: diagonal of the bounding box of all points
  double curvature_mean = 0;  // 1/m: mean inverse circumradius over interior points (PERM_REFERENCE §7.2)
  double curl_ratio = 0;      // 1 - mean(chord / arc length): 0 for straight strands, toward 1 for coils
  // Crown strands (root elevation above c >= 45°): direction from the root to the point at 1/10 of the
  // strand. part_asymmetry = mean of its x component (side parts: != 0); part_spread = mean of its x component
  // times the side of the root (sign of root x - c x): > 0 when hair falls away from the midline (a parting).
  double part_asymmetry = 0, part_spread = 0;
  // m: mean root-to-tip distance. Reported beside length_mean but not one of the scored values(): a curly
  // strand's arc length is about twice its chord, so hair that lost its curls reads "short" by arc length
  // while reaching as far (docs/history/LOG.md).
  double chord_mean = 0;

  static constexpr int kSize = 8;
  std::array<double, kSize> values() const;             // in the order of names()
  static const std::array<const char*, kSize>& names();  // "length_mean", ...
};
// strands: any point counts >= 2 (curvature needs >= 3); centre: 3 floats (our frame, m; the head's
// centroid). No strands: all zeros.
StyleDescriptor style_descriptor(const Strands& strands, const float centre[3]);

// Descriptor indices of the haircut statistics (length, volume) and of the curl statistics.
const std::vector<int>& haircut_descriptor_indices();  // length_mean, length_spread, volume_offset, volume_extent
const std::vector<int>& curl_descriptor_indices();     // curvature_mean, curl_ratio

// ---- precision and recall (Kynkäänniemi et al. 2019) ------------------------------------------------------

struct PrecisionRecall {
  double precision = 0, recall = 0;
};
// real #R by D, fake #F by D (R, F > k). The k-NN radius of a row is its distance to the k-th nearest other
// row of its own set. precision = fraction of fake rows within the radius of at least one real row;
// recall = fraction of real rows within the radius of at least one fake row (distances <= radius count).
PrecisionRecall precision_recall(const Eigen::MatrixXd& real, const Eigen::MatrixXd& fake, int k = 3);
// (x - mean) / std per column, mean and std of `reference` (#N by D, N >= 1; std 0 -> 1).
Eigen::MatrixXd standardise(const Eigen::MatrixXd& x, const Eigen::MatrixXd& reference);
// Descriptors as rows (#N by kSize).
Eigen::MatrixXd descriptor_matrix(const std::vector<StyleDescriptor>& d);

// ---- artefacts ---------------------------------------------------------------------------------------------

// The strand limits of perm/hair.h (SpoiltLimits: too short, inside the head, flung out; eval sets max_length and
// max_extent to 1.5x the held-out maxima) and what is reported beside them.
struct ArtefactOptions : SpoiltLimits {
  // Upright strands (the crown tuft of issue 5): the chord root -> tip rises more than upright_angle above the
  // horizontal (world +Z is up) on a strand longer than upright_min_length (m). Reported beside the
  // artefacts, not counted in `any`: some real styles (afros, spikes) have them; compare with the data's rate.
  float upright_angle = 0.7853982f;  // radians (45 degrees)
  float upright_min_length = 0.03f;
};
struct ArtefactCounts {
  size_t strands = 0;                                       // strands looked at
  size_t short_strands = 0, penetrating = 0, flyaway = 0;  // a strand may count in several
  size_t any = 0;                                           // strands with at least one artefact
  size_t upright = 0;                                       // upright strands (not part of `any`)
  double upright_rate() const { return strands ? double(upright) / double(strands) : 0.0; }
  double rate() const { return strands ? double(any) / double(strands) : 0.0; }
  ArtefactCounts& operator+=(const ArtefactCounts& o);
};
// strands: the non-bald strands (>= 2 points each). sdf(p) = signed distance (m, negative inside) to the
// head; null: no penetration check. Strands with non-finite points count as flyaways.
ArtefactCounts count_artefacts(const Strands& strands, const std::function<float(const float* p)>& sdf,
                               const ArtefactOptions& options = {});

// ---- the whole evaluation ---------------------------------------------------------------------------------

struct EvalOptions {
  size_t held_out = 32;          // held-out styles for every section (>= k + 1)
  size_t samples = 64;           // samples of G per ψ (>= k + 1); consecutive samples make the β-swap pairs
  // Samples per precision/recall set (>= k + 1; 0 or >= samples: all in one). samples / pr_set consecutive sets
  // are scored separately against the held-out styles and the report gives their mean and spread: a set of 64
  // against 32 styles moves recall by ±0.05 from one seed to the next. Samples past the last whole set count
  // only in the artefacts, the descriptors and the pairs.
  size_t pr_set = 64;
  size_t roots = 2000;           // roots per sample and per held-out style for the statistics (sections 4, 5)
  size_t codec_strands = 2000;   // strands per held-out style for the codec errors
  std::vector<int> codec_coeffs = {10, 64};
  std::vector<float> psis = {1.f, 0.7f};  // truncation of the samples; disentanglement uses the first
  int k = 3;                     // k-NN of precision/recall
  size_t timing_roots = 10000;
  int timing_runs = 5;           // full-M runs (every stage recomputed); the median is reported
  uint64_t seed = 0;             // sample i: θ = sample_theta(seed + i, ψ), β = sample_beta(seed + i)
  ArtefactOptions artefacts;     // max_length / max_extent: infinite = 1.5x the held-out maxima
  // Progress: (section done, sections, name of the section just finished).
  ItemCallback progress;
};

struct StrandErrors {
  double position = 0, curvature = 0;  // m, 1/m: mean over strands
  size_t strands = 0, styles = 0;
};

// How much β changes the decoded residual texture: mean |texture(i) − texture(i+1)| of consecutive held-out
// styles over their common hair texels and channels 10..63, in units of the model's per-channel std, for the
// styles themselves (data), their reconstructions through E (β = μ) and decodings of random β (sample_beta:
// N(0, I), or the model's β prior when it has one). A decoder that ignores β scores 0 in the last two; a good
// one approaches `data`.
struct BetaSpread {
  double data = 0, encoded = 0, sampled = 0;
  size_t pairs = 0;
  int prior_components = 0;  // the model's β prior (PermModel::beta_prior_components); 0: N(0, I)
  int prior_mixture = 0;     // its Gaussians (PermModel::beta_prior_mixture_size); 0: N(0, I)
};

// Whether the VAE keeps the curls (section 3): the curl statistics of the held-out textures decoded as
// they are (GT) and through E -> D (β = μ), both with the GT low-rank channels. A VAE that turns ringlets
// into wavy hair keeps the curvature but loses the curl ratio (the chord shortening of a coherent helix).
struct VaeCurls {
  static constexpr double kCurlyThreshold = 0.3;  // GT curl ratio from which a style counts as curly
  size_t styles = 0, curly = 0;
  double curl_ratio_gt = 0, curl_ratio_e = 0;     // mean over the styles
  double curly_gt = 0, curly_e = 0;               // mean over the curly styles (0 when none)
  double curvature_gt = 0, curvature_e = 0;       // 1/m, mean over the styles
};

struct SampleQuality {
  float psi = 1.f;
  size_t samples = 0;
  PrecisionRecall pr;             // the mean over pr_sets
  std::vector<PrecisionRecall> pr_sets;  // one per set of pr_set consecutive samples
  size_t pr_set = 0;              // samples per set
  double precision_sd() const, recall_sd() const;  // over pr_sets (0 for one set)
  ArtefactCounts artefacts;       // over every non-bald strand of every sample
  // Each sample's share of strands with an artefact (ArtefactCounts::rate), in sample order: whether a few
  // samples carry most of them (a redraw rule's case) or every sample has some.
  std::vector<double> sample_artefact_rates;
  size_t bald = 0, roots = 0;     // roots dropped as bald / all roots, over all samples
  size_t theta_draws = 0;         // θ draws sample_theta made (= samples without a θ rejection rule)
  size_t beta_draws = 0;          // β draws sample_beta(seed, θ) made (= samples without a β rejection rule)
  StyleDescriptor mean;           // mean descriptor of the samples
  std::vector<StyleDescriptor> descriptors;  // one per sample, in sample order (what precision/recall saw)
  // Per-strand realism against the held-out styles (perm/train/realism.h), by stage: the guide strands (hair
  // guides), F's upsampled guides with no residual (coefficients 10..63 zero), the full model (what a user gets).
  std::vector<RealismStage> realism;
};

struct Disentanglement {
  size_t pairs = 0;               // (A, B) = samples (2j, 2j+1) at psis[0]; AB = M(θ_A, β_B)
  double guide_distance = 0;      // m: max point distance between the guide strands of AA and AB
  double haircut_change = 0;      // Σ|h(AB) - h(AA)| / Σ|h(BB) - h(AA)| (standardised haircut statistics)
  double curl_moved = 0;          // Σ (c(AB) - c(AA))·(c(BB) - c(AA)) / Σ |c(BB) - c(AA)|² (1 = all the way)
  // The same toward the part of the donor's curl that its β makes (BA = M(θ_B, β_A)): Σ (c(AB) - c(AA))·
  // (c(BB) - c(BA)) / Σ |c(BB) - c(BA)|². 1 = β's effect on the curl statistics is the same whichever θ it
  // meets. curl_moved cannot reach 1 where θ (length, waves of the guides) also moves those statistics:
  // beta_curl_share = Σ |c(BB) - c(BA)|² / Σ |c(BB) - c(AA)|² says how much of the donor's difference is β's.
  double curl_moved_beta = 0;
  double beta_curl_share = 0;
  // Curly donors, the transfer sheets' protocol (steadier than random pairs, whose curl difference is mostly
  // θ's): curly_transfer_pairs of the samples at psis[0], T = M(θ_T, β_T), D = the donor, TD = M(θ_T, β_D);
  // per pair moved_toward(c(T), c(D), c(TD)) on the standardised curl statistics; their mean and sd.
  size_t curly_pairs = 0;
  double curly_moved = 0, curly_moved_sd = 0;
};

// (donor, target) sample indices of the curly-donor transfer: the `pairs` samples with the largest curl_ratio
// are the donors, most curly first; the targets are the straightest of the others whose length_mean is at
// least min_length (m; all the others when none is), straightest first; min(pairs, donors, targets) pairs.
std::vector<std::pair<size_t, size_t>> curly_transfer_pairs(const std::vector<StyleDescriptor>& d, size_t pairs,
                                                            double min_length = 0.12);
// How far c_td moved from c_t toward c_d: (c_td − c_t)·(c_d − c_t) / |c_d − c_t|² (1 = all the way; 0 when c_d
// equals c_t). The three vectors have one size.
double moved_toward(const std::vector<double>& c_t, const std::vector<double>& c_d, const std::vector<double>& c_td);

struct ModelTiming {
  size_t roots = 0;
  std::vector<double> runs_ms;    // full M per run, every stage recomputed
  double median_ms = 0;
  std::map<std::string, double> stages_ms;  // stages of the median run
};

struct ModelEval {
  std::string model;              // what was evaluated (the caller's name for it)
  std::string config;
  size_t held_out = 0;            // held-out styles
  CodecEval codec;                // section 1 (the model's own codec)
  StrandErrors superres, vae;     // sections 2, 3
  BetaSpread beta_spread;         // section 3
  VaeCurls vae_curls;             // section 3
  ArtefactOptions artefact_limits;  // the limits used (max_length / max_extent from the held-out styles)
  ArtefactCounts held_out_artefacts;  // the same counter on the held-out styles (the data's own rate)
  StyleDescriptor held_out_mean;
  std::vector<StyleDescriptor> held_out_descriptors;  // one per held-out style (through the codec)
  size_t realism_data_strands = 0;  // held-out strands the realism rows compare with (another as many: the floor)
  // The held-out strands themselves through the codec (all coefficients) and cut to the 10 that G and F make:
  // what the model's stages could reach at best, in the rows of section 4b.
  std::vector<RealismStage> realism_reference;
  std::vector<SampleQuality> samples;  // section 4, one per ψ
  std::string theta_sampling;     // how sample_theta draws θ (mapping, θ prior, rejection rule), in words
  bool theta_rejection = false;   // the model redraws θ whose guides enter the head
  std::string beta_sampling;      // how sample_beta draws β (N(0, I), β prior, rejection rule), in words
  bool beta_rejection = false;    // the model redraws β that spoil the haircut
  Disentanglement pairs;          // section 5
  ModelTiming timing;             // section 6
  double seconds = 0;             // wall time of the evaluation
  // Groom-engine versions (groom::kEngineVersion): the one regrowing the held-out styles now, and the one
  // the model's training pool came from ("training" metadata; -1 when the model does not say).
  int groom_engine = 0, model_groom_engine = -1;
};

// The shipped-model targets (issue 5).
struct EvalTargets {
  double codec64_mm = 0.5, superres_mm = 5, vae_mm = 5, precision = 0.6, recall = 0.6, artefacts = 0.02,
         full_ms = 100;
  // Realism (issue 25; reported beside the others, not counted in them): every measure's normalised W1 of the
  // full model within realism_floor_factor x its floor, and the median curvature within realism_curvature_ratio
  // of the held-out styles'.
  double realism_floor_factor = 2, realism_curvature_ratio = 1.25;
};

// Checks the options (std::invalid_argument naming the option) — cheap, call before loading anything big.
void check_eval_options(const EvalOptions& options);
// Runs every section on `model` (its head set here from `head`). Checks options and the model's codec first.
ModelEval evaluate_model(model::PermModel& model, const Head& head, const EvalOptions& options = {});

// The report as text (every section, each target with PASS/MISS and by how much) and as JSON (the same
// numbers in SI units plus {"targets": {name: {value, target, pass}}}).
std::string eval_report(const ModelEval& e, const EvalTargets& targets = {});
std::string eval_json(const ModelEval& e, const EvalTargets& targets = {});


// Bound in Python only (native/python/src), documented here:
// Python perm.eval_model: Evaluate a Perm model file on held-out groom styles (as `perm eval`): codec, F, VAE,
// precision/recall and artefacts of samples per psi, beta-swap disentanglement, full-M time. Returns the JSON report
// as a dict (SI units; 'targets': {name: {value, target, at_most, pass}}) plus 'report' (the printed text). ValueError
// on bad options or files, before any long work.

}  // namespace perm::train
