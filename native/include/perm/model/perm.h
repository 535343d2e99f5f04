// The assembled Perm model M(θ, β, R) (PERM_REFERENCE §6): guide generator G(θ) -> upsampler F -> low-rank
// texture [10,R,R] ⊕ residual decoder D(β) [54,R,R] -> 64-channel texture -> nearest texel of every root ->
// codec decode (K = 64) -> strands. Three concerns, three sources: the model file (perm_file.cpp), latent
// sampling with the priors and rules of perm/model/latent_priors.h (perm_sampling.cpp), the staged
// evaluation M(θ, β, R) with its caches and gradients (perm.cpp). Sizes: perm/model/configs.h.
//
// Frame: everything in and out is ours (metres, Blender: +Z up, face -Y). The model's scalp map (centroid +
// scalp bounds, perm/scalp.h) sends roots to texels; the guide roots are ray cast on the head given at load.
// Latents: θ in W+ [theta_ws, w_dim] (or Z [z_dim] through sample/map), β in W+ [beta_ws, w_dim].
//
// Caching (what slider drags rely on): generate() keeps the inputs of the last call and reruns a stage only
// when its inputs changed bit for bit — θ: G, F; β: D; roots: the texel lookup; any: the decode.
// Gradients: backward() after generate() gives d loss / d θ and d loss / d β (both W+) from d loss / d strand
// points (and optionally d loss / d texture), through the same cached forward. Memory: by default generate()
// runs its networks without grad mode (nn::NoGrad), keeping the stage outputs it caches but no activation
// for backward and no parameter gradient; set_grad_enabled(true) (the fits, through PermGradScope) keeps them.
// Not thread-safe: one call at a time per PermModel (the Python wrapper holds a lock).
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "perm/codec.h"
#include "perm/model/configs.h"
#include "perm/model/latent_priors.h"
#include "perm/nn/tensor.h"
#include "perm/safetensors.h"
#include "perm/strands.h"

namespace perm {
class Head;
struct SdfGrid;
class SdfGridOnDemand;
struct TensorFile;
}

namespace perm::model {

// Artefact filtering of user-facing output (PERM_REFERENCE §9.4): strands whose root lies on a bald texel
// (guide mask < mask_threshold at the root's nearest guide texel) and strands shorter than min_length.
struct FilterOptions {
  bool enabled = true;
  float mask_threshold = 0.5f;
  float min_length = 0.01f;  // metres (the official advice is 2 cm; our buzz cuts are ~1 cm)
};
struct FilterReport {
  size_t roots = 0, kept = 0, bald = 0, short_strands = 0;
};

// Result of PermModel.generate (its own strands, moved out of the model, and copies of the rest; our frame, metres).
// Later calls never change it; it may outlive the model.
struct PermOutput {
  // The kept strands, 100 points each, our frame.
  // Python: a perm.Strands.
  Strands strands;
  // Index into the roots of every strand in `strands`.
  // Python: int32 (K,).
  std::vector<int32_t> kept;
  // One strand per guide texel: guide_resolution² strands at the guide roots (K = 10 decode).
  // Python: a perm.Strands.
  Strands guide_strands;
  // The full coefficient texture.
  // C++: [1,64,R,R].
  // Python: float32 (64, R, R).
  nn::Tensor texture;
  // The guide coefficient texture.
  // C++: [1,10,g,g].
  // Python: float32 (10, g, g).
  nn::Tensor guide_texture;
  // The guide (baldness) mask, in (-0.001, 1.001).
  // C++: [1,1,g,g].
  // Python: float32 (1, g, g).
  nn::Tensor mask;
  // dict: roots, kept, bald, short (strand counts of the artefact filter).
  FilterReport report;
  std::map<std::string, double> timings_ms;  // stage -> milliseconds of this call ("guide", "superres", ...)
  // True when this call ran θ's networks (G -> F) and β's (D) side by side, one thread each (2–3 OpenMP threads and
  // both latents changed); "guide" + "superres" then overlap "residual" in time. The floats are the same either way.
  bool branches_concurrent = false;
  // Bound in Python only (native/python/src), documented here:
  // Python PermOutput.timings: dict stage -> ms: the stages this call ran ('guide', 'superres', 'residual', 'roots',
  // 'decode'), 'output' (handing the result over) and 'total' (the whole native call).

};

class GuideGenerator;
class Upsampler;
class ResidualDecoder;
class Encoder;

// The Perm model M(theta, beta, R) (native). theta and beta are float32 W (w_dim,) or W+ (ws, w_dim) arrays; roots
// float32 (N, 3) in our frame (metres, +Z up, face -Y). Stages are cached: an unchanged theta skips G and F, an
// unchanged beta skips D, unchanged roots skip the texel lookup. Use perm.Model for the conveniences.
class PermModel {
 public:
  // Zero weights, identity codecs are not valid: call init() (random) or load().
  explicit PermModel(const PermConfig& cfg);
  ~PermModel();
  PermModel(PermModel&&) noexcept;
  PermModel& operator=(PermModel&&) noexcept;

