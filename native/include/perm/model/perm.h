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

class GuideGenerator;
class Upsampler;
class ResidualDecoder;
class Encoder;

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
  // Model file (safetensors, see save()). Validates metadata, configuration and every tensor (name, dtype,
  // shape) before changing anything; errors name the file and the first mismatch.
  static PermModel load(const std::string& path);
  static PermModel load_memory(const uint8_t* bytes, size_t size, const std::string& source);
  // Tensors "guide.*", "superres.*" (incl. I64 "superres.knn_index"), "residual.*" (decoder, encoder, mean,
  // std), each network's codec "<net>.strand_codec.{mean_shape,blend_shapes}" and the priors' and rules'
  // (perm/model/latent_priors.h); __metadata__ {"format": "perm-model", "version": "1", "config", "frame":
  // "blender", "units": "m", "licence", "source", "metrics"} + `metadata` (overrides). Atomic write. weights =
  // F16 stores the networks' parameters as half floats (half the file; buffers, codecs and the KNN index stay
  // exact); load() widens them back to F32.
  void save(const std::string& path, const std::map<std::string, std::string>& metadata = {},
            DType weights = DType::F32) const;

  const PermConfig& config() const { return cfg_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  void set_metadata(const std::map<std::string, std::string>& m) { metadata_ = m; }
  const StrandCodec& codec() const { return codec_; }         // K = 64 (the residual network's copy)
  const StrandCodec& guide_codec() const { return guide_codec_; }  // K = 10
  // Σ trainable parameters of G, F, D+E.
  std::array<int64_t, 3> parameter_counts() const;

  // Guide roots: the guide texels ray cast on `head` from the model's centroid (§5.5). Required before
  // generate(); a ray that misses the head leaves its guide strand at the centroid (reported by guide_misses()).
  void set_head(const Head& head);
  size_t guide_misses() const { return guide_misses_; }
  // #g²*3 guide roots (our frame) after set_head(); empty before.
  const std::vector<float>& guide_roots() const { return guide_roots_; }

  // ---- latents (perm_sampling.cpp) ----
  // The priors the latents are drawn from and the rules that redraw them (none: as published).
  const LatentPriors& priors() const { return priors_; }
  LatentPriors& priors() { return priors_; }
  // z [n, z_dim] -> w [n, w_dim] (no truncation).
  nn::Tensor map(const nn::Tensor& z);
  // θ_avg = w_avg repeated [theta_ws, w_dim]; β_avg = encoder w_avg repeated [beta_ws, w_dim].
  nn::Tensor theta_avg() const;
  nn::Tensor beta_avg() const;
  // θ by seed: z ~ N(0, I) (our Rng, stream "theta") -> mapping -> truncation psi on ws [0, cutoff), or the θ
  // prior's point for the same z; redrawn from the same stream under the θ rejection rule (needs set_head()).
  nn::Tensor sample_theta(uint64_t seed, float psi = 1.f);
  // β by seed: w ~ N(0, I) (stream "beta"), or the β prior's point for the same draw, repeated to [beta_ws,
  // w_dim]; never redrawn.
  nn::Tensor sample_beta(uint64_t seed);
  // β by seed for the haircut θ: sample_beta(seed) without a β rejection rule, else redrawn under it. Needs
  // set_head() when the model has the rule. Runs M at the rule's roots: generate()'s last output is then that.
  nn::Tensor sample_beta(uint64_t seed, const nn::Tensor& theta);
  // Draws the last sample_theta / sample_beta made (1 without rejection).
  int last_theta_draws() const { return last_theta_draws_; }
  int last_beta_draws() const { return last_beta_draws_; }
  // The share of θ's hair guides (W or W+) with a point deeper than margin inside the head (0 without hair
  // guides): what the θ rule judges. Needs set_head(). Runs G (and leaves generate()'s cache to rerun it).
  double guide_penetration_share(const nn::Tensor& theta, float margin = 0.002f);
  // The share of the hair strands of M(θ, β) at the rule's roots (the guide roots that hit the head) that are
  // spoilt by `rule`'s limits (its max_share and max_tries are not used): what the β rule judges. Needs set_head().
  double hair_artefact_share(const nn::Tensor& theta, const nn::Tensor& beta, const BetaRejection& rule);
  // Both; shared_draw = the official behaviour (§9.1): one numpy RandomState(seed).randn(z_dim) vector used as
  // z for θ and as w for β (the priors are bypassed).
  std::pair<nn::Tensor, nn::Tensor> sample(uint64_t seed, float psi = 1.f, bool shared_draw = false);
  // θ given as W [w_dim] or W+ [theta_ws, w_dim] -> W+ (copy); same for β. Validates shape and finiteness.
  nn::Tensor theta_wplus(const nn::Tensor& theta) const;
  nn::Tensor beta_wplus(const nn::Tensor& beta) const;
  // β from a residual texture through the encoder (μ, no sampling): residual [1,54,R,R] (coefficients),
  // mask [1,1,R,R] in [0,1] -> [beta_ws, w_dim].
  nn::Tensor encode_beta(const nn::Tensor& residual, const nn::Tensor& mask);

  // ---- M(θ, β, R) (perm.cpp) ----
  // theta, beta: W or W+ (see above). roots #n*3 (our frame). Cached per stage (see the file comment).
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
  // The narrow call for front ends: M(θ, β, R) as #n*points*3 floats written into `out`, one strand per root
  // in root order (a fixed topology: strands the filter drops collapse onto their root), every kept strand
  // arc-length resampled from 100 to `points` points (2..1000; 100: as decoded). coeffs < 64 smooths: the
  // kept strands are decoded from their first `coeffs` coefficients. The same caches as generate(), whose
  // last_output() it leaves behind. Returns the filter report.
  FilterReport generate_points(const nn::Tensor& theta, const nn::Tensor& beta, const float* roots, size_t n,
                               int points, float* out, const FilterOptions& filter = {}, int coeffs = kMaxCoeffs);
  // Texel (row*R + col) of every root of the last generate(), #n.
  const std::vector<int32_t>& root_texels() const { return texels_; }
  // Gradients through the last generate(): grad_points = d loss / d strand points, one row of 100*3 floats
  // per strand of the last output (kept strands only; the roots are constants); grad_texture (optional, may be
  // empty) = d loss / d texture [1,64,R,R]. Returns {d loss / d θ, d loss / d β}, both W+.
  // A stage that the last generate() ran without grad mode is first rerun in grad mode on its cached inputs
  // (the same bits), so backward() is always correct; with set_grad_enabled(true) nothing is rerun. The
  // networks' parameter gradients are not computed (nn::NoParamGrads): Parameter::grad stays as it was.
  std::pair<nn::Tensor, nn::Tensor> backward(const float* grad_points, const nn::Tensor& grad_texture = {});
  // Whether generate() keeps what backward() needs (default off: inference keeps no activations; a stage
  // cached without them is rerun by backward()). Turn it on around a loop of generate() + backward().
  void set_grad_enabled(bool on) { grad_enabled_ = on; }
  bool grad_enabled() const { return grad_enabled_; }
  // Drop all cached stages (e.g. after editing weights).
  void invalidate();

 private:
  friend struct PermNetworks;  // the networks themselves, for training and tests (perm/model/perm_networks.h)
  PermModel() = default;
  void build();
  void load_file(const TensorFile& file);
  void set_codec(const StrandCodec& codec);
  void compute_guide_strands();
  nn::Tensor draw_beta(nn::Rng& rng);  // one β from the next values of rng: N(0, I) or the β prior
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

// numpy's legacy np.random.RandomState(seed).randn(n) (MT19937 + the polar Gaussian), float64, bit-exact:
// the official sampling draws (§9.1).
std::vector<double> legacy_randn(uint32_t seed, size_t n);

}  // namespace perm::model
