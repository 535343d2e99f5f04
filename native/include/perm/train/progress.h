// Helpers every trainer shares: the progress line, checkpoints with resume, texture contact sheets.
#pragma once

#include <chrono>
#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "perm/image.h"
#include "perm/safetensors.h"
#include "perm/texture.h"

namespace perm::train {

// "step 120/4000  loss 0.1234  r1 0.0021  38.2 img/s  ETA 1m42s". Items/s is measured since the line was
// made (or since the last reset()); ETA from it. print() writes to stderr at most every `interval` seconds
// (and always for the last step), with a carriage return so the line updates in place.
class ProgressLine {
 public:
  explicit ProgressLine(uint64_t total_steps, std::string unit = "items", double interval_s = 1.0);
  void reset();
  // items_done: total items processed so far (for the rate).
  std::string format(uint64_t step, const std::vector<std::pair<std::string, double>>& losses, double items_done) const;
  void print(uint64_t step, const std::vector<std::pair<std::string, double>>& losses, double items_done);
  static std::string format_duration(double seconds);  // "42s", "3m05s", "2h10m"

 private:
  uint64_t total_;
  std::string unit_;
  double interval_;
  std::chrono::steady_clock::time_point start_, last_print_;
  bool printed_ = false;
};

// A checkpoint: tensors (parameters, optimiser moments...), a step and a JSON state text (options, RNG
// state, losses so far). One safetensors file; the step and state live in its metadata.
struct Checkpoint {
  uint64_t step = 0;
  std::map<std::string, Tensor> tensors;
  std::string state_json = "{}";
};
// Writes a checkpoint (float32 tensors by name, the step and a JSON state text) atomically: written beside `path`
// and renamed, so a crash never leaves a half checkpoint in its place.
void write_checkpoint(const std::string& path, const Checkpoint& checkpoint);
// Reads a checkpoint. Throws std::invalid_argument (ValueError in Python) naming the file if it is not a Perm
// checkpoint.
// Python: returns (step, {name: float32 array}, state_json).
Checkpoint read_checkpoint(const std::string& path);
// dir/<prefix>_<step 8 digits>.safetensors for `step`; the newest such file in dir, or "" if none.
std::string checkpoint_path(const std::string& dir, const std::string& prefix, uint64_t step);
// Newest dir/<prefix>_<step>.safetensors, or '' if none.
std::string latest_checkpoint(const std::string& dir, const std::string& prefix);
// Deletes all but the newest `keep` checkpoints of prefix in dir.
void prune_checkpoints(const std::string& dir, const std::string& prefix, size_t keep);

// A contact sheet: one row per (coeffs, mask) texture, one tile per channel (grey, min-max normalised over the hair
// texels of that texture and channel; bald texels dark blue) plus a tile of the mask. Tiles are nearest-resampled
// to tile x tile pixels with a 2-pixel gap. RGB image.
// Python: uint8 (H, W, 3).
Image texture_contact_sheet(const std::vector<GeometryTexture>& textures, const std::vector<int>& channels = {0, 1, 2},
                            int tile = 128);

}  // namespace perm::train