  // ---- the model file (perm_file.cpp) ----
  // Random weights (the networks' own initialisers, deterministic in seed, with the coefficient outputs
  // scaled by 1e-3 so an untrained model grows near-mean strands) and the given codec (K = 64; the guide
  // networks use its first 10 rows).
  void init(uint64_t seed, const StrandCodec& codec);
  // Loads a model file (safetensors, see save()). Validates metadata, configuration and every tensor (name, dtype,
  // shape) before changing anything; errors name the file and the first mismatch (ValueError in Python).
  static PermModel load(const std::string& path);
  static PermModel load_memory(const uint8_t* bytes, size_t size, const std::string& source);
  // Writes the model file atomically: tensors "guide.*", "superres.*" (incl. I64 "superres.knn_index"),
  // "residual.*" (decoder, encoder, mean, std), each network's codec "<net>.strand_codec.{mean_shape,blend_shapes}"
  // and the priors' and rules' (perm/model/latent_priors.h); __metadata__ {"format": "perm-model", "version": "1",
  // "config", "frame": "blender", "units": "m", "licence", "source", "metrics"}, into which `metadata` (str -> str)
  // is merged (it overrides). weights = F16 stores the networks' parameters as half floats (half the file; buffers,
  // codecs and the KNN index stay exact); load() widens them back to F32.
  void save(const std::string& path, const std::map<std::string, std::string>& metadata = {},
            DType weights = DType::F32) const;

