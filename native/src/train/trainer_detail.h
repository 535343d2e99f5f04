// Private helpers of the network trainers (trainer_*.cpp): step RNG, checkpoint state, the loss CSV, the L_geo
// term on texels, tensor plumbing.
#pragma once

#include <cstdint>
#include <fstream>
#include <string>
#include <vector>

#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/nn/optim.h"
#include "perm/train/progress.h"
#include "perm/train/trainers.h"

namespace perm::train::detail {

// An Rng for stream `stream` of step `step` (splitmix64 of the three): independent of history, so resume
// repeats the draws.
nn::Rng step_rng(uint64_t seed, uint64_t step, uint64_t stream);

// Codec units -> centimetres (options.unit_scale, or 100 for "m", 0.1 for "mm", 1 for "cm").
float unit_scale(const TrainerOptions& options, const StrandCodec& codec);

// Checkpoint tensors: prefix + "p." + name (values), prefix + "b." + name (buffers), prefix + "m." / "v." +
// name (Adam moments; the optimiser's step in state "<prefix>adam_t").
void save_state(Checkpoint& ck, const std::string& prefix, const std::vector<nn::NamedParameter>& params,
                const std::vector<nn::NamedBuffer>& buffers, nn::Adam* adam);
// Restores what save_state wrote; throws std::invalid_argument naming `file` and the missing/mismatched tensor.
void load_state(const Checkpoint& ck, const std::string& file, const std::string& prefix,
                const std::vector<nn::NamedParameter>& params, const std::vector<nn::NamedBuffer>& buffers,
                nn::Adam* adam);

// The per-step loop scaffolding every trainer shares: resume, CSV, progress, checkpoints.
class Run {
 public:
  Run(const std::string& trainer, const TrainerOptions& options, std::vector<std::string> loss_names);
  // Newest checkpoint of this trainer in options.dir (if resume), else none (step 0).
  bool find_checkpoint(Checkpoint& ck, std::string& file);
  // Opens the CSV (rows after `start` dropped) and the progress line; call after restoring.
  void begin(uint64_t start);
  uint64_t start() const { return start_; }
  uint64_t end() const { return end_; }
  // Records step `step`'s losses (CSV, progress, result).
  void record(uint64_t step, const std::vector<double>& losses, double items_done);
  bool checkpoint_due(uint64_t step) const;
  // Writes dir/<trainer>_<step>.safetensors and prunes old ones; flushes the CSV.
  void write(uint64_t step, Checkpoint ck);
  bool snapshot_due(uint64_t step) const;
  std::string snapshot_path(uint64_t step) const;
  TrainResult finish();

 private:
  std::string trainer_;
  const TrainerOptions& opt_;
  TrainResult result_;
  uint64_t start_ = 0, end_ = 0;
  std::ofstream csv_;
  std::unique_ptr<ProgressLine> line_;
  std::chrono::steady_clock::time_point t0_;
};

// The fewest leading λ (sorted decreasing) whose sum reaches `share` of `total` (a prior's summary figure).
size_t components_for_share(const std::vector<double>& lambdas, double total, double share);

// A loss weight from outside: finite and >= 0, else std::invalid_argument("<what> must be a finite number >= 0").
void require_weight(const std::string& what, float value);

// Validation shared by the trainers (names the trainer and field).
void check_options(const std::string& trainer, const TrainerOptions& options, const TrainingPool& pool,
                   const model::PermModel& model);

// Every pool item's guide texture at g x g (make_batch's nearest downsample, the same floats), read once: G's
// trainer needs only these, and re-reading 64-channel textures from the pool's files was ~30 % of its step.
// guide [size, kGuideCoeffs, g, g], mask [size, g, g], item-major.
struct GuideCache {
  int g = 0;
  size_t size = 0;
  std::vector<float> guide, mask;
};
GuideCache guide_cache(const TrainingPool& pool, int g);
// make_batch's guide and guide_mask of these items from the cache (the other fields of the batch left empty).
TextureBatch guide_batch(const GuideCache& cache, const std::vector<size_t>& indices);

// Hair texels (mask = 1) of every item of a batch, at most `per_item` each, drawn by rng (all if fewer).
std::vector<std::vector<int32_t>> sample_hair_texels(const TextureBatch& batch, int per_item, nn::Rng& rng);

// L_geo (§7.1) between strands decoded (root-relative, with the first k rows of `codec`, strands scaled by
// `scale`) from pred and target coefficients gathered at the texels: pred/target are [B,k,R,R] (channel
// -major per item; pass k-channel views). grad_pred (optional, [B,k,R,R]) receives weight · d L_geo / d pred
// (added). Also returns the mean point distance in codec units (pos_error).
struct GeoTerm {
  GeoLoss loss;
  double pos_error = 0;  // codec units
};
GeoTerm geo_term(const StrandCodec& codec, int k, const nn::Tensor& pred, const nn::Tensor& target,
                 const std::vector<std::vector<int32_t>>& texels, float scale, float weight, nn::Tensor* grad_pred,
                 const GeoWeights& terms = {});

// nn::Tensor <-> GeometryTexture for snapshots: item n of [N,C,H,W] (+ mask [N,1,H,W], thresholded at 0.5).
GeometryTexture to_texture(const nn::Tensor& coeffs, const nn::Tensor& mask, int n);

// Broadcast w [N,D] to ws [N,num_ws,D]; sum ws gradients back.
nn::Tensor broadcast_ws(const nn::Tensor& w, int num_ws);
nn::Tensor sum_ws(const nn::Tensor& grad_ws);

}  // namespace perm::train::detail
