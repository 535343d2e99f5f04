// Where a Perm model draws its latents from, and which draws it redraws (ours, not in the paper; models without
// them, such as the official checkpoints, sample exactly as published). Data, validation, the draws' algebra
// and their model-file tensors; the networks that map and judge a draw are PermModel's (perm/model/perm.h:
// sample_theta, sample_beta).
//
// θ prior: a Gaussian in W (mean [w_dim], axes [k, w_dim]), W+ (mean [theta_ws, w_dim], axes [k, theta_ws,
// w_dim]) or Z (mean [z_dim], axes [k, z_dim]) fitted to inversions of training styles' guides
// (fit_theta_prior, perm/train/trainers.h), for models whose mapping network covers only part of the haircuts
// its synthesis network can make. A draw u gives θ = mean + ψ·Σ_i u_i axes_i (ψ on ws [0, truncation_cutoff),
// 1 elsewhere) in W / W+, or θ = mapping(mean + Σ_i u_i axes_i) truncated by ψ as published in Z; 1 <= k <=
// z_dim. A kernel θ prior shrinks the axes by a bandwidth h around K centres (the inverted styles), because one
// Gaussian over the inversions mixes codes G never saw together: a draw picks centre c uniformly and gives
// centre_c + ψ·h·Σ_i u_i axes_i (W / W+: ψ shrinks the kernel, not the haircut toward the average one), or
// mapping(centre_c + h·Σ_i u_i axes_i) (Z).
// Tensors "guide.theta_prior.{mean,axes}" (W, W+) or "guide.theta_prior.{z_mean,z_axes}" (Z), with
// "...centres" [K, mean shape] and "guide.theta_prior.bandwidth" [1] for a kernel prior; F32.
//
// β prior: a Gaussian fitted to the encoder's aggregate posterior over the training styles (fit_beta_prior),
// because with KL weight 1e-4 that posterior is a low-dimensional cloud far from N(0, I): N(0, I) draws put
// most of their energy where the decoder does not look, and decode to nearly one curl. mean [w_dim]; axes
// [k, w_dim], row i = √λ_i · v_i by decreasing variance; a draw z gives w = mean + Σ_i z_i axes_i. A mixture
// (after the ex-post Gaussian mixtures of Ghosh et al. 2020) has K Gaussians with weights, because the
// posterior is clustered (curly and straight styles apart): component c with probability weight_c from one
// more value of the same stream. Tensors "residual.beta_prior.{mean,axes}" ([K, w_dim], [K, k, w_dim] and
// "residual.beta_prior.weights" [K] for 2 <= K <= kMaxBetaPriorMixture); F32.
//
// β centres (a joint kernel prior): one β per centre of a kernel θ prior in W or W+, the encoder's β of the
// training style whose haircut that centre reproduces (fit_beta_centres, perm/train/trainers.h). θ and β drawn
// independently put one style's curls on another's haircut, and D never sees the haircut, so the residual
// cannot restore what the guides' ten coefficients lose (the root's direction, a curly style's coil, the lift an
// afro's curls carry). With centres, β for a haircut θ is drawn near the β of θ's nearest centre: β = β_c +
// h_β·Σ_i z_i axes_{m,i}, m the β prior's Gaussian nearest β_c (its shape around the centre, h_β times smaller).
// Tensors "residual.beta_prior.centres" [K, w_dim] (K = the θ prior's centres, in their order) and
// "residual.beta_prior.centre_bandwidth" [1]; F32. They belong to one θ prior: setting a θ prior removes them.
//
// Rejection rules: see ThetaRejection and BetaRejection below.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "perm/hair.h"
#include "perm/model/configs.h"

namespace perm {
struct TensorFile;
}
namespace perm::nn {
class Rng;
}

