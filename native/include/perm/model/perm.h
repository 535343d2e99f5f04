// The assembled Perm model M(θ, β, R) (PERM_REFERENCE §6): guide generator G(θ) -> upsampler F -> low-rank
// texture [10,R,R] ⊕ residual decoder D(β) [54,R,R] -> 64-channel texture -> nearest texel of every root ->
// codec decode (K = 64) -> strands. Plus the model file format, the configurations and latent sampling.
//
// Frame: everything in and out is ours (metres, Blender: +Z up, face -Y). The model's scalp map (centroid +
// scalp bounds, perm/scalp.h) sends roots to texels; the guide roots are ray cast on the head given at load.
// Latents: θ in W+ [theta_ws, w_dim] (or Z [z_dim] through sample/map), β in W+ [beta_ws, w_dim].
//
// Caching (what slider drags rely on): generate() keeps the inputs of the last call and reruns a stage only
// when its inputs changed bit for bit — θ: G, F; β: D; roots: the texel lookup; any: the decode.
// Gradients: backward() after generate() gives d loss / d θ and d loss / d β (both W+) from d loss / d strand
// points (and optionally d loss / d texture), through the same cached forward.
// Not thread-safe: one call at a time per PermModel (the Python wrapper holds a lock).
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "perm/codec.h"
#include "perm/model/encoder.h"
#include "perm/model/stylegan.h"
#include "perm/model/unet.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "perm/strands.h"

namespace perm {
class Head;
struct SdfGrid;
class SdfGridOnDemand;
struct TensorFile;
}

namespace perm::model {

// All sizes of a Perm model + its scalp map. Channel counts are fixed by the codec split: the guide texture
// has kGuideCoeffs = 10 channels, the residual kResidualCoeffs = 54, the full texture 64.
struct PermConfig {
  std::string name = "custom";   // "paper", "compact", "tiny" or "custom"
  StyleGanConfig guide;          // G: mapping + synthesis at the guide resolution, img_channels 10
  UpsamplerConfig superres;      // F: guide_resolution = guide.img_resolution, resolution = residual's
  StyleGanConfig residual;       // D: mapping_layers 0, img_channels 54, img_resolution = texture resolution
  EncoderConfig encoder;         // E: in_channels 55, w_dim = residual.w_dim
  std::array<float, 3> centroid{0.f, 0.f, 0.f};  // scalp map centroid (our frame, metres)
  ScalpBounds bounds;            // scalp bounds of the spherical map
  int truncation_cutoff = -1;    // θ truncation applies to ws [0, cutoff) (-1: all)

  int texture_resolution() const { return residual.img_resolution; }
  int guide_resolution() const { return guide.img_resolution; }
  int theta_ws() const { return guide.num_ws(); }
  int beta_ws() const { return residual.num_ws(); }
  // Throws std::invalid_argument naming `what` and the inconsistent field.
  void validate(const std::string& what = "PermConfig") const;
  std::string to_json() const;  // the "config" metadata entry of a model file
  static PermConfig from_json(const std::string& text, const std::string& what = "config");
};

// The published sizes (parameter counts 26,267,066 / 17,268,430 / 55,061,694), with the official head's
// scalp map converted to our frame (centroid (0, 0.047434865, 0) m, bounds 0.1870/0.8018/0.4011/0.8047).
PermConfig paper_config();
// Our shipped default: the same architecture, guide 32², texture 128², narrower channels (sized for a full M
// at 10k roots in <= 100 ms on 2 cores). Scalp map: pass our head's (Head::centroid/scalp_bounds).
PermConfig compact_config();
// Very small (guide 8², texture 32², w_dim 32): tests and CI training runs.
PermConfig tiny_config();
// A lower bound of a configuration's parameter count (its 3x3 conv weights and the encoder FC), computed
// without building anything: the loader refuses files too small for their configuration before allocating.
double min_parameter_count(const PermConfig& c);
// By name ("paper", "compact", "tiny"); std::invalid_argument otherwise.
PermConfig config_by_name(const std::string& name);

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

struct PermOutput {
  Strands strands;                  // kept strands, 100 points each, our frame
  std::vector<int32_t> kept;        // index into the roots of every strand in `strands`
  Strands guide_strands;            // guide_resolution² strands at the guide roots (K = 10 decode)
  nn::Tensor texture;               // [1,64,R,R] full coefficient texture
  nn::Tensor guide_texture;         // [1,10,g,g]
  nn::Tensor mask;                  // [1,1,g,g] guide mask in (-0.001, 1.001)
  FilterReport report;
  std::map<std::string, double> timings_ms;  // stage -> milliseconds of this call ("guide", "superres", ...)
  // This call ran θ's networks (G, F) and β's (D) side by side, one thread each (2–3 OpenMP threads and both
  // latents changed); "guide" + "superres" then overlap "residual" in time. The floats are the same either way.
  bool branches_concurrent = false;
};

// Most components of a mixture β prior (PermModel::set_beta_prior_mixture).
inline constexpr int kMaxBetaPriorMixture = 256;
// Most centres of a kernel θ prior (PermModel::set_theta_prior).
inline constexpr int kMaxThetaPriorCentres = 4096;

class PermModel {
 public:
  // Zero weights, identity codecs are not valid: call init() (random) or load().
  explicit PermModel(const PermConfig& cfg);
  ~PermModel();
  PermModel(PermModel&&) noexcept;
  PermModel& operator=(PermModel&&) noexcept;