  const PermConfig& config() const { return cfg_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  void set_metadata(const std::map<std::string, std::string>& m) { metadata_ = m; }
  // The 64-coefficient codec (K = 64): the residual network's copy.
  // Python: returned as a copy.
  const StrandCodec& codec() const { return codec_; }
  const StrandCodec& guide_codec() const { return guide_codec_; }  // K = 10
  // Trainable parameters of (G, F, D + E).
  std::array<int64_t, 3> parameter_counts() const;

  // Guide roots: ray casts the guide texels on `head` (the model's or another) from the model's centroid (§5.5).
  // Required before generate(); a ray that misses the head leaves its guide strand at the centroid (reported by
  // guide_misses()).
  void set_head(const Head& head);
  size_t guide_misses() const { return guide_misses_; }
  // #g²*3 guide roots (our frame) after set_head(); empty before.
  const std::vector<float>& guide_roots() const { return guide_roots_; }

  // ---- latents (perm_sampling.cpp) ----
  // The priors the latents are drawn from and the rules that redraw them (none: as published).
  const LatentPriors& priors() const { return priors_; }
  LatentPriors& priors() { return priors_; }
  // z (n, z_dim) -> w (n, w_dim), float32, through the mapping network (no truncation).
  nn::Tensor map(const nn::Tensor& z);
  // θ_avg: W+ (theta_ws, w_dim), w_avg repeated; β_avg = the encoder's w_avg repeated (beta_ws, w_dim).
  nn::Tensor theta_avg() const;
  // W+ (beta_ws, w_dim).
  nn::Tensor beta_avg() const;
  // θ in W+ by seed: z ~ N(0, I) (our Rng, stream "theta") through the mapping, truncation psi on ws [0, cutoff);
  // or the model's θ prior's point for the same z when it has one. Redrawn from the same stream under the θ
  // rejection rule (needs set_head()).
  nn::Tensor sample_theta(uint64_t seed, float psi = 1.f);
  // β by seed: w ~ N(0, I) (stream "beta"), or the β prior's point for the same draw, repeated to [beta_ws,
  // w_dim]; never redrawn.
  //
  // Python PermModel.sample_beta: beta in W+ by seed: w ~ N(0, I), or the model's beta prior when it has one. With
  // theta and a beta rejection rule (beta_rejection()), redrawn while it spoils theta's haircut.
  nn::Tensor sample_beta(uint64_t seed);
  // β by seed for the haircut θ: sample_beta(seed) without a β rejection rule, else redrawn under it. Needs
  // set_head() when the model has the rule. Runs M at the rule's roots: generate()'s last output is then that.
  // With β centres (latent_priors.h) every draw is near the β of θ's nearest θ prior centre instead.
  nn::Tensor sample_beta(uint64_t seed, const nn::Tensor& theta);
  // Draws the last sample_theta made (1 without a rejection rule).
  int last_theta_draws() const { return last_theta_draws_; }
  // Draws the last sample_beta made (1 without a rejection rule).
  int last_beta_draws() const { return last_beta_draws_; }
  // The share of θ's hair guides (W or W+; mask >= 0.5) with a point deeper than margin (m) inside the head (0
  // without hair guides): what the θ rule judges. Needs set_head(). Runs G (and leaves generate()'s cache to rerun it).
  double guide_penetration_share(const nn::Tensor& theta, float margin = 0.002f);
  // The share of the hair strands of M(θ, β) at the rule's roots (the guide roots that hit the head) that are spoilt
  // by `rule`'s limits: short, inside the head, flung out or (max_curvature > 0, 1/m) kinked (its max_share and
  // max_tries are not used): what the β rule judges. Needs set_head().
  double hair_artefact_share(const nn::Tensor& theta, const nn::Tensor& beta, const BetaRejection& rule);
  // (θ, β), both W+. shared_draw = the official behaviour (§9.1): one numpy RandomState(seed).randn(z_dim) vector
  // used as z for θ and as w for β (the priors are bypassed).
  std::pair<nn::Tensor, nn::Tensor> sample(uint64_t seed, float psi = 1.f, bool shared_draw = false);
  // θ given as W [w_dim] or W+ [theta_ws, w_dim] -> W+ (copy); same for β. Validates shape and finiteness.
  nn::Tensor theta_wplus(const nn::Tensor& theta) const;
  nn::Tensor beta_wplus(const nn::Tensor& beta) const;
  // β (W+) from a residual texture (54 coefficients) and its mask in [0,1] through the VAE encoder (its mean μ, no
  // sampling).
  // C++: residual [1,54,R,R], mask [1,1,R,R] -> [beta_ws, w_dim].
  // Python: residual float32 (54, R, R), mask (R, R) -> (beta_ws, w_dim).
  nn::Tensor encode_beta(const nn::Tensor& residual, const nn::Tensor& mask);

  // ---- M(θ, β, R) (perm.cpp) ----

  // M(θ, β, roots) -> PermOutput. theta, beta: W or W+ (see above); roots in our frame. filter drops strands on bald
  // texels (guide mask < mask_threshold) and strands shorter than min_length metres. Cached per stage (see the file
  // comment).
  // C++: roots #n*3 floats; returns last_output(), which the next call overwrites.
  // Python: roots float32 (N, 3). The result's strands are its own (no copy is made, and later calls never change
  // them); once the result and every view of its arrays are dropped, the buffer is reused by a later call.
  // timings: ms of the stages this call ran, 'output' (handing the result over) and 'total' (the whole call, from
  // entry to exit of the binding).
  const PermOutput& generate(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                             const FilterOptions& filter = {});
  const PermOutput& last_output() const { return out_; }
  // Moves the last output's strands out without a copy (front ends hand them to their caller):
  // last_output().strands is empty afterwards; kept, report, textures and timings stay, so backward() still
  // works.
  Strands take_strands();
  // `storage` (e.g. the strands of an earlier result nobody holds any more) becomes the buffer the next
  // generate() decodes into when it holds more than the one the model has: its pages are reused instead of
  // fresh ones (a page fault each, ~1 s per 100 MB on the dev VMs). Its contents are overwritten. Returns the
  // buffer not kept (`storage` itself, or the smaller one it replaces), for the caller to keep or free.
  Strands reuse_strands(Strands storage);
  // The narrow call for front ends: M(θ, β, R), one strand per root in root order (a fixed topology: strands the
  // filter drops collapse onto their root), every kept strand arc-length resampled from 100 to `points` points
  // (2..1000; 100: as decoded). coeffs < 64 smooths: the kept strands are decoded from their first `coeffs`
  // coefficients. The same caches as generate(), whose last_output() it leaves behind.
  // C++: writes #n*points*3 floats into `out`; returns the filter report.
  // Python: returns (points float32 (N, points, 3), report, timings). Without out: a new array that belongs to the
  // caller (later calls never write into it; its buffer is reused once it is dropped). out: a writeable C-contiguous
  // float32 array of shape (N, points, 3) or (N * points, 3) written in place and returned as given (ValueError
  // naming what does not fit). timings: the model's stages, 'points' (smoothing, resampling), 'output' (inputs and
  // the output buffer) and 'total'.
  FilterReport generate_points(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                               int points, float* out, const FilterOptions& filter = {}, int coeffs = kMaxCoeffs);
  // Texel (row*R + col) of every root of the last generate(), #n.
  const std::vector<int32_t>& root_texels() const { return texels_; }
  // Gradients through the last generate(): grad_points = d loss / d strand points of the kept strands of the last
  // output (the roots are constants); grad_texture (optional, may be empty) = d loss / d texture. Returns
  // (d loss / d θ, d loss / d β), both W+. A stage that the last generate() ran without grad mode is first rerun in
  // grad mode on its cached inputs (the same bits), so backward() is always correct; with set_grad_enabled(true)
  // nothing is rerun. The networks' parameter gradients are not computed (nn::NoParamGrads): Parameter::grad stays
  // as it was.
  // C++: grad_points: one row of 100*3 floats per kept strand; grad_texture [1,64,R,R].
  // Python: grad_points float32 (K, 100, 3); grad_texture (64, R, R).
  std::pair<nn::Tensor, nn::Tensor> backward(const float* grad_points, const nn::Tensor& grad_texture = {});
  // Whether generate() keeps what backward() needs (default off: inference keeps no activations; a stage
  // cached without them is rerun by backward()). Turn it on around a loop of generate() + backward().
  void set_grad_enabled(bool on) { grad_enabled_ = on; }
  // Whether generate() keeps what backward() needs (default False: inference keeps no activations, and backward()
  // first reruns the cached stages). Set True around a loop of generate() + backward().
  bool grad_enabled() const { return grad_enabled_; }
  // Drop all cached stages (e.g. after editing weights).
  void invalidate();
  // Set whether D's inference runs in bfloat16 (see residual_bf16()); switching drops the cached β stage.
  void set_residual_bf16(bool on);
  // Whether D's inference runs in bfloat16 (default False): its direct convolutions (the 3x3 stride-1 modulated
  // ones, most of its FLOPs) round their input and weights to bfloat16 and sum in float32 where the CPU has
  // AVX512-BF16 (elsewhere float32 as always). Grad mode (fits, backward()) is always float32: backward() after a
  // bfloat16 generate() differentiates the float32 D at the same beta. What it gains and costs: docs/MODEL.md.
  bool residual_bf16() const { return residual_bf16_; }

  // Bound in Python only (native/python/src), documented here:
  // Python PermModel.random: Random weights in a named configuration ('paper', 'compact', 'tiny') or a config JSON
  // text, with a 64-coefficient codec.
  // Python PermModel.beta_rejection: None, or the rule by which sample_beta(seed, theta) redraws beta: {'max_share',
  // 'margin', 'min_length', 'max_tries', 'max_curvature', 'kink_min_reach'}. A draw is redrawn (same stream) while
  // more than max_share of the hair strands of M(theta, beta) at the guide roots are shorter than min_length (m),
  // have a point deeper than margin (m) inside the head, a segment jump or (max_curvature > 0) a mean curvature
  // above max_curvature (1/m) on a strand whose tip is kink_min_reach (m) or more from its root; after max_tries
  // draws the least spoilt is kept.
  // Python PermModel.set_beta_rejection: Reject beta draws that spoil the haircut (see beta_rejection());
  // max_share=None removes the rule. Validated (ValueError); a refused rule changes nothing.
  // Python PermModel.beta_prior: None, or (mean (w_dim,), axes (k, w_dim)): the Gaussian sample_beta draws from, w =
  // mean + z[:k] @ axes (rows: principal axes scaled by their standard deviation, largest first). A mixture prior:
  // (means (K, w_dim), axes (K, k, w_dim)), with beta_prior_weights().
  // Python PermModel.set_beta_prior: Set the beta prior: mean (w_dim,) + axes (k, w_dim), or a mixture: means (K,
  // w_dim), axes (K, k, w_dim), weights (K,). mean=None removes it (beta ~ N(0, I)). Validated; a refused prior
  // changes nothing.
  // Python PermModel.beta_prior_weights: None, or the weights (K,) of the prior's Gaussians (K = 1: one Gaussian),
  // summing to 1.
  // Python PermModel.theta_prior: None, or (mean, axes): the Gaussian sample_theta draws from instead of the
  // mapping, theta = mean + truncation * z[:k] @ axes; mean (w_dim,) with axes (k, w_dim) in W, or (theta_ws, w_dim)
  // with (k, theta_ws, w_dim) in W+; in Z (theta_prior_space() 'z'): mean (z_dim,), axes (k, z_dim) and theta =
  // mapping(mean + z[:k] @ axes) truncated as published (rows: principal axes scaled by their standard deviation,
  // largest first).
  // Python PermModel.theta_rejection: None, or the rule by which sample_theta redraws theta: {'max_share', 'margin',
  // 'max_tries', 'centre_tries', 'shrink'}. A draw is redrawn (same stream) while more than max_share of its hair
  // guides have a point deeper than margin (m) inside the head; after max_tries draws the least penetrating is kept.
  // With a kernel theta prior, centre_tries draws stay around one centre (bandwidth x shrink per redraw) before a
  // new centre is picked.
  // Python PermModel.set_theta_rejection: Reject theta draws whose guides enter the head (see theta_rejection());
  // max_share=None removes the rule. Validated (ValueError); a refused rule changes nothing.
  // Python PermModel.theta_prior_centres: None, or (centres (K,) + mean.shape, bandwidth h) of a kernel theta prior:
  // sample_theta picks a centre uniformly and draws mean + truncation * (centre - mean + h * z[:k] @ axes).
  // Python PermModel.beta_centres: None, or (centres (K, w_dim), bandwidth h): one beta per centre of the kernel
  // theta prior (in its order); sample_beta(seed, theta) draws near the beta of theta's nearest theta prior centre,
  // centre + h * z[:k] @ axes of the beta prior's Gaussian nearest that centre.
  // Python PermModel.set_beta_centres: Set the beta centres (K, w_dim), one per centre of the model's kernel theta
  // prior (in W or W+), with bandwidth h >= 0; the model needs a beta prior. centres=None removes them. Validated
  // (ValueError); a refused set changes nothing. Setting a theta prior removes them.
  // Python PermModel.theta_prior_space: None, or where the theta prior lives: 'w', 'w+' or 'z'.
  // Python PermModel.set_theta_prior: Set the theta prior (see theta_prior()); mean=None removes it (theta through
  // the mapping, as published). Validated; a refused prior changes nothing.
  // Python PermModel.guide_strands: perm.Strands (a copy): the guide strands of the last generate / generate_points
  // call's theta.
  // Python PermModel.release_buffers: Free the output buffers kept for reuse (they are kept for the next calls
  // otherwise; at most two of each kind, 120 MB each at 100k strands x 100 points).
  // Python PermModel.fit3d: Fit theta, beta (W+) to target strands (perm.Strands, 100 points each, rooted on the
  // head; our frame). progress(step, total, loss) may return False to cancel. init_theta_from_prior: start
  // theta at the kernel theta prior's centre nearest the target (perm/fit/fit3d.h), the fit's peak learning rate
  // then centre_learning_rate. Returns the best iterate (Fit3DResult; started_at_centre says which start).
  // Python PermModel.fit_image: Fit theta, beta (W+) so that M(theta, beta, roots) seen by `camera` (perm.Camera)
  // matches the hair mask (uint8 (H, W[, C]); None = the image's alpha) and the orientation map of `image` (uint8
  // (H, W[, C])). roots float32 (N, 3), metres, our frame. sdf: head penetration term; occlude: the head hides hair
  // behind it; push_out: render the strands pushed out of the head, as carry_strands shows them on a user's head
  // (perm/fit/image_fit_model.h); init_theta_from_prior: start theta at the kernel theta prior's centre whose
  // render matches best, or at theta0 / theta_avg when that matches better (then the peak learning rate is
  // centre_learning_rate). theta0/beta0: start (None = theta_avg / beta_avg). progress(step, total, terms) may
  // return False to stop. Returns a dict: theta, beta (best iterate, W+), strands (perm.Strands), points (P, 3), offsets (C+1,),
  // best, initial (loss terms), history, best_step, started_at_centre, cancelled, seconds.

 private:
  friend struct PermNetworks;  // the networks themselves, for training and tests (perm/model/perm_networks.h)
  PermModel() = default;
  void build();
  void load_file(const TensorFile& file);
  void set_codec(const StrandCodec& codec);
  void compute_guide_strands();
  nn::Tensor draw_beta(nn::Rng& rng);  // one β from the next values of rng: N(0, I) or the β prior
  nn::Tensor draw_beta_near(nn::Rng& rng, int centre);  // one β near β centre `centre` (W+)
  // One θ from rng; *centre (kernel priors): in, a centre to keep (-1: draw one); out, the centre used.
  // h_scale multiplies the kernel bandwidth. The stream advances alike either way.
  nn::Tensor draw_theta(nn::Rng& rng, float psi, int* centre = nullptr, double h_scale = 1.0);

  PermConfig cfg_;
  std::map<std::string, std::string> metadata_;
  std::unique_ptr<GuideGenerator> guide_;
  std::unique_ptr<Upsampler> superres_;
  std::unique_ptr<ResidualDecoder> residual_;
  std::unique_ptr<Encoder> encoder_;
  StrandCodec codec_, guide_codec_, superres_codec_;  // each network's own copy (K = 64, 10, 10)
  std::vector<float> guide_roots_;  // #g²*3
  size_t guide_misses_ = 0;
  LatentPriors priors_;
  int last_theta_draws_ = 0, last_beta_draws_ = 0;
  std::vector<float> rule_roots_;  // #*3: the guide roots that hit the head (hair_artefact_share's roots)
  std::shared_ptr<const SdfGridOnDemand> head_sdf_;  // the set_head head's SDF grid (θ rejection; built on first use)

  // caches
  nn::Tensor theta_, beta_;        // W+ inputs of the cached stages
  std::vector<float> roots_;
  bool have_theta_ = false, have_beta_ = false, have_roots_ = false;
  bool grad_enabled_ = false;
  bool residual_bf16_ = false;
  bool theta_saved_ = false, beta_saved_ = false;  // the cached θ / β stage ran in grad mode (backward-ready)
  nn::Tensor low_, high_;          // [1,10,R,R], [1,54,R,R]
  std::vector<int32_t> texels_, guide_texel_of_root_;
  std::vector<float> coeffs_, croots_;  // the decode's gathered coefficients and roots (scratch)
  Strands spare_strands_;               // reuse_strands()' storage for the next decode
  std::vector<float> smooth_coeffs_, smooth_roots_, smoothed_;  // generate_points()' smoothing (scratch)
  std::vector<int32_t> strand_of_;                              // generate_points(): root -> kept strand
  PermOutput out_;
};

// set_grad_enabled(on) for a scope (a fit's loop of generate() + backward()), then the previous setting.
class PermGradScope {
 public:
  explicit PermGradScope(PermModel& m, bool on = true) : m_(m), prev_(m.grad_enabled()) { m.set_grad_enabled(on); }
  ~PermGradScope() { m_.set_grad_enabled(prev_); }
  PermGradScope(const PermGradScope&) = delete;
  PermGradScope& operator=(const PermGradScope&) = delete;
 private:
  PermModel& m_;
  bool prev_;
};

// numpy's legacy np.random.RandomState(seed).randn(n) (MT19937 + the polar Gaussian), float64, bit-exact: the
// official sampling draws (§9.1).
std::vector<double> legacy_randn(uint32_t seed, size_t n);

}  // namespace perm::model
