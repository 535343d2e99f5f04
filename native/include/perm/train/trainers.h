// The network trainers of Perm (PERM_REFERENCE §4, §7.1, §8): F (U-Net upsampler, supervised), the residual
// VAE (encoder E + decoder D) and G (guide StyleGAN2, non-saturating GAN with lazy R1), and the pipeline
// `perm train all` (codec -> F -> VAE -> G -> model file).
//
// Data: 64 x R x R geometry textures of the model's texture resolution (R = config.texture_resolution()),
// straight from the groom engine (no fitting) or any cache of textures; guide textures are channels 0..9 and
// the mask nearest-downsampled to g x g (texel (floor(h'R/g), floor(w'R/g)), §5.7 end).
// Units: the codec's (ours: metres). Every loss is computed on coefficients and strands scaled to centimetres
// (unit_scale, 100 for metres), so the official weights (in cm) keep their balance.
// Determinism: every random draw of step s comes from (seed, s), so a resumed run repeats an uninterrupted
// one bit for bit (same machine and thread count).
// Checkpoints (dir/<trainer>_<step>.safetensors, atomic): weights, buffers, Adam moments and step, EMA,
// discriminator; losses go to dir/<trainer>_losses.csv (one row per step), snapshots to dir/<trainer>_<step>.png.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "perm/hair.h"
#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/texture.h"
#include "perm/train/dataset.h"

namespace perm {
class Head;
class StrandCodec;
struct SdfGrid;
}  // namespace perm

namespace perm::train {

// ---- data ------------------------------------------------------------------------------------------------

// Training textures: 64 x R x R codes + R x R mask each, held in memory or read from files on demand.
class TrainingPool {
 public:
  // Every texture must have 64 channels and resolution R x R (std::invalid_argument naming the index).
  static TrainingPool from_textures(std::vector<GeometryTexture> textures);
  // Texture files of dir (list_texture_files); every file's header is read and checked up front (64
  // channels, R x R), naming the file in errors.
  static TrainingPool from_dir(const std::string& dir, int resolution);
  size_t size() const { return files_.empty() ? textures_.size() : files_.size(); }
  int resolution() const { return resolution_; }
  GeometryTexture get(size_t i) const;