  // Random weights (the networks' own initialisers, deterministic in seed, with the coefficient outputs
  // scaled by 1e-3 so an untrained model grows near-mean strands) and the given codec (K = 64; the guide
  // networks use its first 10 rows).
  void init(uint64_t seed, const StrandCodec& codec);
  // Model file (safetensors, see save()). Validates metadata, configuration and every tensor (name, dtype,
  // shape) before changing anything; errors name the file and the first mismatch.
  static PermModel load(const std::string& path);
  static PermModel load_memory(const uint8_t* bytes, size_t size, const std::string& source);
  // Tensors "guide.*", "superres.*" (incl. I64 "superres.knn_index"), "residual.*" (decoder, encoder, mean,
  // std) and each network's codec "<net>.strand_codec.{mean_shape,blend_shapes}"; __metadata__ {"format":
  // "perm-model", "version": "1", "config", "frame": "blender", "units": "m", "licence", "source", "metrics"}
  // + `metadata` (overrides). Atomic write. weights = F16 stores the networks' parameters as half floats (half
  // the file; buffers, codecs and the KNN index stay exact); load() widens them back to F32.
  void save(const std::string& path, const std::map<std::string, std::string>& metadata = {},
            DType weights = DType::F32) const;

  // Guide roots: the guide texels ray cast on `head` from the model's centroid (§5.5). Required before
  // generate(); a ray that misses the head leaves its guide strand at the centroid (reported by guide_misses()).
  void set_head(const Head& head);
  size_t guide_misses() const { return guide_misses_; }
  // #g²*3 guide roots (our frame) after set_head(); empty before.
  const std::vector<float>& guide_roots() const { return guide_roots_; }

