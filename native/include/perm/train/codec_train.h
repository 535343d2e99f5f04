// The codec trainer: the freq-PCA of PERM_REFERENCE §2 fitted (closed form, streaming CodecFitter) on the
// strands of many groom-engine styles, and its evaluation on held-out styles (never seen in training).
// Units: metres, our frame; errors in metres and 1/m (callers print mm, 1/mm).
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <vector>

#include "perm/codec.h"
#include "perm/train/dataset.h"

namespace perm {
class Head;
}

namespace perm::train {

struct CodecTrainOptions {
  size_t styles = 512;             // training styles: training_seed(first_index .. first_index + styles - 1)
  uint64_t first_index = 0;
  size_t strands_per_style = 2000; // roots sampled uniformly on the scalp per style (bald roots dropped)
  bool mirror = true;              // add every strand's mirror too: a mirror-closed basis (see augment.h)
  int coeffs = kMaxCoeffs;
};

// Fits the freq-PCA codec on the strands of training styles first_index.. (closed form). Deterministic: same
// options, same codec bits (whatever the thread count). callback(done, total, name).
StrandCodec train_codec(const Head& head, const CodecTrainOptions& options = {}, const ItemCallback& callback = nullptr);

struct CodecEval {
  std::vector<int> coeffs;              // coefficient counts evaluated
  std::vector<double> position_error;   // per count: mean over styles of the mean point distance (m)
  std::vector<double> curvature_error;  // per count: mean over styles (1/m)
  size_t styles = 0, strands = 0;       // held-out styles and strands evaluated
};

// Codec error on held-out styles held_out_seed(0 .. styles-1), strands_per_style roots each (bald roots dropped):
// per coeffs, position_error (m) and curvature_error (1/m), with the styles and strands counted.
// Python: returns a dict of coeffs, position_error, curvature_error, styles, strands.
CodecEval eval_codec(const StrandCodec& codec, const Head& head, const std::vector<int>& coeffs = {10, 64},
                     size_t styles = 32, size_t strands_per_style = 2000, const ItemCallback& callback = nullptr);

// The haired strands of a style at `count` uniform roots (seeded by the style seed), 100 points each.
Strands groom_strands(const Head& head, const groom::Environment& env, const groom::Style& style, size_t count);

}  // namespace perm::train