 private:
  friend TrainingPool groom_pool(const std::string&, const Head&, const StrandCodec&, int, size_t,
                                 const ItemCallback&);
  std::vector<GeometryTexture> textures_;
  std::vector<std::string> files_;
  int resolution_ = 0;
};

// Groom-engine textures of `count` styles (training_seed(first + i), or held_out_seed with held_out), R x R.
std::vector<GeometryTexture> groom_textures(const Head& head, const StrandCodec& codec, int resolution,
                                            uint64_t first, size_t count, bool held_out = false);
// A pool of training styles 0..count-1 cached in dir (build_texture_pool: resumable, reused by later runs).
TrainingPool groom_pool(const std::string& dir, const Head& head, const StrandCodec& codec, int resolution,
                        size_t count, const ItemCallback& callback = nullptr);

// Per-channel mean and std (64 each) over all texels (hair and bald) of the pool's textures (at most
// max_items, evenly spaced); std 0 -> 1. As the official coeff-stats (§3.5).
struct ChannelStats {
  std::vector<float> mean, std;
};
ChannelStats channel_stats(const TrainingPool& pool, size_t max_items = 256);

// A batch of textures split as the networks want them (all NCHW float32): guide [B,10,g,g], guide_mask
// [B,1,g,g] (0/1), low [B,10,R,R], residual [B,54,R,R], mask [B,1,R,R] (0/1).
struct TextureBatch {
  nn::Tensor guide, guide_mask, low, residual, mask;
  std::vector<GeometryTexture> items;
};
TextureBatch make_batch(const TrainingPool& pool, const std::vector<size_t>& indices, int guide_resolution);
// The deterministic item indices of step `step` (with replacement).
std::vector<size_t> batch_indices(uint64_t seed, uint64_t step, size_t batch, size_t pool_size);

// Data-dependent start for freshly initialised networks (call after PermModel::init, not on trained ones):
// G's PCA head emits the pool's per-channel mean and std of channels 0..9 (its coefficient rows scaled by std,
// biases = mean), and F's output convolution starts at the plain average of the 4 nearest guide texels
// (blend weights 1/4, corrections ~0). Without it, in metres, both start tens of centimetres off and the GAN's
// discriminator wins at once. The residual decoder's PCA head starts at zero output (the channel means):
// from random output it collapses to a β-independent texture (see trainer_common.cpp).
void init_for_training(model::PermModel& model, const ChannelStats& stats);

// The β prior of a trained VAE (PermModel::set_beta_prior_mixture): encodes max_items pool textures (evenly
// spaced; all when the pool is smaller) through E and fits the aggregate posterior. components = 1: one
// Gaussian, mean = mean μ, covariance = Cov(μ) (0 for one style) + diag(mean σ²). components = K > 1: k-means
// (k-means++ seeding, fixed seed) of the μ into at most K clusters (empty ones dropped, at most one per style),
// each component that Gaussian of its own styles, weight = its share of the styles. axes = all w_dim principal
// axes of each component, row i = √λ_i · v_i by decreasing λ. max_items >= 1 and 1 <= components <=
// kMaxBetaPriorMixture (std::invalid_argument). posterior_noise in [0, 1] scales the diag(mean σ²) part (0: the
// spread of the μ alone, as for a deterministic autoencoder's codes; 1: the aggregate posterior).
struct BetaPriorFit {
  std::vector<float> mean, axes;  // [K, w_dim], [K, w_dim, w_dim]
  std::vector<float> weights;     // [K], sum 1
  int components = 0;             // K
  std::vector<double> variances;  // λ_i of the one-Gaussian fit, decreasing (whatever K)
  double total_variance = 0;      // Σ λ_i (N(0, I): w_dim)
  double posterior_variance = 0;  // the part of it that is mean σ² (the encoder's own noise)
  size_t styles = 0;
};
BetaPriorFit fit_beta_prior(model::PermModel& model, const TrainingPool& pool, size_t max_items = 1024,
                            int components = 1, double posterior_noise = 1.0);
// fit_beta_prior, then set on the model (replacing any prior it had). Returns the fit's summary for the model's
// training metadata, as JSON text: styles, total_variance, posterior_variance, components_for_90_percent (of
// the one-Gaussian λ), mixture_components.
std::string refit_beta_prior(model::PermModel& model, const TrainingPool& pool, size_t max_items, int components,
                             double posterior_noise = 1.0);

// β centres (LatentPriors::set_beta_centres): for every centre θ_c of the model's kernel θ prior (in W or W+),
// the training style among `max_items` evenly spaced pool styles whose guides G(θ_c) reproduces best (the θ
// prior's inversion loss: L1 of the normalised guide coefficients over the style's hair texels + the mask's
// L1), and that style's β through the encoder (μ). Needs a kernel θ prior and a β prior; G and E do not change.
struct BetaCentresFit {
  std::vector<float> centres;       // [K, w_dim], K = the θ prior's centres, in their order
  std::vector<size_t> styles;       // [K]: the pool item each centre's β is encoded from
  std::vector<double> match_loss;   // [K]: its inversion loss against G(θ_c)
  size_t candidates = 0;            // pool styles searched
  size_t distinct_styles = 0;       // different styles among `styles`
};
BetaCentresFit fit_beta_centres(model::PermModel& model, const TrainingPool& pool, size_t max_items = 1024);
// fit_beta_centres, then set on the model with bandwidth h_β (replacing any it had). Returns the summary for the
// model's training metadata, as JSON text: candidates, distinct_styles, bandwidth, match_loss_median,
// match_loss_max.
std::string refit_beta_centres(model::PermModel& model, const TrainingPool& pool, size_t max_items, float bandwidth);

// The θ prior of a trained G (PermModel::set_theta_prior): inverts `styles` pool styles (evenly spaced; all
// when the pool is smaller) into θ, each by `steps` Adam steps (lr, β 0.9 / 0.999) from θ_avg on the L1 of
// G's guide coefficients (normalised by the pool's channel std) over the style's hair texels, plus
// mask_weight × the L1 of G's mask against the style's guide mask; G's weights do not change. space: W+ (every
// ws free, from θ_avg), W (one w repeated over the ws, from w_avg) or Z (z through the mapping network, from a
// fixed N(0, I) draw per style; its samples are the mapping's outputs, as the GAN trained G on). Then one
// Gaussian: mean =
// mean θ, axes = the principal axes √λ_i v_i of their covariance by decreasing λ (at most min(styles - 1,
// z_dim), λ > 1e-9 λ_max). guide_error_start / guide_error: mean guide-strand point distance (codec units) of
// θ_avg and of the inversions against the styles' guides. With a head, the loss also has G's head penetration
// term (guide_penetration, GanOptions' weight and margin; weight 0: off), as the GAN trains with it: without
// it, inversions 15 mm off their guides put hair inside the head.
enum class ThetaPriorSpace { WPlus, W, Z };
// Candidate starts are kept with their G outputs (~40 KB each for the compact G): a bound on the memory.
constexpr int kMaxThetaStarts = 4096;
struct ThetaPriorOptions {
  size_t styles = 256;
  int steps = 150;
  float lr = 0.05f;
  int batch = 8;
  float mask_weight = 1.f;
  ThetaPriorSpace space = ThetaPriorSpace::WPlus;
  float penetration_weight = 10.f;
  float penetration_margin = 0.002f;  // metres
  // > 0: a kernel prior (PermModel::set_theta_prior): the inversions are its centres, the Gaussian's axes
  // times this its spread around each. 0: one Gaussian.
  float kernel_bandwidth = 0.f;
  // Candidate starts per inversion: the default start (W / W+: the mapping's w_avg; Z: a per-style N(0, I)
  // draw) and starts - 1 mapping draws shared by all styles (a fixed seed). Each style starts at the one whose
  // G output has the lowest inversion loss (L1 of the guides + mask_weight · mask L1, no penetration), so
  // that Adam need not climb out of w_avg's basin. 1: the default start only (docs/TRAINING_NETS.md
  // docs/history/LOG.md: 256 starts end 0.8 mm closer and sample no better).
  int starts = 1;  // in [1, kMaxThetaStarts]
};
struct ThetaPriorFit {
  std::vector<float> mean, axes;  // [D], [k, D] with D = w_dim (W), theta_ws * w_dim (W+) or z_dim (Z)
  std::vector<float> inversions;  // [styles, D]: every inverted style (a kernel prior's centres)
  bool in_z = false;
  std::vector<double> variances;  // λ_i, decreasing
  double total_variance = 0;
  double guide_error_start = 0, guide_error = 0;
  double penetration = 0;  // the penetration term at the inversions (mean over batches; 0 without a head)
  // The inversion loss (no penetration term) at the default start and at the chosen start, mean over styles,
  // and how many styles took another start than the default.
  double start_loss_default = 0, start_loss = 0;
  size_t other_starts = 0;
  size_t styles = 0;
};
// The shared candidate starts of the inversions (ThetaPriorOptions::starts - 1 of them): z_c ~ N(0, I) from a
// fixed seed per index c, and their mapping outputs (ψ 1). z: [count, z_dim]; ws: [count, theta_ws, w_dim].
struct ThetaStartCandidates {
  nn::Tensor z, ws;
};
ThetaStartCandidates theta_start_candidates(model::PermModel& model, int count);
// head (optional): sets the model's guide roots and turns the penetration term on.
ThetaPriorFit fit_theta_prior(model::PermModel& model, const TrainingPool& pool, const ThetaPriorOptions& options = {},
                              const Head* head = nullptr);
// fit_theta_prior, then set on the model (replacing any θ prior). Returns its summary as JSON text: styles,
// steps, lr, space ("w+" | "w" | "z"), axes, total_variance, components_for_90_percent, guide_error_start, guide_error,
// penetration_weight, penetration.
std::string refit_theta_prior(model::PermModel& model, const TrainingPool& pool, const ThetaPriorOptions& options = {},
                              const Head* head = nullptr);

// How random θ of a freshly trained G are drawn (ours; `perm train guide|all --theta-*`): the θ prior fitted
// after G (prior.styles 0: none, θ through the mapping as published) and the rejection rule (reject: set it).
struct ThetaSampling {
  ThetaPriorOptions prior{0};
  bool reject = false;
  model::ThetaRejection rejection;
};
// Throws std::invalid_argument naming the bad field (call before any long work).
void validate_theta_sampling(const ThetaSampling& s);
// Refits the θ prior on the pool (or removes it: G changed, old inversions no longer fit) and sets the rule
// when reject (a model's earlier rule is kept otherwise). Returns {"theta_prior": summary | null,
// "theta_rejection": {max_share, margin, max_tries, centre_tries, shrink} | null} as JSON text.
std::string apply_theta_sampling(model::PermModel& model, const TrainingPool& pool, const ThetaSampling& s,
                                 const Head& head);
// The rule's record in a model's training metadata: {max_share, margin, max_tries, centre_tries, shrink}.
std::string theta_rejection_record(const model::ThetaRejection& rule);

// ---- trainers ----------------------------------------------------------------------------------------------

struct TrainerOptions {
  uint64_t steps = 1000;            // total steps; a resumed run continues up to this
  int batch = 4;                    // items per step (G: a multiple of 4, the minibatch-stddev group, or < 4)
  float lr = 0.002f;                // Adam (β1 0, β2 0.99, ε 1e-8; §8)
  // Adam β1 of F and the VAE (§8: 0, as StyleGAN2's). Ours: at batch 4 a style is curly or straight, and the
  // step follows that one batch; β1 0.9 averages over ~10 (G keeps 0: GAN updates want no momentum).
  float adam_beta1 = 0.f;
  uint64_t seed = 1;                // data order and every random draw
  std::string dir;                  // checkpoints, CSV, snapshots; "" = none (no resume)
  uint64_t checkpoint_every = 500;  // steps between checkpoints (a last one is always written); 0: end only
  size_t keep_checkpoints = 2;
  bool resume = true;               // continue from the newest checkpoint in dir
  uint64_t snapshot_every = 0;      // steps between snapshot PNGs (0: none)
  int geo_strands = 256;            // hair texels per item decoded for L_geo (drawn per step)
  // VAE only: weight of L_geo's curvature term (§7.1: 1). The curvature |d[k+1] x d[k]| of a helical curl
  // does not depend on its phase, unlike the L1 on coefficients, which a decoder that cannot yet place the
  // phase of a curl minimises by emitting none (docs/history/LOG.md).
  float curvature_weight = 1.f;
  // VAE only: weight of the spectral-magnitude term (GeoLoss::spec, ours; 0 = §8 as published). Like the
  // curvature term it ignores a curl's phase, but it asks for the curl's period and amplitude, not just for
  // bends (docs/history/LOG.md).
  float spectral_weight = 0.f;
  // VAE only: weight of the L1 on the normalised residual coefficients (§8: 10; the mask's L1 keeps 10). The L1
  // is what a curl of unpredictable phase loses to (its best answer is no curl); lower it to let the
  // phase-free terms lead.
  float coeff_l1_weight = 10.f;
  // VAE only: weight of the KL term (§8: 1e-4). Higher pulls the posterior toward N(0, I), so that β drawn
  // from the prior land where the decoder was trained (random-β hair is frizzy when they do not).
  float kl_weight = 1e-4f;
  float unit_scale = 0.f;           // codec units -> the losses' units (0: centimetres from the codec's units)
  bool progress = true;             // progress line on stderr
  uint64_t stop_after = 0;          // stop after this many steps of this call (0: run to `steps`); tests
};

struct TrainResult {
  std::string trainer;                      // "superres", "vae", "guide"
  uint64_t first_step = 0, last_step = 0;   // this call ran steps first_step+1 .. last_step
  std::vector<std::string> loss_names;      // columns of `losses` (and of the CSV)
  std::vector<std::vector<double>> losses;  // one row per step of this call
  double seconds = 0;                       // wall time of the steps of this call
  double seconds_per_step() const { return last_step > first_step ? seconds / double(last_step - first_step) : 0; }
  // Mean of column `name` over the first / last n rows of this call.
  double mean_first(const std::string& name, size_t n) const;
  double mean_last(const std::string& name, size_t n) const;
};

// F: loss = L1(pred, GT low) + L_geo(decode K=10 at sampled hair texels, pred vs GT) + 0.1·mean(δ²),
// δ = the U-Net's 10 correction channels; GT guide texture + GT mask in; BN in training mode (left in
// eval mode afterwards). Trains model::PermNetworks::superres(model) only. Columns: loss, l1, geo, reg, pos_mm.
TrainResult train_superres(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& options);

// VAE: x = concat((residual - mean)/std, mask·2-1) -> E -> w (μ + ε·σ) -> D(w repeated) ->
// loss = 10·(L1(pred, GT) on normalised coefficients + L1(mask)) + L_geo(decode K=64 of GT low + predicted
// residual vs GT; its curvature term × options.curvature_weight) + 1e-4·KL. mean/std (channel_stats of the pool, channels 10..63) go into D's mean/std
// buffers first (a resumed run restores them). Encoder w_avg tracked. Columns: loss, l1, l1_mask, geo, kl, pos_mm.
TrainResult train_vae(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& options);

struct GanOptions {
  float d_lr = 0.001f;           // discriminator Adam lr (§8), before the lazy-regularisation ratio
  // R1 weights on the texture and the mask inputs; < 0: §8's 5 and 1 at 32² scaled by (g/32)² (StyleGAN2's
  // γ ∝ R² rule): 5 / 1 for compact (32²), 0.3125 / 0.0625 for tiny (8²).
  float r1_gamma = -1.f, r1_gamma_mask = -1.f;
  int r1_interval = 16;          // lazy R1 every 16 D steps (D's lr ·16/17, β^(16/17))
  float r1_step = 1e-2f;         // finite-difference step: |h·v| = r1_step·|x| (RMS over the batch)
  double ema_kimg = 1.25, ema_rampup = 0.05;  // G EMA half-life (kimg) and ramp-up (§8)
  float w_avg_beta = 0.998f;     // mapping w_avg tracking
  // D-input blur (§8): both real and fake inputs of D are blurred by a Gaussian whose σ (texels at 32²,
  // scaled by g/32) fades linearly from blur_sigma to 0 over blur_kimg thousand images; keeps D from winning
  // at once on fine detail while G still produces noise. blur_sigma 0: off.
  float blur_sigma = 10.f;
  double blur_kimg = 25.0;
  // Head penetration of G's guide strands (ours, not in §8): penetration_weight · Σ_texels w · mean over the
  // 99 non-root points of max(0, margin − sdf)² / (1 cm)², averaged over the batch's texels, w = the texel's
  // mask clamped to [0, 1] (held constant). Active only when train_guide gets a head; 0: off.
  float penetration_weight = 10.f;
  float penetration_margin = 0.002f;  // metres
  // Steps (counted from step 1, so a resumed run past them trains both) during which only D learns: G, its EMA
  // and w_avg stay as they are. For a fine-tune of a trained G (--init), whose discriminator is not in the model
  // file: a fresh D first learns what the trained G makes, instead of pushing G with a random D's gradients.
  uint64_t d_warmup_steps = 0;
};

// σ of the D-input blur after `kimg` thousand training images for guides of resolution g (0 when faded).
float d_blur_sigma(const GanOptions& gan, double kimg, int g);
// In-place separable Gaussian blur of x [N, C, H, W] (zero padding, radius ceil(3σ), weights summing to 1).
// Self-adjoint, so the same call carries D's input gradients back to G. σ <= 0: no-op.
void gaussian_blur(nn::Tensor& x, float sigma);

// G: non-saturating logistic GAN on (guide texture, mask) with lazy R1 (finite-difference estimate, see
// r1_accumulate), G EMA; the EMA copy is written into model::PermNetworks::guide(model) at the end (what goes into the model
// file). D sees the guide channels normalised per channel (mean/std of the pool; D is training only).
// Columns: loss_g, loss_d, r1, real, fake (mean logits), pen (the penetration term, 0 without a head).
// head (optional): sets the model's guide roots and turns the penetration term on (gan.penetration_weight).
TrainResult train_guide(model::PermModel& model, const TrainingPool& pool, const TrainerOptions& options,
                        const GanOptions& gan = {}, const Head* head = nullptr);

// G's EMA weights of a guide checkpoint (OUT/checkpoints/guide_<step>.safetensors of train_guide) into the
// model, whose configuration must match (errors name the file and the tensor); the rest of the model, its
// priors and rules included, stays. Returns the checkpoint's step.
uint64_t load_guide_checkpoint(model::PermModel& model, const std::string& checkpoint);

// The penetration term of GanOptions for one batch of G outputs: texture [B,10,g,g] (raw coefficients), mask
// [B,1,g,g]; roots #g²*3 (PermModel::guide_roots()), guide codec K >= 10. Adds weight · dL/dtexture to
// grad_texture (same shape) and returns weight · L.
double guide_penetration(const nn::Tensor& texture, const nn::Tensor& mask, const StrandCodec& guide_codec,
                         const std::vector<float>& roots, const SdfGrid& sdf, float weight, float margin,
                         nn::Tensor& grad_texture);

// The guide discriminator of a configuration (D is not part of the model file): resolution and channels
// of the guide generator.
model::DiscriminatorConfig discriminator_config(const model::PermConfig& config);

// R1 = Σ_n (γ_t/2 |∇_texture f|² + γ_m/2 |∇_mask f|²) / N with f = Σ_n D(texture, mask)_n, on real inputs
// texture [N,10,g,g], mask [N,1,g,g]. r1_value computes it exactly (one backward; D's parameter gradients
// are left unchanged). r1_accumulate adds weight·∇_θD R1 to D's parameter gradients without double backward:
// with u = weight·(γ/N)·∇_x f (= weight·dR1/dv, per element) held fixed, weight·∇_θ R1 = ∇_θ (u·∇_x f)
// ≈ (∇_θ f(x + h u) − ∇_θ f(x − h u)) / (2h), h = rel_step·|x|/|u| (two extra forward+backward passes).
// Returns R1.
double r1_value(model::GuideDiscriminator& D, const nn::Tensor& texture, const nn::Tensor& mask, float gamma_texture,
                float gamma_mask);
double r1_accumulate(model::GuideDiscriminator& D, const nn::Tensor& texture, const nn::Tensor& mask,
                     float gamma_texture, float gamma_mask, float weight, float rel_step = 1e-2f);

// ---- held-out evaluation -----------------------------------------------------------------------------------

// Summary of a trainer's loss log (<dir>/<trainer>_losses.csv, every step of every resumed run): the
// last step, the wall seconds summed over the runs (the "seconds" column restarts at each resume), and each
// loss column's mean over the last `tail` logged steps (empty fields skipped). Rows after `up_to_step` are left
// out (a checkpoint taken before the run's end). Throws std::runtime_error if the file is missing or malformed.
struct LossLogSummary {
  uint64_t last_step = 0;
  size_t rows = 0;
  double seconds = 0;
  std::map<std::string, double> final_mean;
};
LossLogSummary summarise_loss_log(const std::string& path, size_t tail = 100,
                                  uint64_t up_to_step = UINT64_MAX);

// Mean point distance (codec units) and L_geo (centimetre strands) over every hair texel of every item of
// `pool` (use held-out styles: groom_textures(..., held_out = true)). F: GT guide + mask in, strands decoded
// with K = 10 from its output vs from the GT low-rank channels. VAE: E(μ, no sampling) -> D, strands of GT low
// + predicted residual (K = 64) vs the GT texture. Networks run in eval mode.
struct HeldOutError {
  double position_error = 0;  // codec units (metres for ours)
  GeoLoss loss;
  size_t items = 0, strands = 0;
};
HeldOutError eval_superres(model::PermModel& model, const TrainingPool& pool);
HeldOutError eval_vae(model::PermModel& model, const TrainingPool& pool);

// ---- the pipeline ------------------------------------------------------------------------------------------

struct PipelineOptions {
  std::string config = "compact";   // "compact" | "tiny" | "paper"
  std::string out_dir;              // writes perm_<config>.safetensors, pool/, checkpoints/, *_losses.csv
  uint64_t steps_guide = 20000, steps_superres = 5000, steps_vae = 5000;
  size_t pool = 256;                // training styles in the pool (cached in out_dir/pool)
  int threads = 0;                  // OpenMP threads (0: default)
  int batch = 4;
  uint64_t seed = 1;
  std::string codec;                // codec file; "" = assets/models/codec.safetensors if present, else fit one
  std::string head_dir;             // "" = the source tree's assets/head
  uint64_t checkpoint_every = 500;
  uint64_t snapshot_every = 0;
  size_t held_out = 8;              // held-out styles for the final F / VAE errors (0: none)
  bool progress = true;
  GanOptions gan;                   // G's options (the head penetration term is on when its weight > 0)
  float vae_curvature_weight = 1.f; // TrainerOptions::curvature_weight of the VAE stage
  float vae_spectral_weight = 0.f;  // TrainerOptions::spectral_weight of the VAE stage
  float vae_coeff_l1_weight = 10.f; // TrainerOptions::coeff_l1_weight of the VAE stage
  size_t beta_prior_styles = 1024;  // styles the β prior is fitted on after the VAE (fit_beta_prior); 0: none
  int beta_prior_components = 1;    // its mixture components (fit_beta_prior)
  // The θ prior fitted after G and the rejection rule (ours); by default none, θ through the mapping as
  // published.
  ThetaSampling theta_sampling;
};
struct PipelineResult {
  std::string model_path;
  std::vector<TrainResult> results;  // superres, vae, guide
  HeldOutError superres_held_out, vae_held_out;  // on held-out styles (also in the model's "metrics")
  double seconds = 0;
};
// Trains a Perm model on groom-engine textures: codec -> F -> VAE -> G -> out_dir/perm_<config>.safetensors;
// resumes from out_dir/checkpoints. Checks everything first (config, steps >= 1, pool >= 1, codec = 64
// coefficients in our frame, out_dir writable) and throws std::invalid_argument / std::runtime_error
// (ValueError / RuntimeError in Python) before any long work.
// Python: returns {model_path, seconds, results: [{trainer, first_step, last_step, loss_names, losses float64
// (steps, columns), seconds}]}.
PipelineResult train_all(const PipelineOptions& options);

}  // namespace perm::train