  const PermConfig& config() const { return cfg_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  void set_metadata(const std::map<std::string, std::string>& m) { metadata_ = m; }
  const StrandCodec& codec() const { return codec_; }         // K = 64 (the residual network's copy)
  const StrandCodec& guide_codec() const { return guide_codec_; }  // K = 10

  // ---- latents ----
  // z [n, z_dim] -> w [n, w_dim] (no truncation).
  nn::Tensor map(const nn::Tensor& z);
  // θ_avg = w_avg repeated [theta_ws, w_dim]; β_avg = encoder w_avg repeated [beta_ws, w_dim].
  nn::Tensor theta_avg() const;
  nn::Tensor beta_avg() const;
  // θ by seed: z ~ N(0, I) (our Rng, stream "theta") -> mapping -> truncation psi on ws [0, cutoff). With a θ
  // prior (below), the same z gives θ = mean + ψ·Σ_i z_i axes_i instead.
  nn::Tensor sample_theta(uint64_t seed, float psi = 1.f);
  // β by seed: w ~ N(0, I) (stream "beta"), repeated to [beta_ws, w_dim]. With a β prior (below), the same
  // draw z gives w = mean + Σ_i z_i · axes_i instead.
  nn::Tensor sample_beta(uint64_t seed);
  // The β prior (ours, not in the paper): a Gaussian fitted to the encoder's aggregate posterior over the
  // training styles (fit_beta_prior, perm/train/trainers.h), because with KL weight 1e-4 that posterior is a
  // low-dimensional cloud far from N(0, I): N(0, I) draws put most of their energy where the decoder does not
  // look, and decode to nearly one curl. mean [w_dim]; axes [k, w_dim] (1 <= k <= w_dim), row i = √λ_i · v_i,
  // the principal axes by decreasing variance. Stored in the model file as "residual.beta_prior.{mean,axes}"
  // (F32) when set; files without them (the official checkpoints) sample N(0, I) exactly as published.
  // sample(seed, psi, shared_draw = true) bypasses it (the official draw).
  //
  // A mixture prior (set_beta_prior_mixture; ours too, after the ex-post Gaussian mixtures of Ghosh et al. 2020):
  // K Gaussians of that form with weights, because the aggregate posterior is clustered (curly and straight
  // styles apart) and one Gaussian puts mass between the clusters. sample_beta picks component c with
  // probability weight_c from one more value of the same stream, then w = mean_c + Σ_i z_i axes_c,i. Stored as
  // mean [K, w_dim], axes [K, k, w_dim] and "residual.beta_prior.weights" [K] (2 <= K <= kMaxBetaPriorMixture).
  bool has_beta_prior() const { return !beta_prior_mean_.empty(); }
  const std::vector<float>& beta_prior_mean() const { return beta_prior_mean_; }  // row-major [K, w_dim]
  const std::vector<float>& beta_prior_axes() const { return beta_prior_axes_; }  // row-major [K, k, w_dim]
  const std::vector<float>& beta_prior_weights() const { return beta_prior_weights_; }  // [K], sum 1
  int beta_prior_components() const;  // k: the axes of each component (0 without a prior)
  int beta_prior_mixture_size() const { return int(beta_prior_weights_.size()); }  // K (0 without a prior)
  // Validates sizes and finiteness (std::invalid_argument). Empty mean and axes: remove the prior.
  void set_beta_prior(const std::vector<float>& mean, const std::vector<float>& axes);
  // weights [K] (finite, > 0; normalised to sum 1), means [K, w_dim], axes [K, k, w_dim]. K = 1 is
  // set_beta_prior. All three empty: remove the prior. A refused prior changes nothing.
  void set_beta_prior_mixture(const std::vector<float>& weights, const std::vector<float>& means,
                              const std::vector<float>& axes);
  // The θ prior (ours, not in the paper): a Gaussian in W (mean [w_dim], axes [k, w_dim]), W+ (mean
  // [theta_ws, w_dim], axes [k, theta_ws, w_dim]) or Z (mean [z_dim], axes [k, z_dim]; in_z) fitted to
  // inversions of training styles' guides (fit_theta_prior, perm/train/trainers.h), for models whose mapping
  // network covers only part of the haircuts its synthesis network can make. With it, sample_theta's draw u
  // gives θ = mean + ψ·Σ_i u_i axes_i (ψ on ws [0, truncation_cutoff), 1 elsewhere) in W / W+, or θ =
  // mapping(mean + Σ_i u_i axes_i) truncated by ψ as published in Z; 1 <= k <= z_dim. Stored as
  // "guide.theta_prior.{mean,axes}" (W, W+) or "guide.theta_prior.{z_mean,z_axes}" (Z), F32; files without
  // them sample through the mapping exactly as published.
  bool has_theta_prior() const { return !theta_prior_mean_.empty(); }
  const std::vector<float>& theta_prior_mean() const { return theta_prior_mean_; }  // [w_dim] or [theta_ws*w_dim]
  const std::vector<float>& theta_prior_axes() const { return theta_prior_axes_; }  // [k, mean size]
  int theta_prior_components() const;  // k (0 without a prior)
  bool theta_prior_in_wplus() const;   // its mean holds one w per layer (false: one w for all, or Z; no prior: false)
  bool theta_prior_in_z() const { return has_theta_prior() && theta_prior_z_; }
  //
  // A kernel θ prior (ours too): the Gaussian's axes shrunk by a bandwidth h around K centres (the inverted
  // styles themselves), because one Gaussian over the inversions mixes codes G never saw together and many of
  // its draws put hair through the head. sample_theta picks centre c uniformly from one more value of the same
  // stream and draws mean + ψ·(centre_c − mean + h·Σ_i u_i axes_i) (W / W+), or mapping(centre_c + h·Σ_i u_i
  // axes_i) (Z). Stored as "guide.theta_prior.centres" [K, mean shape] ("guide.theta_prior.z_centres" in Z)
  // and "guide.theta_prior.bandwidth" [1].
  bool has_theta_prior_centres() const { return !theta_prior_centres_.empty(); }
  const std::vector<float>& theta_prior_centres() const { return theta_prior_centres_; }  // [K, mean size]
  int theta_prior_kernels() const;  // K (0 without centres)
  float theta_prior_bandwidth() const { return theta_prior_bandwidth_; }  // h (1 without centres)
  // Validates sizes and finiteness (std::invalid_argument); a refused prior changes nothing. Both empty: remove.
  // centres: empty (one Gaussian) or [K, mean size] with 2 <= K <= kMaxThetaPriorCentres, bandwidth > 0.
  void set_theta_prior(const std::vector<float>& mean, const std::vector<float>& axes, bool in_z = false,
                       const std::vector<float>& centres = {}, float bandwidth = 1.f);

  // Rejection of θ draws whose guides enter the head (ours, not in the paper): sample_theta redraws from the
  // same stream while more than max_share of the hair guides (mask >= 0.5) have a non-root point deeper than
  // margin (m) inside the head given to set_head (its SDF grid); after max_tries draws it returns the draw with
  // the smallest share. The first draw is the unrejected one, so a draw that passes is unchanged. It applies
  // to every source of θ (the mapping and a θ prior), because a Gaussian θ prior mixes codes G never saw and
  // some of them grow hair through the scalp. Stored as "guide.theta_rejection" F32 [5] = {max_share, margin,
  // max_tries, centre_tries, shrink} ([3] without the last two: 1, 1); files without it (the official
  // checkpoints) never reject.
  //
  // With a kernel θ prior a redraw can keep the last centre: `centre_tries` draws in all around one centre, the
  // bandwidth times shrink^j on its j-th redraw, then a new centre. A new centre on every redraw (centre_tries 1)
  // favours the centres whose draws pass most often, which are short haircuts (long hair lies on the scalp);
  // staying keeps every centre's share of the samples. Without a kernel prior the two fields do nothing.
  struct ThetaRejection {
    float max_share = 0.02f;  // in [0, 1)
    float margin = 0.002f;    // m, in [0, 0.05]
    int max_tries = 32;       // in [1, 1000]
    int centre_tries = 1;     // in [1, max_tries]
    float shrink = 1.f;       // in (0, 1]
  };
  bool has_theta_rejection() const { return theta_rejection_on_; }
  const ThetaRejection& theta_rejection() const { return theta_rejection_; }
  // Validates the ranges above (std::invalid_argument; a refused rule changes nothing). nullptr: remove.
  void set_theta_rejection(const ThetaRejection* rule);
  static void validate_theta_rejection(const ThetaRejection& rule);
  // The share of θ's hair guides (W or W+) with a point deeper than margin inside the head (0 without hair
  // guides). Needs set_head(). Runs G (and leaves generate()'s cache to rerun it).
  double guide_penetration_share(const nn::Tensor& theta, float margin = 0.002f);
  // Draws the last sample_theta made (1 without rejection).
  int last_theta_draws() const { return last_theta_draws_; }

  // Rejection of β draws that spoil a haircut (ours, not in the paper). θ and β are drawn independently, and
  // D never sees the haircut, so a β's curls put on a shorter or flatter haircut than its own can coil into
  // the head, collapse strands or fling them out (docs/TRAINING_NETS.md, "Session 9"). A mixture β prior
  // makes β matter (curl transfer moves the curls) but a tenth of its samples then carry most of the
  // artefacts (session 14). sample_beta(seed, θ) redraws β from the same stream while more than max_share of
  // the hair strands of M(θ, β) at the rule's roots (the guide roots on the head; mask >= 0.5) have an
  // artefact: shorter than min_length (m), a non-root point deeper than margin (m) inside the head given to
  // set_head, a segment longer than 5x the strand's mean segment and 2 mm (perm eval's flyaway jump), or, when
  // max_curvature > 0, kinked: a mean curvature (perm::curvature over the interior points, 1/m) above it, on
  // a strand whose tip is at least kink_min_reach (m) from its root (0: every strand). The reach spares buzz
  // cuts, whose only alternative to tight curls is strands under min_length.
  // After max_tries draws it returns the draw with the smallest share. The first draw is sample_beta(seed), so
  // a draw that passes is unchanged and a seed still names one β for a given θ and head. Stored as
  // "residual.beta_rejection" F32 [4] = {max_share, margin, min_length, max_tries}, [5] with max_curvature,
  // [6] with kink_min_reach (each written only when set, so that session 14's readers still load files
  // without them); files without
  // the tensor (the official checkpoints) never reject, and sample_beta(seed) never does.
  struct BetaRejection {
    float max_share = 0.03f;    // in [0, 1)
    float margin = 0.002f;      // m, in [0, 0.05]
    float min_length = 0.01f;   // m, in [0, 0.5]
    int max_tries = 8;          // in [1, 1000]
    float max_curvature = 0.f;  // 1/m, in [0, 1e5]; 0: kinks do not count
    float kink_min_reach = 0.f; // m, in [0, 0.5]: kinks count on strands reaching this far (root to tip)
  };
  bool has_beta_rejection() const { return beta_rejection_on_; }
  const BetaRejection& beta_rejection() const { return beta_rejection_; }
  // Validates the ranges above (std::invalid_argument; a refused rule changes nothing). nullptr: remove.
  void set_beta_rejection(const BetaRejection* rule);
  static void validate_beta_rejection(const BetaRejection& rule);
  // What `rule` counts as spoilt, in words (perm model info, set-beta-rejection and perm eval):
  // "shorter than 1.0 cm, 2.0 mm inside the head[, kinked (mean curvature above K 1/m[, reaching R cm or
  // more])] or flung out".
  static std::string describe_spoilt(const BetaRejection& rule);
  // β by seed for the haircut θ: sample_beta(seed) without a β rejection rule, else the rule above. Needs
  // set_head() when the model has the rule. Runs M at the rule's roots: generate()'s last output is then that.
  nn::Tensor sample_beta(uint64_t seed, const nn::Tensor& theta);
  // The share of the hair strands of M(θ, β) at the rule's roots with an artefact by `rule`'s limits (its
  // max_share and max_tries are not used). Needs set_head().
  double hair_artefact_share(const nn::Tensor& theta, const nn::Tensor& beta, const BetaRejection& rule);
  // Draws the last sample_beta(seed, θ) made (1 without rejection; sample_beta(seed) sets 1).
  int last_beta_draws() const { return last_beta_draws_; }

  // Both; shared_draw = the official behaviour (§9.1): one numpy RandomState(seed).randn(z_dim) vector used as
  // z for θ and as w for β.
  std::pair<nn::Tensor, nn::Tensor> sample(uint64_t seed, float psi = 1.f, bool shared_draw = false);
  // θ given as W [w_dim] or W+ [theta_ws, w_dim] -> W+ (copy); same for β. Validates shape and finiteness.
  nn::Tensor theta_wplus(const nn::Tensor& theta) const;
  nn::Tensor beta_wplus(const nn::Tensor& beta) const;
  // β from a residual texture through the encoder (μ, no sampling): residual [1,54,R,R] (coefficients),
  // mask [1,1,R,R] in [0,1] -> [beta_ws, w_dim].
  nn::Tensor encode_beta(const nn::Tensor& residual, const nn::Tensor& mask);

  // ---- M(θ, β, R) ----
  // theta, beta: W or W+ (see above). roots #n*3 (our frame). Cached per stage (see the file comment).
  const PermOutput& generate(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                             const FilterOptions& filter = {});
  const PermOutput& last_output() const { return out_; }
  // Texel (row*R + col) of every root of the last generate(), #n.
  const std::vector<int32_t>& root_texels() const { return texels_; }
  // Gradients through the last generate(): grad_points = d loss / d strand points, one row of 100*3 floats
  // per strand of the last output (kept strands only; the roots are constants); grad_texture (optional, may be
  // empty) = d loss / d texture [1,64,R,R]. Returns {d loss / d θ, d loss / d β}, both W+.
  std::pair<nn::Tensor, nn::Tensor> backward(const float* grad_points, const nn::Tensor& grad_texture = {});
  // Drop all cached stages (e.g. after editing weights).
  void invalidate();

  // Networks (training and tests use them directly).
  GuideGenerator& guide() { return *guide_; }
  Upsampler& superres() { return *superres_; }
  ResidualDecoder& residual() { return *residual_; }
  Encoder& encoder() { return *encoder_; }
  // Σ trainable parameters of G, F, D+E.
  std::array<int64_t, 3> parameter_counts();

 private:
  PermModel() = default;
  void build();
  void load_file(const TensorFile& file);
  void set_codec(const StrandCodec& codec);
  void compute_guide_strands();

  PermConfig cfg_;
  std::map<std::string, std::string> metadata_;
  std::unique_ptr<GuideGenerator> guide_;
  std::unique_ptr<Upsampler> superres_;
  std::unique_ptr<ResidualDecoder> residual_;
  std::unique_ptr<Encoder> encoder_;
  StrandCodec codec_, guide_codec_, superres_codec_;  // each network's own copy (K = 64, 10, 10)
  std::vector<float> guide_roots_;  // #g²*3
  size_t guide_misses_ = 0;
  std::vector<float> beta_prior_mean_, beta_prior_axes_, beta_prior_weights_;  // [K, w_dim], [K, k, w_dim], [K]; empty: N(0, I)
  std::vector<float> theta_prior_mean_, theta_prior_axes_;  // [w_dim], [theta_ws*w_dim] or [z_dim]; [k, that]; empty: mapping
  std::vector<float> theta_prior_centres_;  // [K, mean size]; empty: one Gaussian
  float theta_prior_bandwidth_ = 1.f;
  bool theta_prior_z_ = false;
  ThetaRejection theta_rejection_;
  bool theta_rejection_on_ = false;
  int last_theta_draws_ = 0;
  BetaRejection beta_rejection_;
  bool beta_rejection_on_ = false;
  int last_beta_draws_ = 0;
  std::vector<float> rule_roots_;  // #*3: the guide roots that hit the head (hair_artefact_share's roots)
  nn::Tensor draw_beta(nn::Rng& rng);  // one β from the next values of rng: N(0, I) or the β prior
  std::shared_ptr<const SdfGridOnDemand> head_sdf_;  // the set_head head's SDF grid (θ rejection; built on first use)
  // One θ from rng; *centre (kernel priors): in, a centre to keep (-1: draw one); out, the centre used.
  // h_scale multiplies the kernel bandwidth. The stream advances alike either way.
  nn::Tensor draw_theta(nn::Rng& rng, float psi, int* centre = nullptr, double h_scale = 1.0);

  // caches
  nn::Tensor theta_, beta_;        // W+ inputs of the cached stages
  std::vector<float> roots_;
  bool have_theta_ = false, have_beta_ = false, have_roots_ = false;
  nn::Tensor low_, high_;          // [1,10,R,R], [1,54,R,R]
  std::vector<int32_t> texels_, guide_texel_of_root_;
  PermOutput out_;
  std::vector<float> relative_;    // kept strands' root-relative points (for short-strand filtering)
};

// numpy's legacy np.random.RandomState(seed).randn(n) (MT19937 + the polar Gaussian), float64, bit-exact:
// the official sampling draws (§9.1).
std::vector<double> legacy_randn(uint32_t seed, size_t n);

}  // namespace perm::model