namespace perm::model {

// Most components of a mixture β prior.
inline constexpr int kMaxBetaPriorMixture = 256;
// Most centres of a kernel θ prior.
inline constexpr int kMaxThetaPriorCentres = 4096;

// Rejection of θ draws whose guides enter the head: sample_theta redraws from the same stream while more than
// max_share of the hair guides (mask >= 0.5) have a non-root point deeper than margin (m) inside the head (its
// SDF grid); after max_tries draws it returns the draw with the smallest share. The first draw is the
// unrejected one, so a draw that passes is unchanged. It applies to every source of θ (the mapping and a θ
// prior), because a Gaussian θ prior mixes codes G never saw and some of them grow hair through the scalp.
// With a kernel θ prior a redraw can keep the last centre: `centre_tries` draws in all around one centre, the
// bandwidth times shrink^j on its j-th redraw, then a new centre. A new centre on every redraw (centre_tries 1)
// favours the centres whose draws pass most often, which are short haircuts (long hair lies on the scalp);
// staying keeps every centre's share of the samples. Without a kernel prior the two fields do nothing.
// Tensor "guide.theta_rejection" F32 [5] = {max_share, margin, max_tries, centre_tries, shrink} ([3] without
// the last two: 1, 1).
struct ThetaRejection {
  float max_share = 0.02f;  // in [0, 1)
  float margin = 0.002f;    // m, in [0, 0.05]
  int max_tries = 32;       // in [1, 1000]
  int centre_tries = 1;     // in [1, max_tries]
  float shrink = 1.f;       // in (0, 1]
  // Throws std::invalid_argument naming the field out of range.
  void validate() const;
};

// Rejection of β draws that spoil a haircut. θ and β are drawn independently, and D never sees the haircut,
// so a β's curls put on a shorter or flatter haircut than its own can coil into the head, collapse strands or
// fling them out; a mixture β prior makes β matter (curl transfer moves the curls) but a tenth of its samples
// then carry most of the artefacts. sample_beta(seed, θ) redraws β from the same stream while more than
// max_share of the hair strands of M(θ, β) at the guide roots on the head (mask >= 0.5) are spoilt
// (perm::strand_faults, perm/hair.h, with limits()); after max_tries draws it returns the draw with the
// smallest share. The first draw is sample_beta(seed), so a draw that passes is unchanged and a seed still
// names one β for a given θ and head. Tensor "residual.beta_rejection" F32 [4] = {max_share, margin,
// min_length, max_tries}, [5] with max_curvature, [6] with kink_min_reach (each written only when set, so
// that older readers still load files without them).
struct BetaRejection {
  float max_share = 0.03f;    // in [0, 1)
  float margin = 0.002f;      // m, in [0, 0.05]
  float min_length = 0.01f;   // m, in [0, 0.5]
  int max_tries = 8;          // in [1, 1000]
  float max_curvature = 0.f;  // 1/m, in [0, 1e5]; 0: kinks do not count
  float kink_min_reach = 0.f; // m, in [0, 0.5]: kinks count on strands reaching this far (root to tip)
  void validate() const;
  // The strand limits it judges by (flung out: a segment over 5x the strand's mean and 2 mm).
  SpoiltLimits limits() const;
  // What the rule counts as spoilt, in words (perm model info, set-beta-rejection and perm eval): "shorter
  // than 1.0 cm, 2.0 mm inside the head[, kinked (mean curvature above K 1/m[, reaching R cm or more])] or
  // flung out".
  std::string describe_spoilt() const;
};

class LatentPriors {
 public:
  LatentPriors() = default;
  // The sizes the priors are checked against (a model's configuration).
  explicit LatentPriors(const PermConfig& cfg);

  // ---- θ prior ----
  bool has_theta_prior() const { return !theta_mean_.empty(); }
  const std::vector<float>& theta_prior_mean() const { return theta_mean_; }  // [w_dim], [theta_ws*w_dim] or [z_dim]
  const std::vector<float>& theta_prior_axes() const { return theta_axes_; }  // [k, mean size]
  int theta_prior_components() const;  // k (0 without a prior)
  bool theta_prior_in_wplus() const;   // one w per layer (false: one w for all, or Z; no prior: false)
  bool theta_prior_in_z() const { return has_theta_prior() && theta_z_; }
  bool has_theta_prior_centres() const { return !theta_centres_.empty(); }
  const std::vector<float>& theta_prior_centres() const { return theta_centres_; }  // [K, mean size]
  int theta_prior_kernels() const;  // K (0 without centres)
  float theta_prior_bandwidth() const { return theta_bandwidth_; }  // h (1 without centres)
  // Validates sizes and finiteness (std::invalid_argument); a refused prior changes nothing. Both empty: remove.
  // centres: empty (one Gaussian) or [K, mean size] with 2 <= K <= kMaxThetaPriorCentres, bandwidth > 0.
  void set_theta_prior(const std::vector<float>& mean, const std::vector<float>& axes, bool in_z = false,
                       const std::vector<float>& centres = {}, float bandwidth = 1.f);

  // ---- β prior ----
  bool has_beta_prior() const { return !beta_mean_.empty(); }
  const std::vector<float>& beta_prior_mean() const { return beta_mean_; }        // row-major [K, w_dim]
  const std::vector<float>& beta_prior_axes() const { return beta_axes_; }        // row-major [K, k, w_dim]
  const std::vector<float>& beta_prior_weights() const { return beta_weights_; }  // [K], sum 1
  int beta_prior_components() const;  // k: the axes of each component (0 without a prior)
  int beta_prior_mixture_size() const { return int(beta_weights_.size()); }  // K (0 without a prior)
  // Validates sizes and finiteness (std::invalid_argument). Empty mean and axes: remove the prior.
  void set_beta_prior(const std::vector<float>& mean, const std::vector<float>& axes);
  // weights [K] (finite, > 0; normalised to sum 1), means [K, w_dim], axes [K, k, w_dim]. K = 1 is
  // set_beta_prior. All three empty: remove the prior. A refused prior changes nothing.
  void set_beta_prior_mixture(const std::vector<float>& weights, const std::vector<float>& means,
                              const std::vector<float>& axes);

  // ---- β centres (see the file comment) ----
  bool has_beta_centres() const { return !beta_centres_.empty(); }
  const std::vector<float>& beta_centres() const { return beta_centres_; }  // [K, w_dim], K = theta_prior_kernels()
  float beta_centre_bandwidth() const { return beta_centre_bandwidth_; }    // h_β (0 without centres)
  // centres [K, w_dim] (finite) for the K centres of a kernel θ prior in W or W+, bandwidth h_β finite and >= 0
  // (0: β is the centre's own); needs a β prior (its Gaussians shape the draws). Empty centres: remove them.
  // Throws std::invalid_argument naming what is wrong; a refused set changes nothing.
  void set_beta_centres(const std::vector<float>& centres, float bandwidth);
  // The kernel θ prior's centre nearest θ (W+ [theta_ws, w_dim]), squared distance over every ws: a θ drawn at
  // any ψ lies around its own centre (θ = centre + ψ·noise on the truncated ws), so it finds that centre.
  int nearest_theta_centre(const float* theta) const;
  // The β prior's Gaussian whose mean is nearest β centre c (0 for one Gaussian).
  int beta_centre_component(int centre) const;

  // ---- rejection rules ----
  bool has_theta_rejection() const { return theta_rejection_on_; }
  const ThetaRejection& theta_rejection() const { return theta_rejection_; }
  void set_theta_rejection(const ThetaRejection* rule);  // validates; nullptr: remove
  bool has_beta_rejection() const { return beta_rejection_on_; }
  const BetaRejection& beta_rejection() const { return beta_rejection_; }
  void set_beta_rejection(const BetaRejection* rule);  // validates; nullptr: remove

  // ---- draws ----
  // The θ prior's point for the first k values of z (z_dim of them drawn by the caller) and, for a kernel
  // prior, a centre from the next value of rng (*centre_io >= 0 keeps that centre; it returns the centre
  // used); h_scale multiplies the bandwidth. In Z: z' [z_dim] for the mapping. In W / W+: θ W+ [theta_ws,
  // w_dim] = c + ψ·(that − c) on ws [0, cutoff), c the kernel's centre (one Gaussian: its mean). Needs
  // has_theta_prior().
  std::vector<float> theta_prior_point(const float* z, nn::Rng& rng, float psi, int* centre_io, double h_scale) const;
  // w [w_dim] from the next w_dim values of rng: N(0, I), or the β prior (+ one value for a mixture's component).
  std::vector<float> draw_beta_w(nn::Rng& rng) const;
  // w [w_dim] near β centre `centre` from the next w_dim values of rng (see the file comment). Needs centres.
  std::vector<float> draw_beta_w_near(nn::Rng& rng, int centre) const;

  // ---- model files ----
  // Adds the tensors above that are set.
  void write(TensorFile& f) const;
  // The priors and rules a model file holds (none: all off), checked against the configuration; errors name
  // the file and the tensor.
  static LatentPriors read(const TensorFile& f, const PermConfig& cfg);
  // Tensor names a model file may hold beyond the configuration's weights.
  static bool is_prior_tensor(const std::string& name);

 private:
  int64_t guide_w_dim_ = 0, theta_ws_ = 0, z_dim_ = 0, residual_w_dim_ = 0;
  int truncation_cutoff_ = -1;
  std::vector<float> theta_mean_, theta_axes_, theta_centres_;
  float theta_bandwidth_ = 1.f;
  bool theta_z_ = false;
  std::vector<float> beta_mean_, beta_axes_, beta_weights_;
  std::vector<float> beta_centres_;
  float beta_centre_bandwidth_ = 0.f;
  ThetaRejection theta_rejection_;
  bool theta_rejection_on_ = false;
  BetaRejection beta_rejection_;
  bool beta_rejection_on_ = false;
};

}  // namespace perm::model
